"""Reward features of the paper, vectorised over numpy arrays.

    F_TTC     = log(TTC / 7)  if 0 < TTC <= 7 s, else 0        eq. (ttcfeature)
    F_headway = lognormal pdf(headway; mu, sigma)               eq. (hdwfeature)
    F_jerk    = jerk^2 / 3600                                   eq. (jerkfeature)
    r         = w1 F_TTC + w2 F_headway - w3 F_jerk             eq. (totalfeature)

Deviations from the paper, all in this module (README "Deviations from the paper"):

* TTC sign. The paper's eq. (ttc) divides spacing by leader minus follower speed, which
  is negative exactly when the vehicles close in; read literally, F_TTC would punish
  opening gaps and ignore closing ones. Here TTC = S / (v_follower - v_leader) while
  closing (v_follower > v_leader) and +inf otherwise: the time until contact if both
  speeds stayed constant.
* TTC floor. F_TTC -> -inf as TTC -> 0; TTC is floored at ``TTC_FLOOR_S`` (0.01 s) so
  the reward stays finite (F_TTC >= -6.55). A collision (S <= 0) gets that floor value
  too, plus the optional ``collision_penalty`` (0 in the paper).
* Headway at standstill. Time headway S / v is undefined at v = 0; it is +inf there
  (a stopped follower is never "too close in time"), so F_headway = 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime import constants as C


def time_to_collision_s(spacing_m: np.ndarray, relative_speed_mps: np.ndarray) -> np.ndarray:
    """TTC in s: spacing / closing speed when closing, +inf when the gap holds or opens.

    ``relative_speed_mps`` is leader minus follower speed, so closing means it is < 0.
    A non-positive spacing (collision) gives 0.
    """
    spacing_m = np.asarray(spacing_m, dtype=np.float64)
    closing_mps = -np.asarray(relative_speed_mps, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        ttc = np.where(closing_mps > 0.0, spacing_m / np.where(closing_mps > 0.0, closing_mps, 1.0), np.inf)
    return np.where(spacing_m <= 0.0, 0.0, ttc)


def time_headway_s(spacing_m: np.ndarray, follower_speed_mps: np.ndarray) -> np.ndarray:
    """Time headway S / v in s; +inf where the follower stands still (v <= 0)."""
    spacing_m = np.asarray(spacing_m, dtype=np.float64)
    speed = np.asarray(follower_speed_mps, dtype=np.float64)
    moving = speed > 0.0
    return np.where(moving, spacing_m / np.where(moving, speed, 1.0), np.inf)


def jerk_mps3(accel_mps2: np.ndarray, accel_prev_mps2: np.ndarray, dt_s: float = C.DT_S) -> np.ndarray:
    """Jerk (a(t) - a(t-1)) / dt in m/s^3."""
    return (np.asarray(accel_mps2, dtype=np.float64) - np.asarray(accel_prev_mps2, dtype=np.float64)) / dt_s


def f_ttc(ttc_s: np.ndarray, threshold_s: float = C.TTC_THRESHOLD_S, floor_s: float = C.TTC_FLOOR_S) -> np.ndarray:
    """Safety feature: log(TTC / 7) for TTC <= 7 s (TTC floored at 0.01 s), else 0."""
    ttc = np.asarray(ttc_s, dtype=np.float64)
    danger = ttc <= threshold_s  # NaN compares False: no penalty from undefined TTC
    return np.where(danger, np.log(np.maximum(np.where(danger, ttc, threshold_s), floor_s) / threshold_s), 0.0)


def f_headway(
    headway_s: np.ndarray, mu: float = C.HEADWAY_LOGNORM_MU, sigma: float = C.HEADWAY_LOGNORM_SIGMA
) -> np.ndarray:
    """Efficiency feature: the lognormal pdf of the headway (0 for headway <= 0 or +inf)."""
    h = np.asarray(headway_s, dtype=np.float64)
    valid = np.isfinite(h) & (h > 0.0)
    hv = np.where(valid, h, 1.0)
    pdf = np.exp(-((np.log(hv) - mu) ** 2) / (2.0 * sigma**2)) / (hv * sigma * math.sqrt(2.0 * math.pi))
    return np.where(valid, pdf, 0.0)


def f_jerk(jerk: np.ndarray, base: float = C.JERK_BASE_M2PS6) -> np.ndarray:
    """Comfort feature: jerk^2 / 3600."""
    return np.asarray(jerk, dtype=np.float64) ** 2 / base


@dataclass(frozen=True)
class RewardConfig:
    """Reward constants and weights; the defaults are the paper's."""

    ttc_threshold_s: float = C.TTC_THRESHOLD_S
    """Upper TTC for the safety penalty, eq. (ttcfeature); 10th percentile of NGSIM TTC."""
    headway_mu: float = C.HEADWAY_LOGNORM_MU
    """Lognormal mu of the headway feature, eq. (hdwfeature)."""
    headway_sigma: float = C.HEADWAY_LOGNORM_SIGMA
    """Lognormal sigma of the headway feature, eq. (hdwfeature)."""
    jerk_base_m2ps6: float = C.JERK_BASE_M2PS6
    """Divisor of the squared jerk, eq. (jerkfeature)."""
    w_ttc: float = C.W_TTC
    w_headway: float = C.W_HEADWAY
    w_jerk: float = C.W_JERK
    collision_penalty: float = 0.0
    """Subtracted at the step of a collision (S <= 0). The paper has none (0)."""
    ttc_floor_s: float = C.TTC_FLOOR_S
    """TTC is floored here before the log so F_TTC stays finite (deviation)."""


@dataclass(frozen=True)
class RewardTerms:
    """The reward and its three features, each an array of the input's shape."""

    reward: np.ndarray
    f_ttc: np.ndarray
    f_headway: np.ndarray
    f_jerk: np.ndarray


def reward_terms(
    spacing_m: np.ndarray,
    follower_speed_mps: np.ndarray,
    relative_speed_mps: np.ndarray,
    jerk: np.ndarray,
    config: RewardConfig = RewardConfig(),
) -> RewardTerms:
    """Paper reward at a state (S, v, dV) reached with the given jerk, eq. (totalfeature)."""
    ttc = f_ttc(time_to_collision_s(spacing_m, relative_speed_mps), config.ttc_threshold_s, config.ttc_floor_s)
    hw = f_headway(time_headway_s(spacing_m, follower_speed_mps), config.headway_mu, config.headway_sigma)
    jk = f_jerk(jerk, config.jerk_base_m2ps6)
    r = config.w_ttc * ttc + config.w_headway * hw - config.w_jerk * jk
    if config.collision_penalty:
        r = r - config.collision_penalty * (np.asarray(spacing_m) <= 0.0)
    return RewardTerms(r, ttc, hw, jk)
