"""String stability in a platoon: `cf-platoon` (cli) and its figures."""
