# A tiny sweep: 4 trials (2 seeds x 2 actor learning rates) of a few-second training run each,
# on the first 24 NGSIM events. The tests run it; it also shows every part of a sweep file.
#   cf-sweep --config examples/sweep-tiny.yaml --out runs/sweep-tiny
name: sweep-tiny
preset: fast
max_events: 24            # the first 24 distinct events: 13 train / 2 validation / 9 test
search:
  algorithm: grid         # grid | random | optuna
  num_samples: 1          # grid: repeats of the grid
  scheduler: fifo         # fifo | asha
space:
  seed: [1, 2]
  actor_lr: [1.0e-4, 3.0e-4]
  personality: [paper]
fixed:
  episodes: 2
  evals_per_episode: 1
  n_envs: 4
  replay_size: 5000
resources:
  cpus_per_trial: 1
  gpus_per_trial: 0
max_concurrent: 2
