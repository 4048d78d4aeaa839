"""Ornstein-Uhlenbeck exploration noise (section "Exploration Noise of Action").

    x <- x + theta (mu - x) dt + sigma sqrt(dt) N(0, 1)

One independent process per env slot, in m/s^2, added to the actor's acceleration. A
slot's process restarts at mu = 0 when its slot starts a new event ("Begin with a random
process N for action exploration", Algorithm 1).
"""

from __future__ import annotations

import numpy as np


class OUNoise:
    def __init__(self, n: int, theta: float, sigma: float, dt: float = 1.0, mu: float = 0.0) -> None:
        self.theta, self.sigma, self.dt, self.mu = theta, sigma, dt, mu
        self.x = np.full(n, mu, dtype=np.float64)
        self._sqrt_dt_sigma = sigma * np.sqrt(dt)

    def reset(self, slots: np.ndarray | None = None) -> None:
        if slots is None:
            self.x[:] = self.mu
        else:
            self.x[slots] = self.mu

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """Advance every process one step and return the new values (a view; copy to keep)."""
        self.x += self.theta * (self.mu - self.x) * self.dt + self._sqrt_dt_sigma * rng.standard_normal(len(self.x))
        return self.x

    def state_dict(self) -> dict:
        return {"x": self.x.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.x[:] = np.asarray(state["x"], dtype=np.float64)
