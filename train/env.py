"""The car-following environment: a Gymnasium env over one event at a time, and a
vectorised numpy version that drives many events at once for training and evaluation.

Both are thin wrappers around ``runtime.simulation.BatchSimulator`` (the paper's
kinematic update, eq. (update), and reward, eq. (totalfeature)), so they give the same
numbers as each other and as the runtime's replay.

Observation: float32 (spacing_m, follower_speed_mps, relative_speed_mps). Action: the
follower's acceleration in [-3, 3] m/s^2. The leader's speed is replayed from the data.
An event is terminated on collision (spacing <= 0) and truncated at its last data row.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from runtime import constants as C
from runtime.data.events import Event
from runtime.reward import RewardConfig
from runtime.simulation import BatchSimulator

OBS_LOW = np.array([-np.inf, 0.0, -np.inf], dtype=np.float32)
"""Spacing is negative only after a collision; speed never is (a car does not reverse)."""
OBS_HIGH = np.array([np.inf, np.inf, np.inf], dtype=np.float32)


def observation_space() -> spaces.Box:
    return spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)


def action_space() -> spaces.Box:
    return spaces.Box(np.float32(C.ACCEL_MIN_MPS2), np.float32(C.ACCEL_MAX_MPS2), shape=(1,), dtype=np.float32)


class CarFollowingEnv(gym.Env):
    """Drive the follower of one NGSIM event per episode.

    ``reset(seed=..., options={"event": i})`` starts event ``i`` at its first data row;
    without that option the event is drawn from the env's seeded ``np_random``.
    ``info`` carries the reward's terms (``f_ttc``, ``f_headway``, ``f_jerk``), the event
    index and the step index.
    """

    metadata = {"render_modes": [], "render_fps": C.CONTROL_RATE_HZ}

    def __init__(self, events: Sequence[Event | np.ndarray], reward_config: RewardConfig = RewardConfig()) -> None:
        super().__init__()
        self.sim = BatchSimulator(events, n_slots=1, reward=reward_config)
        self.observation_space = observation_space()
        self.action_space = action_space()
        self.event_index = -1
        self._slot = np.zeros(1, dtype=np.int64)
        self._accel = np.zeros(1, dtype=np.float64)

    @property
    def n_events(self) -> int:
        return self.sim.n_events

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "event" in options:
            event = int(options["event"])
            if not 0 <= event < self.n_events:
                raise ValueError(f"event {event} out of range: this env has {self.n_events} events")
        else:
            event = int(self.np_random.integers(self.n_events))
        self.event_index = event
        self.sim.load(self._slot, np.array([event]))
        return self.sim.observation()[0], {"event": event, "step": 0}

    def step(self, action):
        if not self.sim.active[0]:
            raise RuntimeError("step() after the event ended: call reset()")
        self._accel[0] = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        res = self.sim.step(self._accel)
        info = {
            "event": self.event_index,
            "step": int(self.sim.t[0]),
            "f_ttc": float(res.terms.f_ttc[0]),
            "f_headway": float(res.terms.f_headway[0]),
            "f_jerk": float(res.terms.f_jerk[0]),
        }
        return res.observation[0], float(res.reward[0]), bool(res.terminated[0]), bool(res.truncated[0]), info


class VecCarFollowingEnv:
    """Many events at once: ``n_envs`` slots over a queue of events.

    ``start(order)`` queues event indices; each slot that finishes (collision or end of
    event) loads the next queued event straight away, so the slots stay busy until the
    queue is empty. ``step`` returns, per slot, the transition just made; ``obs`` is then
    the observation to act on next (a fresh event's first row where one was loaded).
    Idle slots (queue empty) report ``stepped = False`` and ignore their action.
    """

    def __init__(self, events: Sequence[Event | np.ndarray], n_envs: int,
                 reward_config: RewardConfig = RewardConfig()) -> None:
        if n_envs < 1:
            raise ValueError("n_envs must be >= 1")
        self.sim = BatchSimulator(events, n_slots=n_envs, reward=reward_config)
        self.n_envs = n_envs
        self.n_events = self.sim.n_events
        self._queue = np.zeros(0, dtype=np.int64)
        self._next = 0
        self.obs = np.zeros((n_envs, 3), dtype=np.float32)

    @property
    def done(self) -> bool:
        """Every queued event has been driven to its end."""
        return self._next >= len(self._queue) and not self.sim.active.any()

    @property
    def event_of_slot(self) -> np.ndarray:
        return self.sim.event_of_slot

    def start(self, order: Sequence[int] | np.ndarray) -> np.ndarray:
        """Queue these events (indices) and load the first ``n_envs`` of them."""
        self._queue = np.asarray(order, dtype=np.int64)
        self.sim.active[:] = False
        self.sim.event_of_slot[:] = -1
        k = min(self.n_envs, len(self._queue))
        self.sim.load(np.arange(k), self._queue[:k])
        self._next = k
        self.obs = self.sim.observation()
        return self.obs

    def step(self, accel_mps2: np.ndarray):
        """(next_obs, reward, terminated, truncated, stepped, terms) of this step, per slot.

        ``next_obs`` is the state the action led to (before any new event was loaded), as
        a replay transition needs.
        """
        res = self.sim.step(accel_mps2)
        ended = res.terminated | res.truncated
        if ended.any() and self._next < len(self._queue):
            slots = np.flatnonzero(ended)[: len(self._queue) - self._next]
            self.sim.load(slots, self._queue[self._next:self._next + len(slots)])
            self._next += len(slots)
        self.obs = self.sim.observation()
        return res.observation, res.reward, res.terminated, res.truncated, res.stepped, res.terms
