"""String stability: `cf-platoon` (cli), `cf-ring` (ring_cli, SUMO) and their figures."""
