"""Reward features of the paper, vectorised over numpy arrays.

    F_TTC     = log(TTC / 7)  if 0 < TTC <= 7 s, else 0        eq. (ttcfeature)
    F_headway = lognormal pdf(headway; mu, sigma)               eq. (hdwfeature)
    F_jerk    = jerk^2 / 3600                                   eq. (jerkfeature)
    r         = w1 F_TTC + w2 F_headway - w3 F_jerk             eq. (totalfeature)

Four deviations from the paper live in this module, described in docs/deviations.md
(the one list): the TTC sign (``time_to_collision_s``), the TTC floor (``f_ttc``), the
headway at standstill (``time_headway_s``) and the driving personalities
(``personality_reward``: the lognormal's mode moved to a target gap, sigma kept).

* Finite for any finite input. F_jerk is capped at the largest float and the reward is
  clamped to +-float max, so no input (however absurd) yields NaN or -inf; the
  lognormal pdf is computed in log space so sub-normal headways give 0, not 0/0.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.common.atomic import write_json_atomic
from runtime.kinematics import is_collision

_FLOAT_MAX = float(np.finfo(np.float64).max)


def time_to_collision_s(spacing_m: np.ndarray, relative_speed_mps: np.ndarray) -> np.ndarray:
    """TTC in s: spacing / closing speed when closing, +inf when the gap holds or opens.

    ``relative_speed_mps`` is leader minus follower speed, so closing means it is < 0.
    A non-positive spacing (collision) gives 0.
    """
    spacing_m = np.asarray(spacing_m, dtype=np.float64)
    closing_mps = -np.asarray(relative_speed_mps, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):  # overflow is a huge TTC: +inf, fine
        ttc = np.where(closing_mps > 0.0, spacing_m / np.where(closing_mps > 0.0, closing_mps, 1.0), np.inf)
    return np.where(is_collision(spacing_m), 0.0, ttc)


def time_headway_s(spacing_m: np.ndarray, follower_speed_mps: np.ndarray) -> np.ndarray:
    """Time headway S / v in s; +inf where the follower stands still (v <= 0)."""
    spacing_m = np.asarray(spacing_m, dtype=np.float64)
    speed = np.asarray(follower_speed_mps, dtype=np.float64)
    moving = speed > 0.0
    with np.errstate(over="ignore"):  # a crawling follower far behind: headway +inf, F_headway 0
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
    log_h = np.log(np.where(valid, h, 1.0))
    # The pdf in log space: the direct form divides 0 by a product that underflows to 0
    # for sub-normal headways (0/0 = NaN); exp of a very negative number is just 0.
    log_pdf = -((log_h - mu) ** 2) / (2.0 * sigma**2) - log_h - np.log(sigma * math.sqrt(2.0 * math.pi))
    return np.where(valid, np.exp(log_pdf), 0.0)


def f_jerk(jerk: np.ndarray, base: float = C.JERK_BASE_M2PS6) -> np.ndarray:
    """Comfort feature: jerk^2 / 3600 (capped at the largest float, never +inf)."""
    with np.errstate(over="ignore"):  # |jerk| > 1e154 squares to inf; the cap keeps it finite
        return np.minimum(np.square(np.asarray(jerk, dtype=np.float64)) / base, _FLOAT_MAX)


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

    def __post_init__(self) -> None:
        for name, value in self.to_dict().items():
            if not math.isfinite(value):
                raise ValueError(f"RewardConfig.{name} must be finite, got {value}")
        positive = ("ttc_threshold_s", "headway_sigma", "jerk_base_m2ps6", "ttc_floor_s")
        for name in positive:
            if getattr(self, name) <= 0.0:
                raise ValueError(f"RewardConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.ttc_floor_s >= self.ttc_threshold_s:
            raise ValueError(
                f"RewardConfig.ttc_floor_s ({self.ttc_floor_s}) must be below ttc_threshold_s ({self.ttc_threshold_s})"
            )

    def to_dict(self) -> dict[str, float]:
        """The constants as a flat dict of floats, the shape ``from_dict`` and JSON use."""
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, values: Mapping[str, Any], source: str = "reward config") -> RewardConfig:
        """Build from a dict of field names (missing fields keep the paper's value)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"{source}: unknown reward key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        try:
            return cls(**{k: float(v) for k, v in values.items()})
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{source}: {exc}") from None

    @classmethod
    def from_json(cls, path: str | Path) -> RewardConfig:
        """Read the JSON that ``cf-calibrate --write-config`` writes (or ``to_json``)."""
        path = Path(path)
        try:
            values = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as exc:  # RecursionError: JSON nested thousands deep
            raise ValueError(f"{path}: not a readable reward config JSON ({exc})") from None
        if not isinstance(values, dict):
            raise ValueError(f"{path}: a reward config is a JSON object of reward constants")
        return cls.from_dict(values, str(path))

    def to_json(self, path: str | Path) -> Path:
        """Write ``to_dict()`` as JSON, atomically (temporary file, then rename)."""
        return write_json_atomic(path, self.to_dict(), indent=2)


PERSONALITY_TARGET_GAP_S: dict[str, float] = {"relaxed": 1.75, "standard": 1.45, "aggressive": 1.25}
"""Target time gaps of the driving personalities, in s: openpilot's ``get_T_FOLLOW``
(selfdrive/controls/lib/longitudinal_mpc_lib, following distance per personality)."""
PAPER_PERSONALITY = "paper"
"""The paper's reward, unchanged (mode about 1.26 s): the default model's."""
PERSONALITIES: tuple[str, ...] = (PAPER_PERSONALITY, *PERSONALITY_TARGET_GAP_S)


def personality_gaps_text() -> str:
    """"relaxed 1.75 s, standard 1.45 s, aggressive 1.25 s": what the commands' --help says."""
    return ", ".join(f"{name} {gap:g} s" for name, gap in PERSONALITY_TARGET_GAP_S.items())


def headway_mode_s(mu: float = C.HEADWAY_LOGNORM_MU, sigma: float = C.HEADWAY_LOGNORM_SIGMA) -> float:
    """Mode of the lognormal headway feature, exp(mu - sigma^2): the headway F_headway rewards most."""
    return math.exp(mu - sigma**2)


def headway_mu_for_mode(mode_s: float, sigma: float = C.HEADWAY_LOGNORM_SIGMA) -> float:
    """The lognormal mu whose mode is ``mode_s`` for this sigma: log(mode) + sigma^2."""
    if not mode_s > 0.0:
        raise ValueError(f"a headway mode must be > 0 s, got {mode_s}")
    return math.log(mode_s) + sigma**2


def target_gap_s(personality: str) -> float:
    """The time gap a personality aims for: its target, or the paper reward's mode."""
    if personality == PAPER_PERSONALITY:
        return headway_mode_s()
    if personality not in PERSONALITY_TARGET_GAP_S:
        raise ValueError(f"unknown personality {personality!r}; choose from {', '.join(PERSONALITIES)}")
    return PERSONALITY_TARGET_GAP_S[personality]


def scoring_target_gap_s(personality: str | None) -> float | None:
    """The target gap that a model of ``personality`` is scored against (``runtime.scoring.metrics.score``'s
    ``target_gap_s``): the one answer of every command that scores (cf-eval, cf-export's card, the
    trainer's evaluations, cf-bench quality). A driving personality's target; None for the paper's
    reward and for no personality: its headway term is a distribution fitted to the data, not a
    target, and its bar (``runtime.scoring.quality.DEFAULT_BAR``) judges the 1-2 s share instead."""
    if personality is None or personality == PAPER_PERSONALITY:
        return None
    return target_gap_s(personality)


def personality_reward(personality: str = PAPER_PERSONALITY, **fields_: float) -> RewardConfig:
    """The paper's reward with the headway mode at the personality's target gap (sigma
    unchanged); ``"paper"`` is the paper's reward itself. ``fields_`` override other
    RewardConfig fields (e.g. ``w_jerk`` for training)."""
    if personality == PAPER_PERSONALITY:
        return RewardConfig(**fields_)
    return RewardConfig(headway_mu=headway_mu_for_mode(target_gap_s(personality)), **fields_)


class SlotRewardConfig:
    """One ``RewardConfig`` per simulator slot: each field an array (n_slots,), which
    ``reward_terms`` broadcasts like a scalar. Slot i is scored with
    ``configs[i // repeats]`` (a population of agents, each driving ``repeats`` slots)."""

    def __init__(self, configs: Sequence[RewardConfig], repeats: int = 1) -> None:
        if not configs or repeats < 1:
            raise ValueError("SlotRewardConfig needs at least one config and repeats >= 1")
        self.configs = tuple(configs)
        for f in fields(RewardConfig):
            setattr(self, f.name, np.repeat(np.array([getattr(c, f.name) for c in configs], dtype=np.float64),
                                            repeats))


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
    config: RewardConfig | SlotRewardConfig = RewardConfig(),
) -> RewardTerms:
    """Paper reward at a state (S, v, dV) reached with the given jerk, eq. (totalfeature).
    A ``SlotRewardConfig`` scores each element with its own constants."""
    ttc = f_ttc(time_to_collision_s(spacing_m, relative_speed_mps), config.ttc_threshold_s, config.ttc_floor_s)
    hw = f_headway(time_headway_s(spacing_m, follower_speed_mps), config.headway_mu, config.headway_sigma)
    jk = f_jerk(jerk, config.jerk_base_m2ps6)
    with np.errstate(over="ignore"):
        r = config.w_ttc * ttc + config.w_headway * hw - config.w_jerk * jk
        if np.any(config.collision_penalty):
            r = r - config.collision_penalty * is_collision(spacing_m)
    # Every feature is finite, but weights times an absurd jerk can still overflow: the
    # reward is promised finite for finite input, so clamp (NaN input stays NaN).
    return RewardTerms(np.clip(r, -_FLOAT_MAX, _FLOAT_MAX), ttc, hw, jk)
