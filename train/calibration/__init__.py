"""Fitting the classical controllers to the training split: `cf-calibrate` (cli) and the baselines."""
