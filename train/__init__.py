"""Training layer (torch), one room per job:

* ``train.rl``: the learner (population DDPG, replay memory, noise, the env, the training loop,
  model selection, checkpoints, run folders); ``cf-train``.
* ``train.export``: ONNX and C export, the C's static checks; ``cf-export``.
* ``train.evaluation``: the paper's comparison, its report and figures; ``cf-eval``.
* ``train.scenarios``: the scenario and maneuver suite; ``cf-scenarios``.
* ``train.calibration``: fitting the classical controllers; ``cf-calibrate``.
* ``train.platoon``: string stability, ``cf-platoon`` and ``cf-ring``.
* ``train.sweep``: sweeps on Ray Tune; ``cf-sweep``.
* ``train.bench``: the benchmarks, one module each; ``cf-bench``.
* ``train.plotting``: what every figure shares; ``train.numerics``: oneMKL's branch (below).

Each command is its room's ``cli`` module (``cf-scenarios``: ``train.scenarios.suite``; ``cf-ring``:
``train.platoon.ring_cli``). May import ``runtime`` and ``interfaces``; never the other way round. Importing it switches on
oneMKL's conditional numerical reproducibility (``train.numerics``) before torch's first matrix
product, so every training entry computes with the same kernels.
"""

from train.numerics import pin_mkl_branch

pin_mkl_branch()
