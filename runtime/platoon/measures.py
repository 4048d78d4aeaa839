"""String-stability measures of a platoon run (their definitions and sources: docs/string-stability.md).

With v_i(t) the speed of vehicle i (0: the leader, N: the last follower) and v_ref,i its speed
at the step ``start`` given (the last step before the disturbance):

* **dip** of vehicle i: ``v_ref,i - min_t v_i(t)`` after the disturbance starts (Gunter et al.
  2020 measure the speed undershoot the same way); ``dip_ratio_tail_over_head = dip_N / dip_0``
  and the largest car-to-car growth ``max_i dip_i / dip_(i-1)``.
* **L2 norm** of the speed error, ``||e_i||_2 = sqrt(sum_t e_i(t)^2 dt)`` with ``e_i = v_i - v_ref,i``
  (Ploeg, van de Wouw, Nijmeijer 2014: a platoon is L2 string stable when ``||e_i|| <= ||e_(i-1)||``);
  ``l2_ratio_head_to_tail = ||e_N|| / ||e_0||`` and the largest car-to-car ratio.
* **gain** ``|Gamma_i(j w)|``: the amplitude of the w-component of v_i over that of v_(i-1)
  (projection of each speed on ``exp(-j w t)`` over whole periods of a stepped sine), the frequency
  response of speed from car to car; string stable in the frequency domain when <= 1 at every w.
* :func:`ctg_gain` (continuous time) and :func:`ctg_gain_sampled` (exactly as simulated): the
  |Gamma(j w)| of the linear constant-time-gap law behind a delayed, lagged actuator, which
  validates the instrument (``tests/runtime/platoon/test_simulator.py``).
"""

from __future__ import annotations

import math

import numpy as np


def reference_speed_mps(speed_mps: np.ndarray, start: int) -> np.ndarray:
    """(..., N + 1) each vehicle's speed at step ``start`` (just before the disturbance)."""
    return speed_mps[..., start]


def dips_mps(speed_mps: np.ndarray, start: int) -> np.ndarray:
    """(..., N + 1) how far each vehicle's speed falls below its reference after step ``start``."""
    return reference_speed_mps(speed_mps, start) - speed_mps[..., start:].min(axis=-1)


def l2_norms(speed_mps: np.ndarray, start: int, dt_s: float, reference_mps: np.ndarray | None = None) -> np.ndarray:
    """(..., N + 1) ``sqrt(sum (v - v_ref)^2 dt)`` per vehicle from step ``start`` on; ``reference_mps``
    ((..., N + 1)) replaces the speed at ``start`` as the reference."""
    ref = reference_speed_mps(speed_mps, start) if reference_mps is None else reference_mps
    err = speed_mps[..., start:] - ref[..., None]
    return np.sqrt((err ** 2).sum(axis=-1) * dt_s)


