"""Training layer (torch), one room per job:

* ``train.rl``: the learner (population DDPG, replay memory, noise, the env, the training loop,
  model selection, checkpoints, run folders); ``cf-train``.
* ``train.export``: ONNX and C export, the C's static checks; ``cf-export``.
* ``train.evaluation``: the paper's comparison, its report and figures; ``cf-eval``.
* ``train.scenarios``: the scenario and maneuver suite; ``cf-scenarios``.
* ``train.calibration``: fitting the classical controllers; ``cf-calibrate``.
* ``train.platoon``: string stability in a platoon; ``cf-platoon``.
* ``train.ring``: SUMO's ring road; ``cf-ring``.
* ``train.sweep``: sweeps on Ray Tune; ``cf-sweep``.
* ``train.bench``: the benchmarks, one module each; ``cf-bench``.
* ``train.plotting``: what every figure shares (the one shared helper at the top).

Each command is its room's ``cli`` module (``cf-train``: ``train.rl.cli``). May import ``runtime`` and ``interfaces``; never the other way round. Importing it switches on
oneMKL's conditional numerical reproducibility (``train.rl.numerics``) before torch's first matrix
product, so every training entry computes with the same kernels.
"""

from train.rl.numerics import pin_mkl_branch

pin_mkl_branch()
