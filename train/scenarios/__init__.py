"""The scenario and maneuver suite: `cf-scenarios` (suite)."""
