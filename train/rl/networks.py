"""Actor and critic of the paper (section "Network Architecture"): one hidden layer of
30 ReLU units each; the actor's tanh output is scaled to [-3, 3] m/s^2.

``Actor`` and ``Critic`` are the torch modules of one agent: initialisation (torch's
default, seeded), checkpoints and export. Inputs are (spacing_m, follower_speed_mps,
relative_speed_mps), the runtime's order. ``obs_offset`` / ``obs_scale`` are buffers
applied inside the network, (obs - offset) / scale, so an exported graph carries its own
input scaling. They are the identity (0 and 1) in the ``paper`` preset, which feeds raw SI
values as the paper does.

``BatchedMLP`` holds the same two-layer network for K agents at once, as [K, in, out]
weights applied with ``torch.baddbmm``: the population trains all of them with one call
per layer (``train.rl.ddpg``). Agent k's slice is exactly the weights of its own module.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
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


def mlp(n_in: int, hidden: int) -> nn.Sequential:
    """in -> hidden ReLU -> 1, torch's default initialisation."""
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, 1))


class Actor(_Scaled):
    """mu(s): state -> acceleration in [ACCEL_MIN, ACCEL_MAX] m/s^2."""

    def __init__(self, hidden: int = HIDDEN_UNITS, obs_offset=None, obs_scale=None) -> None:
        super().__init__(obs_offset, obs_scale)
        self.body = mlp(OBS_DIM, hidden)
        self.accel_bound_mps2 = C.ACCEL_MAX_MPS2

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(self.scale(obs))) * self.accel_bound_mps2


class Critic(_Scaled):
    """Q(s, a): state and acceleration -> value."""

    def __init__(self, hidden: int = HIDDEN_UNITS, obs_offset=None, obs_scale=None, accel_scale: float = 1.0) -> None:
        super().__init__(obs_offset, obs_scale)
        self.register_buffer("accel_scale", torch.tensor(float(accel_scale)))
        self.body = mlp(OBS_DIM + 1, hidden)

    def forward(self, obs: torch.Tensor, accel_mps2: torch.Tensor) -> torch.Tensor:
        return self.body(torch.cat([self.scale(obs), accel_mps2 / self.accel_scale], dim=-1))


class BatchedMLP:
    """K copies of ``mlp(n_in, hidden)``, trained together.

    Each group of agents (agents that share a learning rate: one Adam parameter group) has
    one flat leaf tensor ``groups[g]`` [K_g, P]; ``flat()`` is all of them [K, P], and
    ``weights(flat)`` views a [K, P] tensor as w1 [K, in, hidden], b1 [K, 1, hidden],
    w2 [K, hidden, 2], b2 [K, 1, 2] (w1, w2 the transposes of ``nn.Linear.weight``).
    ``forward(x, weights)`` maps x [K, B, in] to [K, B, 1].

    Adam's fused kernel runs its vector loop, then a scalar loop over the last elements of
    each tensor, and the two round differently. So each group is one tensor (not one per
    layer), and each agent's row is padded with inert zeros to a multiple of ``ALIGN``
    elements: every element then takes the vector loop, whatever K is.

    The output layer carries a second, inert column (weights 0, output dropped, so its
    gradient is exactly 0 and Adam never moves it): with a single output column, a batch of
    one matrix product takes another kernel than a batch of several (matrix-vector), whose
    sums round differently. With two columns every K runs the same kernels, and agent k
    computes bit for bit the same numbers alone (K = 1) as in any population (with oneMKL in its
    reproducible mode, ``train.rl.numerics``: without it, MKL on some CPUs orders a batch's sums otherwise).
    """

    ALIGN = 64

    def __init__(self, bodies: Sequence[nn.Sequential], group_sizes: Sequence[int], dtype: torch.dtype,
                 device: torch.device | str) -> None:
        first = bodies[0][0]
        self.n_in, self.hidden, self.k = first.in_features, first.out_features, len(bodies)
        self.shapes = ((self.n_in, self.hidden), (1, self.hidden), (self.hidden, 2), (1, 2))
        self.sizes = [a * b for a, b in self.shapes]
        self.sizes.append(-sum(self.sizes) % self.ALIGN)  # the inert padding
        if sum(group_sizes) != self.k:
            raise ValueError(f"groups {list(group_sizes)} do not add up to {self.k} agents")
        flat = torch.stack([torch.cat([self.flatten(b), torch.zeros(self.sizes[-1])]) for b in bodies])
        flat = flat.to(dtype=dtype, device=device)
        bounds = np.cumsum([0, *group_sizes])
        self.bounds = list(zip(bounds[:-1].tolist(), bounds[1:].tolist()))
        self.groups = [flat[a:b].clone().requires_grad_(True) for a, b in self.bounds]

    @staticmethod
    @torch.no_grad()
    def flatten(body: nn.Sequential) -> torch.Tensor:
        """One agent's parameters in the flat layout [w1, b1, w2 (with the inert column), b2]."""
        w2 = torch.stack([body[2].weight[0], torch.zeros_like(body[2].weight[0])], dim=1)
        b2 = torch.cat([body[2].bias, torch.zeros_like(body[2].bias)])
        return torch.cat([body[0].weight.t().reshape(-1), body[0].bias, w2.reshape(-1), b2])

    def unit_entries(self, unit: int) -> list[int]:
        """The entries of hidden ``unit`` in one agent's row of the flat layout: its column of w1, its bias in b1
        and its weight in w2's live column."""
        b1_at, w2_at = self.sizes[0], self.sizes[0] + self.sizes[1]  # w1 [in, hidden] starts the row
        return [i * self.hidden + unit for i in range(self.n_in)] + [b1_at + unit, w2_at + 2 * unit]

    def flat(self) -> torch.Tensor:
        """All agents' parameters [K, P]: the leaf itself for one group."""
        return self.groups[0] if len(self.groups) == 1 else torch.cat(self.groups)

    def weights(self, flat: torch.Tensor | None = None) -> tuple[torch.Tensor, ...]:
        """(w1, b1, w2, b2) views of ``flat`` [K, P] (default: the online parameters)."""
        flat = self.flat() if flat is None else flat
        parts = torch.split(flat, self.sizes, dim=1)  # the last part is the padding
        return tuple(t.view(len(flat), *shape) for t, shape in zip(parts, self.shapes))

    @staticmethod
    def forward(x: torch.Tensor, weights: Sequence[torch.Tensor]) -> torch.Tensor:
        w1, b1, w2, b2 = weights
        return torch.baddbmm(b2, torch.relu(torch.baddbmm(b1, x, w1)), w2)[..., :1]

    @torch.no_grad()
    def load_(self, flat: torch.Tensor) -> None:
        """Overwrite every agent's parameters with its row of ``flat`` [K, P]."""
        for leaf, (a, b) in zip(self.groups, self.bounds):
            leaf.copy_(flat[a:b])

    def body_state(self, flat: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
        """Agent k's row of ``flat`` as the state_dict of ``mlp`` (keys ``0.weight``, ``0.bias``,
        ``2.weight``, ``2.bias``), float32 on the CPU."""
        with torch.no_grad():
            w1, b1, w2, b2 = (t[0].to("cpu", torch.float32) for t in self.weights(flat[k:k + 1].detach()))
            return {"0.weight": w1.t().contiguous(), "0.bias": b1[0].clone(), "2.weight": w2[:, :1].t().contiguous(),
                    "2.bias": b2[0, :1].clone()}
