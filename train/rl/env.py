"""The car-following environment for Gymnasium: one event at a time, and a vector env that
drives many events at once (the population trainer's env).

    import train.rl.env, gymnasium
    env = gymnasium.make("CarFollowing-v0")                       # or "train.rl.env:CarFollowing-v0"
    envs = gymnasium.make_vec("CarFollowing-v0", num_envs=16, vectorization_mode="vector_entry_point")

Both are thin wrappers around ``runtime.simulation.BatchSimulator`` (the paper's
kinematic update, eq. (update), and reward, eq. (totalfeature)), so they give the same
numbers as each other and as the runtime's replay.

Observation: float32 (spacing_m, follower_speed_mps, relative_speed_mps). Action: the
follower's acceleration in [-3, 3] m/s^2. The leader's speed is replayed from the data.
An event is terminated on collision (spacing <= 0) and truncated at its last data row.
Without ``events``, both drive the training split of the NGSIM events (data/ngsim or
$CF_DATA_DIR), else the bundled scenarios.

Registration: importing this module registers ``CarFollowing-v0`` (entry point
``train.rl.env:CarFollowingEnv``, vector entry point ``train.rl.env:CarFollowingVectorEnv``).
Gymnasium 1.x has no plugin discovery (0.29's ``gymnasium.envs`` entry-point group is
gone), so ``gymnasium.make("CarFollowing-v0")`` needs ``import train.rl.env`` first, or the id
written as ``"train.rl.env:CarFollowing-v0"``, which imports it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from runtime import constants as C
from runtime.data.events import Event
from runtime.plant import PlantConfig
from runtime.scoring.reward import RewardConfig, RewardTerms, SlotRewardConfig
from runtime.simulation import BatchSimulator

ENV_ID = "CarFollowing-v0"
OBS_LOW = np.array([-np.inf, 0.0, -np.inf], dtype=np.float32)
"""Spacing is negative only after a collision; speed never is (a car does not reverse)."""
OBS_HIGH = np.array([np.inf, np.inf, np.inf], dtype=np.float32)


def observation_space() -> spaces.Box:
    return spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)


def action_space() -> spaces.Box:
    return spaces.Box(np.float32(C.ACCEL_MIN_MPS2), np.float32(C.ACCEL_MAX_MPS2), shape=(1,), dtype=np.float32)


def default_training_events() -> list:
    """The training split of the NGSIM events when the files are there, else the bundled
    scenarios (``runtime.data.selection.choose_events`` decides)."""
    from runtime.data.events import EventSet
    from runtime.data.selection import choose_events
    from runtime.data.split import split_for

    choice = choose_events()
    if choice.note is not None:  # the bundled scenarios
        return list(choice.events)
    events = EventSet(choice.events)
    return list(split_for(events).part(events, "train"))


class CarFollowingEnv(gym.Env):
    """Drive the follower of one event per episode.

    ``reset(seed=..., options={"event": i})`` starts event ``i`` at its first data row;
    without that option the event is drawn from the env's seeded ``np_random``.
    ``info`` carries the reward's terms (``f_ttc``, ``f_headway``, ``f_jerk``), the event
    index and the step index.
    """

    metadata = {"render_modes": [], "render_fps": C.CONTROL_RATE_HZ}

    def __init__(self, events: Sequence[Event | np.ndarray] | None = None,
                 reward_config: RewardConfig = RewardConfig()) -> None:
        super().__init__()
        self.sim = BatchSimulator(default_training_events() if events is None else events, n_slots=1,
                                  reward=reward_config)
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


class Transitions(NamedTuple):
    """One step of every slot, before finished slots load their next event."""

    next_obs: np.ndarray
    """(n, 3) float32: the state each action led to (the replay's s')."""
    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    terms: RewardTerms
    accel_realised_mps2: np.ndarray
    """The acceleration the follower actually had (differs from the command only at v = 0)."""


class CarFollowingVectorEnv(VectorEnv):
    """``num_envs`` slots over the events, in groups: each group has its own reward config
    and its own event queue (a population's agent is a group of ``num_envs / groups`` slots).

    Autoreset mode: ``AutoresetMode.SAME_STEP`` (``metadata["autoreset_mode"]``). A slot whose
    event ended (collision: terminated; last data row: truncated) loads its group's next
    event within the same ``step``: the returned observation is the new event's first row,
    and ``infos["final_obs"]`` (float32 (num_envs, 3); valid where ``infos["_final_obs"]``)
    holds the state the event ended in. A group drives its events in a random order, the
    next order when all are driven (``episodes[g]`` counts the orders begun). ``infos`` also
    hold the reward terms ``f_ttc``, ``f_headway``, ``f_jerk`` of every slot.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, events: Sequence[Event | np.ndarray] | None = None, num_envs: int = 1,
                 reward_config: RewardConfig | Sequence[RewardConfig] = RewardConfig(), shuffle: bool = True,
                 orders: Callable[[int, int], np.ndarray] | None = None, plant: PlantConfig = PlantConfig()) -> None:
        """``reward_config``: one config, or one per group (``num_envs`` must be a multiple of
        their number). ``orders(group, n_events)``: a group's next event order (default: a
        permutation from the env's ``np_random``, or in file order without ``shuffle``).
        ``plant``: the simulated car (default: the paper's ideal plant)."""
        configs = [reward_config] if isinstance(reward_config, RewardConfig) else list(reward_config)
        if num_envs < 1 or num_envs % len(configs):
            raise ValueError(f"num_envs {num_envs} must be >= 1 and a multiple of the {len(configs)} reward configs")
        self.num_envs, self.n_groups = num_envs, len(configs)
        self.slots_per_group = num_envs // len(configs)
        rewards = configs[0] if len(configs) == 1 else SlotRewardConfig(configs, self.slots_per_group)
        self.sim = BatchSimulator(default_training_events() if events is None else events, n_slots=num_envs,
                                  reward=rewards, plant=plant)
        self.n_events = self.sim.n_events
        self.single_observation_space, self.single_action_space = observation_space(), action_space()
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.group_of_slot = np.repeat(np.arange(self.n_groups), self.slots_per_group)
        self.shuffle, self._orders = shuffle, orders
        self._queue = [np.zeros(0, dtype=np.int64)] * self.n_groups
        self._next = np.zeros(self.n_groups, dtype=np.int64)
        self.episodes = np.zeros(self.n_groups, dtype=np.int64)

    def _next_event(self, group: int) -> int:
        if self._next[group] >= len(self._queue[group]):
            if self._orders is not None:
                order = self._orders(group, self.n_events)
            elif self.shuffle:
                order = self.np_random.permutation(self.n_events)
            else:
                order = np.arange(self.n_events)
            self._queue[group], self._next[group] = np.asarray(order, dtype=np.int64), 0
            self.episodes[group] += 1
        event = int(self._queue[group][self._next[group]])
        self._next[group] += 1
        return event

    def _load(self, slots: np.ndarray) -> None:
        if len(slots):
            self.sim.load(slots, np.array([self._next_event(int(self.group_of_slot[s])) for s in slots]))

    @property
    def prev_accel_mps2(self) -> np.ndarray:
        """(num_envs,) the acceleration of each slot's previous step (its event's recorded one
        at the first step), against which the next step's jerk is charged."""
        return self.sim.accel_prev_mps2

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        self._queue = [np.zeros(0, dtype=np.int64)] * self.n_groups
        self._next[:] = 0
        self.episodes[:] = 0
        self.sim.active[:] = False
        self._load(np.arange(self.num_envs))
        return self.sim.observation(), {}

    def transitions(self, accel_mps2: np.ndarray) -> Transitions:
        """Step every slot and load the next event where one ended; returns the transitions made
        (``observation()`` is then the state to act on next)."""
        res = self.sim.step(np.asarray(accel_mps2, dtype=np.float64).reshape(self.num_envs))
        self._load(np.flatnonzero(res.terminated | res.truncated))
        return Transitions(res.observation, res.reward, res.terminated, res.truncated, res.terms,
                           res.accel_realised_mps2)

    def observation(self) -> np.ndarray:
        return self.sim.observation()

    def step(self, actions):
        t = self.transitions(actions)
        ended = t.terminated | t.truncated
        infos: dict[str, Any] = {"f_ttc": t.terms.f_ttc, "f_headway": t.terms.f_headway, "f_jerk": t.terms.f_jerk}
        if ended.any():
            infos["final_obs"], infos["_final_obs"] = t.next_obs, ended
        return self.sim.observation(), t.reward, t.terminated, t.truncated, infos

    _SIM_STATE = ("event_of_slot", "t", "spacing_m", "follower_speed_mps", "relative_speed_mps", "accel_prev_mps2",
                  "active")

    def state_dict(self) -> dict:
        """Everything needed to continue exactly here (the simulator's slots and the queues)."""
        return {"sim": {k: getattr(self.sim, k).copy() for k in self._SIM_STATE},
                "queue": [q.copy() for q in self._queue], "next": self._next.copy(), "episodes": self.episodes.copy()}

    def load_state_dict(self, state: dict) -> None:
        for k in self._SIM_STATE:
            getattr(self.sim, k)[:] = np.asarray(state["sim"][k])
        self._queue = [np.asarray(q, dtype=np.int64) for q in state["queue"]]
        self._next[:] = np.asarray(state["next"])
        self.episodes[:] = np.asarray(state["episodes"])


def register_envs() -> None:
    """Register ``CarFollowing-v0`` with Gymnasium (once)."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point="train.rl.env:CarFollowingEnv",
                     vector_entry_point="train.rl.env:CarFollowingVectorEnv")


register_envs()
