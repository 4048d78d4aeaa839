"""Closed-loop car-following simulation over many events at once (numpy only).

The leader's speed is replayed from the data; the follower is moved by the paper's
kinematic update (``runtime.kinematics``) from the commanded acceleration, and each step
is scored with the paper's reward (``runtime.reward``). This one simulator is used by
the Gymnasium env and the vectorised training env (``train``), by evaluation and by the
runtime's replay source, so all of them give the same numbers.

Slots: the simulator holds ``n_slots`` followers, each driving one event at its own step
index, so finished events can be replaced by new ones (training) or left idle
(evaluation). Conventions, documented in the README:

* The reward of a step is computed at the state the action leads to, with the jerk of
  the realised acceleration against the previous one.
* The "previous acceleration" at the first step of an event is the human driver's
  first acceleration (v[1] - v[0]) / dt, so the first command is not charged a jerk for
  leaving an acceleration of 0 that the car never had.
* An event ends (truncated) at its last data row, or (terminated) on collision
  (``runtime.kinematics.is_collision``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from runtime import constants as C
from runtime.contracts import Controller
from runtime.data.events import (
    FOLLOWER_SPEED,
    LEADER_SPEED,
    RELATIVE_SPEED,
    SPACING,
    Event,
)
from runtime.kinematics import is_collision, kinematic_step
from runtime.reward import RewardConfig, RewardTerms, reward_terms


@dataclass
class StepResult:
    """What one step of every slot produced; inactive slots hold zeros / False."""

    observation: np.ndarray
    """(n_slots, 3) float32 next observation (spacing_m, follower_speed_mps, relative_speed_mps)."""
    terms: RewardTerms
    terminated: np.ndarray
    truncated: np.ndarray
    stepped: np.ndarray
    """Slots that were active and so actually moved this step."""
    accel_realised_mps2: np.ndarray

    @property
    def reward(self) -> np.ndarray:
        return self.terms.reward


def _as_matrices(events: Sequence[Event | np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    mats = [e.matrix if isinstance(e, Event) else np.asarray(e, dtype=np.float64) for e in events]
    if not mats:
        raise ValueError("no events to simulate")
    lengths = np.array([len(m) for m in mats], dtype=np.int64)
    data = np.empty((len(mats), int(lengths.max()), 4), dtype=np.float64)
    for i, m in enumerate(mats):
        data[i, : len(m)] = m
        data[i, len(m) :] = m[-1]
    return data, lengths


class BatchSimulator:
    """Many followers, each replaying one event's leader, stepped together."""

    def __init__(
        self,
        events: Sequence[Event | np.ndarray],
        n_slots: int | None = None,
        reward: RewardConfig = RewardConfig(),
        dt_s: float = C.DT_S,
    ) -> None:
        self.data, self.lengths = _as_matrices(events)
        self.n_events = len(self.lengths)
        self.n_slots = n_slots or self.n_events
        self.reward_config = reward
        self.dt_s = dt_s
        n = self.n_slots
        self.event_of_slot = np.full(n, -1, dtype=np.int64)
        self.t = np.zeros(n, dtype=np.int64)
        self.spacing_m = np.zeros(n)
        self.follower_speed_mps = np.zeros(n)
        self.relative_speed_mps = np.zeros(n)
        self.accel_prev_mps2 = np.zeros(n)
        self.active = np.zeros(n, dtype=bool)

    def load(self, slots: np.ndarray | Sequence[int], event_ids: np.ndarray | Sequence[int]) -> None:
        """Start ``event_ids`` at their first data row in ``slots``."""
        slots = np.asarray(slots, dtype=np.int64)
        ev = np.asarray(event_ids, dtype=np.int64)
        first = self.data[ev, 0]
        self.event_of_slot[slots] = ev
        self.t[slots] = 0
        self.spacing_m[slots] = first[:, SPACING]
        self.follower_speed_mps[slots] = first[:, FOLLOWER_SPEED]
        self.relative_speed_mps[slots] = first[:, RELATIVE_SPEED]
        self.accel_prev_mps2[slots] = (self.data[ev, 1, FOLLOWER_SPEED] - first[:, FOLLOWER_SPEED]) / self.dt_s
        self.active[slots] = True

    def load_all(self) -> None:
        """One slot per event, in order (needs n_slots == n_events)."""
        if self.n_slots != self.n_events:
            raise ValueError("load_all needs one slot per event")
        self.load(np.arange(self.n_events), np.arange(self.n_events))

    def observation(self) -> np.ndarray:
        """(n_slots, 3) float32: spacing_m, follower_speed_mps, relative_speed_mps."""
        return np.stack([self.spacing_m, self.follower_speed_mps, self.relative_speed_mps], axis=1).astype(np.float32)

    def leader_speed_mps(self) -> np.ndarray:
        """The leader's speed now, from the data, per slot."""
        ev = np.maximum(self.event_of_slot, 0)
        return self.data[ev, self.t, LEADER_SPEED]

    def step(self, accel_mps2: np.ndarray) -> StepResult:
        """Apply one acceleration per slot (clipped to the paper's bounds); idle slots ignore it."""
        accel = np.clip(np.nan_to_num(np.asarray(accel_mps2, dtype=np.float64).reshape(self.n_slots), nan=0.0),
                        C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)
        act = self.active
        ev = np.maximum(self.event_of_slot, 0)
        t_next = np.minimum(self.t + 1, self.lengths[ev] - 1)
        leader_next = self.data[ev, t_next, LEADER_SPEED]
        nxt = kinematic_step(self.spacing_m, self.follower_speed_mps, self.relative_speed_mps, leader_next, accel,
                             self.dt_s)
        jerk = (nxt.accel_realised_mps2 - self.accel_prev_mps2) / self.dt_s
        terms = reward_terms(nxt.spacing_m, nxt.follower_speed_mps, nxt.relative_speed_mps, jerk, self.reward_config)
        zero = np.zeros(self.n_slots)
        terms = RewardTerms(*(np.where(act, np.broadcast_to(x, (self.n_slots,)), zero) for x in
                              (terms.reward, terms.f_ttc, terms.f_headway, terms.f_jerk)))
        self.spacing_m = np.where(act, nxt.spacing_m, self.spacing_m)
        self.follower_speed_mps = np.where(act, nxt.follower_speed_mps, self.follower_speed_mps)
        self.relative_speed_mps = np.where(act, nxt.relative_speed_mps, self.relative_speed_mps)
        self.accel_prev_mps2 = np.where(act, nxt.accel_realised_mps2, self.accel_prev_mps2)
        self.t = np.where(act, t_next, self.t)
        terminated = act & is_collision(self.spacing_m)
        truncated = act & ~terminated & (self.t >= self.lengths[ev] - 1)
        self.active = act & ~(terminated | truncated)
        return StepResult(self.observation(), terms, terminated, truncated, act.copy(),
                          np.where(act, nxt.accel_realised_mps2, 0.0))


