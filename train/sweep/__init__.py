"""Hyper-parameter sweeps on Ray Tune: the trial, its config, the tuner, results and figure; `cf-sweep` (cli)."""
