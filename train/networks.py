"""Actor and critic of the paper (section "Network Architecture"): one hidden layer of
30 ReLU units each; the actor's tanh output is scaled to [-3, 3] m/s^2.

Inputs are (spacing_m, follower_speed_mps, relative_speed_mps), the runtime's order.
``obs_offset`` / ``obs_scale`` are buffers applied inside the network, (obs - offset) /
scale, so an exported graph carries its own input scaling. They are the identity
(0 and 1) in the ``paper`` preset, which feeds raw SI values as the paper does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from runtime import constants as C

OBS_DIM = 3
HIDDEN_UNITS = 30  # paper: "a hidden layer with 30 neurons"


class _Scaled(nn.Module):
    def __init__(self, obs_offset: Sequence[float] | None, obs_scale: Sequence[float] | None) -> None:
        super().__init__()
        self.register_buffer("obs_offset", torch.tensor(obs_offset or [0.0] * OBS_DIM, dtype=torch.float32))
        self.register_buffer("obs_scale", torch.tensor(obs_scale or [1.0] * OBS_DIM, dtype=torch.float32))

    def scale(self, obs: torch.Tensor) -> torch.Tensor:
        return (obs - self.obs_offset) / self.obs_scale


class Actor(_Scaled):
    """mu(s): state -> acceleration in [ACCEL_MIN, ACCEL_MAX] m/s^2."""

    def __init__(self, hidden: int = HIDDEN_UNITS, obs_offset=None, obs_scale=None) -> None:
        super().__init__(obs_offset, obs_scale)
        self.body = nn.Sequential(nn.Linear(OBS_DIM, hidden), nn.ReLU(), nn.Linear(hidden, 1))
        self.accel_bound_mps2 = C.ACCEL_MAX_MPS2

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(self.scale(obs))) * self.accel_bound_mps2


class Critic(_Scaled):
    """Q(s, a): state and acceleration -> value."""

    def __init__(self, hidden: int = HIDDEN_UNITS, obs_offset=None, obs_scale=None, accel_scale: float = 1.0) -> None:
        super().__init__(obs_offset, obs_scale)
        self.register_buffer("accel_scale", torch.tensor(float(accel_scale)))
        self.body = nn.Sequential(nn.Linear(OBS_DIM + 1, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    def forward(self, obs: torch.Tensor, accel_mps2: torch.Tensor) -> torch.Tensor:
        return self.body(torch.cat([self.scale(obs), accel_mps2 / self.accel_scale], dim=-1))
