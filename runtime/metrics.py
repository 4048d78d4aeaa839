"""The one metric module: scores human drivers and every controller the same way.

All figures come from the realised trajectory (spacing, follower and leader speed), so a
controller and the humans who drove the same events are comparable:

* ``min_ttc_below_5s_share``: share of events whose minimum TTC over all steps < 5 s.
* ``headway_1_2s_share``: share of steps with time headway S / v in [1, 2] s
  (a standing follower has headway +inf, outside the band).
* ``headway_p1_s``, ``headway_p99_s``: 1st and 99th percentile of the finite headways.
* ``jerk_abs_p99_mps3``: 99th percentile of |jerk|, a = dv/dt and jerk = da/dt from the
  speed trace.
* ``mean_step_reward``: the paper's reward, averaged over steps; step t is scored at the
  state s(t+1) with the jerk (a(t) - a(t-1)) / dt, for t = 1 .. T-2 (step 0 has no
  previous acceleration in the data, so it is left out for everyone).
* ``mean_speed_ratio``: mean follower speed / mean leader speed, over all steps.
* ``spacing_rmse_m``: RMSE of the spacing against the human trajectory of the same event.
* ``collisions``: events in which the spacing reached 0.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from runtime import constants as C
from runtime.reward import RewardConfig, reward_terms, time_headway_s, time_to_collision_s
from runtime.simulation import Trajectories

METRIC_KEYS: tuple[str, ...] = (
    "events",
    "steps",
    "collisions",
    "min_ttc_below_5s_share",
    "headway_1_2s_share",
    "headway_p1_s",
    "headway_p99_s",
    "jerk_abs_p99_mps3",
    "mean_step_reward",
    "mean_f_ttc",
    "mean_f_headway",
    "mean_f_jerk",
    "mean_speed_ratio",
    "spacing_rmse_m",
)


def _valid_mask(lengths: np.ndarray, width: int, start: int = 0, end_offset: int = 0) -> np.ndarray:
    cols = np.arange(width)[None, :]
    return (cols >= start) & (cols < (lengths[:, None] - end_offset))


def score(traj: Trajectories, human: Trajectories | None = None, reward: RewardConfig = RewardConfig(),
          dt_s: float = C.DT_S) -> dict[str, Any]:
    """Metrics of a set of trajectories (keys ``METRIC_KEYS``); ``human`` adds spacing RMSE."""
    s, v, vl, n_t = traj.spacing_m, traj.follower_speed_mps, traj.leader_speed_mps, traj.lengths
    width = s.shape[1]
    valid = _valid_mask(n_t, width)
    ttc = np.where(valid, time_to_collision_s(s, vl - v), np.inf)
    min_ttc = ttc.min(axis=1)
    headway = time_headway_s(s, v)[valid]
    finite_hw = headway[np.isfinite(headway)]

    accel = np.diff(v, axis=1) / dt_s  # a(t), t = 0 .. T-2
    jerk = np.diff(accel, axis=1) / dt_s  # jerk at t = 1 .. T-2
    jerk_valid = _valid_mask(n_t, width - 2, end_offset=2) if width >= 3 else np.zeros((len(n_t), 0), bool)
    jerk_vals = jerk[jerk_valid]
    # reward of step t (t = 1 .. T-2) at state t+1 with jerk(t): index t+1 of s, v
    terms = reward_terms(s[:, 2:], v[:, 2:], (vl - v)[:, 2:], jerk, reward) if width >= 3 else None

    def mean(x: np.ndarray) -> float:
        return float(x[jerk_valid].mean()) if terms is not None and jerk_valid.any() else float("nan")

    out: dict[str, Any] = {
        "events": int(len(n_t)),
        "steps": int(valid.sum()),
        "collisions": int(np.asarray(traj.collided).sum()),
        "min_ttc_below_5s_share": float((min_ttc < C.MIN_TTC_DANGER_S).mean()),
        "headway_1_2s_share": float(((headway >= C.HEADWAY_BAND_S[0]) & (headway <= C.HEADWAY_BAND_S[1])).mean()),
        "headway_p1_s": float(np.percentile(finite_hw, 1)) if finite_hw.size else float("nan"),
        "headway_p99_s": float(np.percentile(finite_hw, 99)) if finite_hw.size else float("nan"),
        "jerk_abs_p99_mps3": float(np.percentile(np.abs(jerk_vals), 99)) if jerk_vals.size else float("nan"),
        "mean_step_reward": mean(terms.reward) if terms else float("nan"),
        "mean_f_ttc": mean(terms.f_ttc) if terms else float("nan"),
        "mean_f_headway": mean(terms.f_headway) if terms else float("nan"),
        "mean_f_jerk": mean(terms.f_jerk) if terms else float("nan"),
        "mean_speed_ratio": float(v[valid].mean() / max(vl[valid].mean(), 1e-9)),
        "spacing_rmse_m": float("nan"),
    }
    if human is not None:
        # over the steps both have (a rollout may stop early, or be cut shorter than the data)
        w = min(width, human.spacing_m.shape[1])
        both = valid[:, :w] & _valid_mask(human.lengths, w)
        diff2 = (s[:, :w] - human.spacing_m[:, :w]) ** 2
        out["spacing_rmse_m"] = float(np.sqrt(diff2[both].mean())) if both.any() else float("nan")
    return out


def min_ttc_per_event_s(traj: Trajectories) -> np.ndarray:
    """Minimum TTC of each event over its valid steps (for CDF figures)."""
    valid = _valid_mask(traj.lengths, traj.spacing_m.shape[1])
    ttc = time_to_collision_s(traj.spacing_m, traj.relative_speed_mps)
    return np.where(valid, ttc, np.inf).min(axis=1)
