"""What the platoon's leader does: the speed profiles that disturb the platoon.

Every profile starts with ``warmup_s`` of constant speed (the platoon starts at the
controller's equilibrium gap and settles what the grid search left), then the disturbance:

* :func:`dip_profile`: Gunter et al. (2020), "Are commercially implemented adaptive cruise
  control systems string stable?", IEEE T-ITS 22(11): the leader, cruising, slows by 6 mph
  (2.7 m/s) and returns to its speed. The paper gives the size of the dip, not its shape; here the
  leader brakes at ``DIP_ACCEL_MPS2`` (gentle, ordinary driving), holds the lower speed for
  ``DIP_HOLD_S`` and accelerates back at the same rate.
* :func:`sine_profiles`: the leader's speed oscillates around an equilibrium, v_eq + A sin(w t),
  one platoon per (equilibrium, frequency) pair: the stepped-sine sweep that measures the
  frequency response of speed from car to car.
* NGSIM leaders (``train.platoon.cli``): a recorded leader's speed replayed at the head.
"""

from __future__ import annotations

import math

import numpy as np

from runtime import constants as C

GUNTER_DIP_MPS: float = 6 * 0.44704
"""6 mph in m/s (2.68): the leader's speed dip of Gunter et al. (2020)."""
GUNTER_SPEED_MPS: float = 25.0
"""The cruise speed the dip starts from (about 56 mph, the motorway speeds of Gunter et al.'s tests)."""
DIP_ACCEL_MPS2: float = 1.0
"""How hard the leader brakes into the dip and accelerates out of it."""
DIP_HOLD_S: float = 5.0
"""How long the leader stays at the bottom of the dip: long enough for the first follower to settle
at the lower speed, so the dip is a full speed change and not only a gap the follower absorbs."""
WARMUP_S: float = 30.0
"""Constant speed before every disturbance: the platoon settles at its equilibrium."""
DIP_TAIL_S: float = 90.0
"""Constant speed after the dip, long enough for the disturbance to travel down 100 followers."""
SWEEP_EQUILIBRIA_MPS: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0)
"""The equilibrium speeds of the sweep: 5 to 35 m/s (18 to 126 km/h)."""
SWEEP_FREQUENCIES_RADPS: tuple[float, ...] = tuple(float(w) for w in np.geomspace(0.05, 3.0, 12))
"""The sweep's angular frequencies: 0.05 rad/s (a 2 min period, slower than any wave) to 3 rad/s
(2.1 s, faster than a car's speed can follow)."""
SWEEP_AMPLITUDE_MPS: float = 0.5
"""The sine's speed amplitude: small, so every controller stays in its linear range."""
SWEEP_MAX_ACCEL_MPS2: float = 0.5
"""The sine's acceleration amplitude A w is kept below this (A shrinks at high frequency)."""
SWEEP_SETTLE_S: float = 60.0
"""After the sine starts, the transient of the platoon is left out of the measurement."""
SWEEP_PERIODS: int = 2
"""Whole periods of the slowest sine measured after the settling time."""


def steps_of(duration_s: float, dt_s: float = C.DT_S) -> int:
    """The whole number of periods of ``dt_s`` in ``duration_s``."""
    return int(round(duration_s / dt_s))


def dip_profile(speed_mps: float = GUNTER_SPEED_MPS, dip_mps: float = GUNTER_DIP_MPS,
                accel_mps2: float = DIP_ACCEL_MPS2, hold_s: float = DIP_HOLD_S, warmup_s: float = WARMUP_S,
                tail_s: float = DIP_TAIL_S, dt_s: float = C.DT_S) -> np.ndarray:
    """(T,) leader speed: ``warmup_s`` at ``speed_mps``, down by ``dip_mps`` at ``accel_mps2``, ``hold_s``
    there, back up at ``accel_mps2``, then ``tail_s`` at ``speed_mps``. The dip starts at step :func:`steps_of` (warmup_s)."""
    if not (0.0 < dip_mps < speed_mps and accel_mps2 > 0.0 and hold_s >= 0.0):
        raise ValueError(f"a dip needs 0 < dip < speed, a positive acceleration and a hold >= 0, got dip "
                         f"{dip_mps:g} m/s at {speed_mps:g} m/s, {accel_mps2:g} m/s^2, held {hold_s:g} s")
    ramp = np.arange(1, int(math.ceil(dip_mps / (accel_mps2 * dt_s))) + 1) * accel_mps2 * dt_s
    down = speed_mps - np.minimum(ramp, dip_mps)
    return np.concatenate([np.full(steps_of(warmup_s, dt_s), speed_mps), down, np.full(steps_of(hold_s, dt_s), down[-1]),
                           down[::-1][1:], np.full(steps_of(tail_s, dt_s), speed_mps)])


def sine_amplitude_mps(omega_radps: float) -> float:
    """The sweep's speed amplitude at ``omega_radps``: :data:`SWEEP_AMPLITUDE_MPS`, less where its
    acceleration would exceed :data:`SWEEP_MAX_ACCEL_MPS2`."""
    return min(SWEEP_AMPLITUDE_MPS, SWEEP_MAX_ACCEL_MPS2 / omega_radps)


def sweep_duration_s(frequencies_radps: tuple[float, ...] = SWEEP_FREQUENCIES_RADPS) -> float:
    """How long the sine runs: the settling time plus ``SWEEP_PERIODS`` periods of the slowest sine."""
    return SWEEP_SETTLE_S + SWEEP_PERIODS * 2 * math.pi / min(frequencies_radps)


def sine_profiles(equilibria_mps: tuple[float, ...] = SWEEP_EQUILIBRIA_MPS,
                  frequencies_radps: tuple[float, ...] = SWEEP_FREQUENCIES_RADPS, warmup_s: float = WARMUP_S,
                  dt_s: float = C.DT_S) -> np.ndarray:
    """(E, F, T) leader speeds: ``warmup_s`` at each equilibrium, then the sine of each frequency for
    :func:`sweep_duration_s` (all platoons the same length, so they step as one batch)."""
    t = np.arange(steps_of(sweep_duration_s(frequencies_radps), dt_s) + 1) * dt_s
    eq = np.asarray(equilibria_mps, dtype=np.float64)[:, None, None]
    sines = np.stack([sine_amplitude_mps(w) * np.sin(w * t) for w in frequencies_radps])[None]
    warm = np.broadcast_to(eq, (len(equilibria_mps), len(frequencies_radps), steps_of(warmup_s, dt_s)))
    return np.concatenate([warm, eq + sines], axis=2)