@dataclass
class Trajectories:
    """Closed-loop (or human) trajectories, padded: arrays (N, T_max), valid up to ``lengths``."""

    spacing_m: np.ndarray
    follower_speed_mps: np.ndarray
    leader_speed_mps: np.ndarray
    lengths: np.ndarray
    collided: np.ndarray
    accel_command_mps2: np.ndarray | None = None
    """The controller's commands (N, T_max - 1) where known (not for humans)."""

    @property
    def relative_speed_mps(self) -> np.ndarray:
        return self.leader_speed_mps - self.follower_speed_mps

    @classmethod
    def human(cls, events: Sequence[Event | np.ndarray]) -> Trajectories:
        """The recorded human trajectories of the events."""
        data, lengths = _as_matrices(events)
        spacing = data[:, :, SPACING]
        return cls(spacing, data[:, :, FOLLOWER_SPEED], data[:, :, LEADER_SPEED], lengths,
                   is_collision(np.where(np.arange(data.shape[1]) < lengths[:, None], spacing, 1.0)).any(axis=1))


def rollout(controller: Controller, events: Sequence[Event | np.ndarray], reward: RewardConfig = RewardConfig()
            ) -> Trajectories:
    """Drive every event closed loop with ``controller``, all events at once."""
    sim = BatchSimulator(events, reward=reward)
    sim.load_all()
    n, t_max = sim.n_events, sim.data.shape[1]
    spacing = np.repeat(sim.spacing_m[:, None], t_max, axis=1)
    speed = np.repeat(sim.follower_speed_mps[:, None], t_max, axis=1)
    commands = np.zeros((n, max(t_max - 1, 0)))
    lengths = np.ones(n, dtype=np.int64)
    collided = np.zeros(n, dtype=bool)
    controller.reset(n)
    rows = np.arange(n)
    while sim.active.any():
        obs = sim.observation()
        accel = np.asarray(controller.act(obs), dtype=np.float64).reshape(n)
        t = sim.t.copy()
        res = sim.step(accel)
        idx = rows[res.stepped]
        commands[idx, t[idx]] = np.clip(np.nan_to_num(accel[idx], nan=0.0), C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)  # as step() applied it
        spacing[idx, t[idx] + 1] = sim.spacing_m[idx]
        speed[idx, t[idx] + 1] = sim.follower_speed_mps[idx]
        lengths[idx] = t[idx] + 2
        collided |= res.terminated
    # pad beyond each length with the last valid value, like the human trajectories
    cols = np.arange(t_max)[None, :]
    last = lengths[:, None] - 1
    spacing = np.where(cols <= last, spacing, np.take_along_axis(spacing, last, axis=1))
    speed = np.where(cols <= last, speed, np.take_along_axis(speed, last, axis=1))
    return Trajectories(spacing, speed, sim.data[:, :, LEADER_SPEED].copy(), lengths, collided, commands)
