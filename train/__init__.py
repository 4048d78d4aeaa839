"""Training layer (torch): DDPG on the car-following env, calibration, export.

May import ``runtime`` and ``interfaces``; never the other way round.
"""
