"""A closing-speed brake in the actor: one of its hidden units, set at initialisation and never trained.

Why. ``cf-bench string-frontier`` (docs/string-stability.md) shows that at the short time gaps no string-stable
*linear* law meets the NGSIM minimum-TTC bar: string stability behind a delayed, lagged car caps the damping
k_d near 1.05 1/s, and k_d is what brakes for a closing leader. The string term (train/rl/string_penalty.py)
holds the policy's slopes only at probes within +-1 m/s of relative speed around its equilibria, and
cf-platoon's dip and sines take the cars about a metre per second off their leaders. So braking that starts only
when the follower closes in faster than ``free_mps`` (by default the ACC's ``CLOSING_BRAKE_FREE_MPS``, 1.2 m/s,
above the probes' 1 m/s) is outside what the certificate sees, and free to be stronger than k_d. The ACC's
closing brake (``runtime.controllers.acc``) is the same nonlinearity on the textbook law; ``cf-bench
string-frontier --closing-brake-gains`` measures what it buys there (docs/string-stability.md).

What. Hidden unit :data:`UNIT` of the actor computes ``h = relu(-(dv + free_mps))`` (m/s; dv the relative
speed v_l - v_f, negative when closing, read through the network's own input scaling) and enters the output with
weight ``-gain / a_max``: before the tanh the actor adds ``gain * min(dv + free_mps, 0) / a_max``, so near a
command of 0 it brakes ``gain`` m/s^2 more per m/s of closing speed beyond ``free_mps`` (less where the tanh
bends). The unit's weights take no gradient (``BatchedMLP.unit_entries(UNIT)``; Adam then never moves them and the
targets keep them), so the other units learn around it. The exported ONNX graph and the generated C are the
same network as ever: one hidden layer of the paper's 30 ReLU units, one of them this brake. Not in the paper
(docs/deviations.md).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from runtime import constants as C

UNIT: int = 0
"""The hidden unit that carries the brake."""
RELATIVE_SPEED_INPUT: int = 2
"""The network input of the relative speed (spacing_m, follower_speed_mps, relative_speed_mps)."""


@torch.no_grad()
def set_brake(body: nn.Sequential, gain_per_s: float, free_mps: float, obs_offset: Sequence[float],
              obs_scale: Sequence[float], accel_bound_mps2: float = C.ACCEL_MAX_MPS2) -> None:
    """Make hidden unit :data:`UNIT` of an actor body (``train.rl.networks.mlp``) the brake, in place.

    The body sees x = (obs - offset) / scale, so dv = scale x + offset and -(dv + free) = -scale x - (offset +
    free): input weight -scale on the relative speed (0 on the rest), bias -(offset + free), output weight
    -gain / accel_bound."""
    first, last = body[0], body[2]
    first.weight[UNIT].zero_()
    first.weight[UNIT, RELATIVE_SPEED_INPUT] = -float(obs_scale[RELATIVE_SPEED_INPUT])
    first.bias[UNIT] = -(float(obs_offset[RELATIVE_SPEED_INPUT]) + free_mps)
    last.weight[0, UNIT] = -gain_per_s / accel_bound_mps2

