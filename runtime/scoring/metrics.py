"""The one metric module: scores human drivers and every controller the same way.

All figures come from the realised trajectory (spacing, follower and leader speed), so a
controller and the humans who drove the same events are comparable:

* ``min_ttc_below_5s_share``: share of events whose minimum TTC over all steps < 5 s.
* ``headway_1_2s_share``: share of steps with time headway S / v in [1, 2] s
  (a standing follower has headway +inf, outside the band).
* ``headway_p1_s``, ``headway_median_s``, ``headway_p99_s``: 1st, 50th and 99th percentile
  of the finite headways.
* with a personality's ``target_gap_s``: ``headway_within_0_5s_of_target_share``, the share
  of steps whose headway is within +-0.5 s (``TARGET_GAP_BAND_S``) of it.
* ``jerk_abs_p99_mps3``: 99th percentile of |jerk|, a = dv/dt and jerk = da/dt from the
  speed trace.
* ``mean_step_reward``: the paper's reward, averaged over steps; step t is scored at the
  state s(t+1) with the jerk (a(t) - a(t-1)) / dt, for t = 1 .. T-2 (step 0 has no
  previous acceleration in the data, so it is left out for everyone).
* ``mean_speed_ratio``: mean follower speed / mean leader speed, over all steps.
* ``spacing_rmse_m``: RMSE of the spacing against the human trajectory of the same event.
* ``collisions``: events in which the spacing reached 0.

Every figure is computed on the trajectories' flat arrays (every event's steps one after
the other, ``Trajectories.*_steps``), never on arrays padded to the longest event, so the
memory follows the number of steps, not events x longest event. The values that enter each mean and
percentile are the same, in the same order, as those the padded arrays gave.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from runtime import constants as C
from runtime.scoring.reward import RewardConfig, reward_terms, time_headway_s, time_to_collision_s
from runtime.simulation import Trajectories, segment_min

METRIC_KEYS: tuple[str, ...] = (
    "events",
    "steps",
    "collisions",
    "min_ttc_below_5s_share",
    "headway_1_2s_share",
    "headway_p1_s",
    "headway_median_s",
    "headway_p99_s",
    "jerk_abs_p99_mps3",
    "mean_step_reward",
    "mean_f_ttc",
    "mean_f_headway",
    "mean_f_jerk",
    "mean_speed_ratio",
    "spacing_rmse_m",
)


TARGET_GAP_KEYS: tuple[str, ...] = ("target_gap_s", "headway_within_0_5s_of_target_share")
"""Added by ``score(..., target_gap_s=...)``."""
TARGET_GAP_BAND_S = 0.5
"""Half-width of the band around a personality's target gap counted by
``headway_within_0_5s_of_target_share``."""


def _within(lengths: np.ndarray, total: int, end_offset: int) -> np.ndarray:
    """For the flat array of ``total`` values, one per step of consecutive events of these
    lengths (or a few less at the end): True where the step is more than ``end_offset``
    steps from its event's end."""
    lengths = np.asarray(lengths, dtype=np.int64)
    pos = np.arange(int(lengths.sum())) - np.repeat(np.cumsum(lengths) - lengths, lengths)
    return (pos < np.repeat(lengths, lengths) - end_offset)[:total]


def score(traj: Trajectories, human: Trajectories | None = None, reward: RewardConfig = RewardConfig(),
          dt_s: float = C.DT_S, target_gap_s: float | None = None) -> dict[str, Any]:
    """Metrics of a set of trajectories (keys ``METRIC_KEYS``); ``human`` adds spacing RMSE;
    ``target_gap_s`` adds ``TARGET_GAP_KEYS``."""
    s, v, vl, n_t = traj.spacing_steps, traj.follower_speed_steps, traj.leader_speed_steps, traj.lengths
    min_ttc = segment_min(time_to_collision_s(s, vl - v), n_t)
    headway = time_headway_s(s, v)
    finite_hw = headway[np.isfinite(headway)]

    # a(t) = dv/dt, jerk(t) = da/dt; differences across two events are dropped by the mask
    jerk = np.diff(np.diff(v) / dt_s) / dt_s
    jerk_valid = _within(n_t, len(jerk), end_offset=2)  # jerk at t = 1 .. T-2 of each event
    jerk_vals = jerk[jerk_valid]
    # reward of step t (t = 1 .. T-2) at state t+1 with jerk(t): index t+1 of s, v
    at = np.flatnonzero(jerk_valid) + 2
    terms = reward_terms(s[at], v[at], (vl - v)[at], jerk_vals, reward)

    def mean(x: np.ndarray) -> float:
        return float(x.mean()) if x.size else float("nan")

    out: dict[str, Any] = {
        "events": int(len(n_t)),
        "steps": int(n_t.sum()),
        "collisions": int(np.asarray(traj.collided).sum()),
        "min_ttc_below_5s_share": float((min_ttc < C.MIN_TTC_DANGER_S).mean()),
        "headway_1_2s_share": float(((headway >= C.HEADWAY_BAND_S[0]) & (headway <= C.HEADWAY_BAND_S[1])).mean()),
        "headway_p1_s": float(np.percentile(finite_hw, 1)) if finite_hw.size else float("nan"),
        "headway_median_s": float(np.percentile(finite_hw, 50)) if finite_hw.size else float("nan"),
        "headway_p99_s": float(np.percentile(finite_hw, 99)) if finite_hw.size else float("nan"),
        "jerk_abs_p99_mps3": float(np.percentile(np.abs(jerk_vals), 99)) if jerk_vals.size else float("nan"),
        "mean_step_reward": mean(terms.reward),
        "mean_f_ttc": mean(terms.f_ttc),
        "mean_f_headway": mean(terms.f_headway),
        "mean_f_jerk": mean(terms.f_jerk),
        "mean_speed_ratio": float(v.mean() / max(vl.mean(), 1e-9)),
        "spacing_rmse_m": float("nan"),
    }
    if target_gap_s is not None:
        out["target_gap_s"] = float(target_gap_s)
        out["headway_within_0_5s_of_target_share"] = float((np.abs(headway - target_gap_s) <= TARGET_GAP_BAND_S).mean())
    if human is not None:
        # over the steps both have (a rollout may stop early, or be cut shorter than the data)
        if len(human.lengths) != len(n_t):
            raise ValueError(f"human trajectories of {len(human.lengths)} events against {len(n_t)} events")
        both = np.minimum(n_t, human.lengths)
        pos = np.arange(int(both.sum())) - np.repeat(np.cumsum(both) - both, both)
        diff2 = (s[np.repeat(traj.starts, both) + pos] - human.spacing_steps[np.repeat(human.starts, both) + pos]) ** 2
        out["spacing_rmse_m"] = float(np.sqrt(diff2.mean())) if diff2.size else float("nan")
    return out


def min_ttc_per_event_s(traj: Trajectories) -> np.ndarray:
    """Minimum TTC of each event over its valid steps (for CDF figures)."""
    return segment_min(time_to_collision_s(traj.spacing_steps, traj.leader_speed_steps - traj.follower_speed_steps),
                       traj.lengths)
