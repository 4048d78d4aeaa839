"""SUMO's ring road (the Sugiyama / Stern experiment): `cf-ring` (cli) and its figure."""
