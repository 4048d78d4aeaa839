"""Ornstein-Uhlenbeck exploration noise (section "Exploration Noise of Action").

    x <- x + theta (mu - x) dt + sigma sqrt(dt) N(0, 1)

One independent process per env slot, in m/s^2, added to the actor's acceleration; each
agent has its own theta and sigma, and its own normal draws (``train.rl.rng_streams``). A slot's
process restarts at mu = 0 when the slot starts a new event ("Begin with a random
process N for action exploration", Algorithm 1).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class OUNoise:
    """Processes x [K, n] for K agents with n slots each."""

    def __init__(self, n: int, theta: Sequence[float] | float, sigma: Sequence[float] | float, dt: float = 1.0,
                 mu: float = 0.0) -> None:
        theta, sigma = np.atleast_1d(np.asarray(theta, dtype=np.float64)), np.atleast_1d(np.asarray(sigma, np.float64))
        self.theta, self.dt, self.mu = theta[:, None], dt, mu
        self._sqrt_dt_sigma = sigma[:, None] * np.sqrt(dt)
        self.x = np.full((len(theta), n), mu, dtype=np.float64)

    def reset(self, slots: np.ndarray | None = None) -> None:
        """Restart every process, or those where the mask ``slots`` [K, n] is True."""
        if slots is None:
            self.x[:] = self.mu
        else:
            self.x[slots] = self.mu

    def sample(self, normals: np.ndarray) -> np.ndarray:
        """Advance every process by one step with the standard normal draws ``normals`` [K, n];
        returns the new values (a view; copy to keep)."""
        self.x += self.theta * (self.mu - self.x) * self.dt + self._sqrt_dt_sigma * normals
        return self.x

    def state_dict(self) -> dict:
        return {"x": self.x.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.x[:] = np.asarray(state["x"], dtype=np.float64)
