"""The scenario and maneuver suite: `cf-scenarios` (cli): its runs (run) and its report (report)."""
