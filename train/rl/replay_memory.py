"""The replay memory D of Algorithm 1, one per agent: a preallocated ring buffer of transitions.

One row per transition, [x (3), a (1), a_prev (1), r (1), x' (3), a realised (1),
terminal (1)], with states and accelerations already scaled as the networks take them
(``PopulationDDPG.inputs``), so that a minibatch feeds the critic without a copy: x, a
(and a_prev, for the options that let a network see it: ``critic_prev_accel``, the "delta"
action) are its first columns. All agents of a population add the same
number of transitions per step, so the K buffers are one tensor [K, capacity, COLS] with
one write position; each agent samples its own minibatch with its own random numbers.
When full, the oldest transition is overwritten (Table I: 7000 transitions).
"""

from __future__ import annotations

import numpy as np
import torch

X, ACCEL, PREV_ACCEL, REWARD = slice(0, 3), slice(3, 4), slice(4, 5), slice(5, 6)
NEXT_X, NEXT_PREV_ACCEL, TERMINAL = slice(6, 9), slice(9, 10), slice(10, 11)
COLS = 11


class PopulationReplay:
    """K ring buffers of equal capacity, written together, sampled per agent."""

    def __init__(self, k: int, capacity: int, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32) -> None:
        if capacity < 1:
            raise ValueError("replay capacity must be >= 1")
        self.k, self.capacity = k, int(capacity)
        self.data = torch.zeros((k * self.capacity, COLS), dtype=dtype, device=device)
        self._agent_offset = np.arange(k, dtype=np.int64)[:, None] * self.capacity
        self.pos = 0
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, rows: torch.Tensor) -> None:
        """Store n transitions per agent: rows [K, n, COLS]."""
        n = rows.shape[1]
        if self.pos + n <= self.capacity:  # one slice of every agent's buffer
            self.data.view(self.k, self.capacity, COLS)[:, self.pos:self.pos + n] = rows
        else:
            idx = (self.pos + np.arange(n)) % self.capacity
            flat_idx = torch.from_numpy((self._agent_offset + idx).reshape(-1)).to(self.data.device)
            self.data.index_copy_(0, flat_idx, rows.reshape(-1, COLS))
        self.pos = (self.pos + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample(self, uniforms: np.ndarray) -> torch.Tensor:
        """One minibatch per agent, [K, B, COLS]: row floor(u * size) of agent k's buffer for each
        of its uniform draws u in [0, 1) (``uniforms`` [K, B]), i.e. uniformly with replacement."""
        idx = np.minimum((uniforms * self.size).astype(np.int64), self.size - 1) + self._agent_offset
        flat = torch.from_numpy(idx.reshape(-1)).to(self.data.device)
        return self.data.index_select(0, flat).view(self.k, -1, COLS)

    def state_dict(self) -> dict:
        data = self.data.view(self.k, self.capacity, COLS)[:, : self.size].cpu().clone()
        return {"data": data, "pos": self.pos, "size": self.size, "capacity": self.capacity}

    def load_state_dict(self, state: dict) -> None:
        if int(state["capacity"]) != self.capacity or state["data"].shape[0] != self.k:
            raise ValueError(f"replay of {state['data'].shape[0]} x {state['capacity']} rows, "
                             f"expected {self.k} x {self.capacity}")
        view = self.data.view(self.k, self.capacity, COLS)
        view.zero_()
        size = int(state["size"])
        view[:, :size] = state["data"].to(self.data.device, self.data.dtype)
        self.pos, self.size = int(state["pos"]), size
