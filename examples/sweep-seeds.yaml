# Four seeds of the fast preset, one episode each, on every NGSIM event: the sweep whose wall
# time docs/sweeps.md reports with 1 and 2 concurrent trials.
#   cf-sweep --config examples/sweep-seeds.yaml --out runs/sweep-seeds-c1 --max-concurrent 1
#   cf-sweep --config examples/sweep-seeds.yaml --out runs/sweep-seeds-c2 --max-concurrent 2
name: sweep-seeds
preset: fast
search:
  algorithm: grid
space:
  seed: [1, 2, 3, 4]
fixed:
  episodes: 1
  evals_per_episode: 2
resources:
  cpus_per_trial: 1
