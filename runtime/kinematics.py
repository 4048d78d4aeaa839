"""Kinematic point-mass update of the paper, eq. (update), vectorised over events.

    v(t+1)  = v(t) + a(t) dt                 (never below 0: a car does not reverse)
    dV(t+1) = v_leader(t+1) - v(t+1)
    S(t+1)  = S(t) + (dV(t) + dV(t+1)) / 2 dt

Every function takes numpy arrays of any matching shape (a batch of events) or scalars;
the scalar case runs the same code. A collision is S <= 0.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from runtime.constants import DT_S


class KinematicState(NamedTuple):
    """The follower's state after one update, plus the acceleration actually realised."""

    spacing_m: np.ndarray
    follower_speed_mps: np.ndarray
    relative_speed_mps: np.ndarray
    """Leader minus follower speed; positive means the gap is opening."""
    accel_realised_mps2: np.ndarray
    """(v(t+1) - v(t)) / dt: differs from the command only where the speed hit 0."""


def kinematic_step(
    spacing_m: np.ndarray,
    follower_speed_mps: np.ndarray,
    relative_speed_mps: np.ndarray,
    leader_speed_next_mps: np.ndarray,
    accel_mps2: np.ndarray,
    dt_s: float = DT_S,
) -> KinematicState:
    """Advance the follower by one step of ``dt_s`` under acceleration ``accel_mps2``."""
    spacing_m = np.asarray(spacing_m, dtype=np.float64)
    follower_speed_mps = np.asarray(follower_speed_mps, dtype=np.float64)
    relative_speed_mps = np.asarray(relative_speed_mps, dtype=np.float64)
    speed_next = np.maximum(follower_speed_mps + np.asarray(accel_mps2, dtype=np.float64) * dt_s, 0.0)
    rel_next = np.asarray(leader_speed_next_mps, dtype=np.float64) - speed_next
    spacing_next = spacing_m + 0.5 * (relative_speed_mps + rel_next) * dt_s
    accel_realised = (speed_next - follower_speed_mps) / dt_s
    return KinematicState(spacing_next, speed_next, rel_next, accel_realised)


def is_collision(spacing_m: np.ndarray) -> np.ndarray:
    """True where the follower has reached the leader (spacing <= 0 m)."""
    return np.asarray(spacing_m) <= 0.0
