"""The replay memory D of Algorithm 1: a preallocated ring buffer of transitions.

One float64 row per transition, [s (3), a (1), r (1), s' (3), terminal (1)], so a
minibatch is one fancy-indexing copy and s and a sit side by side (the critic's input).
When full, the oldest transition is overwritten (Table I: 7000 transitions).
"""

from __future__ import annotations

import numpy as np

OBS, ACCEL, REWARD, NEXT_OBS, TERMINAL = slice(0, 3), slice(3, 4), slice(4, 5), slice(5, 8), slice(8, 9)
OBS_ACCEL = slice(0, 4)
ROW = 9


class ReplayBuffer:
    """Fixed-capacity ring buffer; ``sample`` draws uniformly with the given generator."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError("replay capacity must be >= 1")
        self.capacity = int(capacity)
        self.data = np.zeros((self.capacity, ROW), dtype=np.float64)
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs: np.ndarray, accel: np.ndarray, reward: np.ndarray, next_obs: np.ndarray,
            terminal: np.ndarray) -> None:
        """Store a batch of n transitions (arrays with a leading dimension n)."""
        n = len(reward)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.data[idx, OBS] = obs
        self.data[idx, ACCEL] = np.reshape(accel, (n, 1))
        self.data[idx, REWARD] = np.reshape(reward, (n, 1))
        self.data[idx, NEXT_OBS] = next_obs
        self.data[idx, TERMINAL] = np.reshape(terminal, (n, 1))
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def add_one(self, row: np.ndarray) -> None:
        """Store one ready-made row (the trainer's hot path: no temporaries)."""
        self.data[self.pos] = row
        self.pos = (self.pos + 1) % self.capacity
        if self.size < self.capacity:
            self.size += 1

    def sample(self, rng: np.random.Generator, batch_size: int) -> np.ndarray:
        """(batch_size, ROW) rows drawn uniformly with replacement."""
        return self.data[rng.integers(0, self.size, batch_size)]

    def state_dict(self) -> dict:
        return {"data": self.data[: self.size].copy() if self.size < self.capacity else self.data.copy(),
                "pos": self.pos, "size": self.size, "capacity": self.capacity}

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity:
            raise ValueError(f"replay capacity {state['capacity']} != {self.capacity}")
        self.data[:] = 0.0
        data = np.asarray(state["data"], dtype=np.float64)
        self.data[: len(data)] = data
        self.pos, self.size = int(state["pos"]), int(state["size"])
