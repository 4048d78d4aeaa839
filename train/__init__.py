"""Training layer (torch): DDPG on the car-following env, calibration, export.

May import ``runtime`` and ``interfaces``; never the other way round. Importing it switches on
oneMKL's conditional numerical reproducibility (``train.numerics``) before torch's first matrix
product, so every training entry computes with the same kernels.
"""

from train.numerics import pin_mkl_branch

pin_mkl_branch()