def ratios(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Of per-vehicle values (..., N + 1): (tail over head, the largest car-to-car ratio)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return values[..., -1] / values[..., 0], (values[..., 1:] / values[..., :-1]).max(axis=-1)


def fourier_amplitudes(speed_mps: np.ndarray, omega_radps: float, start: int, dt_s: float) -> np.ndarray:
    """(..., N + 1) the amplitude of the ``omega_radps`` component of each speed, over the largest whole
    number of periods from step ``start`` to the end (a stepped sine's steady state)."""
    period_steps = 2 * math.pi / omega_radps / dt_s
    n_periods = int((speed_mps.shape[-1] - start) // period_steps)
    if n_periods < 1:
        raise ValueError(f"less than one period of {omega_radps:g} rad/s after step {start}")
    stop = start + int(round(n_periods * period_steps))
    t = np.arange(start, stop) * dt_s
    x = speed_mps[..., start:stop]
    x = x - x.mean(axis=-1, keepdims=True)
    phasor = np.exp(-1j * omega_radps * t)
    return np.abs((x * phasor).sum(axis=-1)) * 2.0 / (stop - start)


def vehicle_gains(speed_mps: np.ndarray, omega_radps: float, start: int, dt_s: float) -> np.ndarray:
    """(..., N) ``|Gamma_i(j w)|`` of followers 1..N: each one's amplitude over its predecessor's."""
    amp = fourier_amplitudes(speed_mps, omega_radps, start, dt_s)
    return amp[..., 1:] / amp[..., :-1]


def ctg_gain(omega_radps: np.ndarray, gap_gain_per_s2: float, speed_gain_per_s: float, time_gap_s: float,
             delay_s: float, lag_s: float) -> np.ndarray:
    """|Gamma(j w)| of the constant-time-gap law a_cmd = k_p (s - s0 - h v) + k_d (v_(i-1) - v) behind an
    actuator e^(-theta s) / (tau s + 1), in continuous time:

        Gamma(s) = (k_d s + k_p) / (s^2 (tau s + 1) e^(theta s) + (k_d + k_p h) s + k_p)

    (speed of car i over speed of car i - 1; Xiao, Darbha, Gao 2008 analyse this loop)."""
    s = 1j * np.asarray(omega_radps, dtype=np.float64)
    kp, kd, h = gap_gain_per_s2, speed_gain_per_s, time_gap_s
    return np.abs((kd * s + kp) / (s ** 2 * (lag_s * s + 1) * np.exp(delay_s * s) + (kd + kp * h) * s + kp))


def sampled_car_and_gap(omega_radps: np.ndarray, delay_s: float, lag_s: float, dt_s: float
                        ) -> tuple[np.ndarray, np.ndarray]:
    """(P, Q) at z = e^(j w dt): the simulator's command-to-speed response (the command held over each
    period, a delay of whole periods, the lag's sampled step response), P(z) = dt alpha z^-m / ((z - 1)
    (1 - (1 - alpha) z^-1)) with alpha = 1 - e^(-dt/tau), and the kinematic update's trapezoidal gap,
    Q(z) = (dt / 2)(z + 1) / (z - 1), from relative speed to gap (``runtime.plant``, ``runtime.kinematics``)."""
    m = round(delay_s / dt_s)
    if abs(m * dt_s - delay_s) > 1e-9:
        raise ValueError(f"the sampled gain needs a delay of whole periods, got {delay_s} s at {dt_s} s")
    z = np.exp(1j * np.asarray(omega_radps, dtype=np.float64) * dt_s)
    alpha = 1.0 - math.exp(-dt_s / lag_s) if lag_s > 0.0 else 1.0
    p = dt_s * alpha * z ** (-m) / ((z - 1.0) * (1.0 - (1.0 - alpha) / z))
    return p, 0.5 * dt_s * (z + 1.0) / (z - 1.0)


def ctg_gain_sampled(omega_radps: np.ndarray, gap_gain_per_s2: float, speed_gain_per_s: float, time_gap_s: float,
                     delay_s: float, lag_s: float, dt_s: float) -> np.ndarray:
    """|Gamma(e^(j w dt))| of the same law as this project's simulator computes it, exactly: with P and Q of
    ``sampled_car_and_gap``,

        Gamma(z) = P (k_p Q + k_d) / (1 + P (k_p Q + k_d + k_p h))."""
    p, q = sampled_car_and_gap(omega_radps, delay_s, lag_s, dt_s)
    kp, kd, h = gap_gain_per_s2, speed_gain_per_s, time_gap_s
    return np.abs(p * (kp * q + kd) / (1.0 + p * (kp * q + kd + kp * h)))


def ctg_min_time_gap_s(delay_s: float, lag_s: float) -> float:
    """The smallest time gap at which the constant-time-gap law can be string stable, 2 (delay + lag)
    (Xiao, Darbha, Gao 2008): below it no choice of the gains keeps |Gamma(j w)| <= 1 at every w."""
    return 2.0 * (delay_s + lag_s)
