"""A string-stability term for the actor's loss: the car-to-car gain |Gamma(j w)| of the policy's
own linearisation, charged where it exceeds 1.

Zhu et al. train one car behind a recorded leader, and nothing in their reward sees what the car
passes on to the one behind it: the shipped models amplified a 6 mph dip 1.5-2.1 times over eight
cars (docs/string-stability.md). This term makes the certificate a training objective.

Near an equilibrium (gap s*, speed v, relative speed 0) the policy is locally the constant-time-gap
law a = k_p (s - s*) + k_v (v - v*) + k_d dv, with k_p, k_v, k_d its partial derivatives. Behind an
actuator delay and lag, the speed of the car over that of its leader is then exactly
(``runtime.platoon.measures.ctg_gain_sampled``, with k_p h = -k_v)

    Gamma(z) = P (k_p Q + k_d) / (1 + P (k_p Q + k_d - k_v)),

P the sampled command-to-speed response of the delayed, lagged car and Q the gap's integrator. At
``PROBE_SPEEDS_MPS`` the term finds each agent's equilibrium gap (on a grid, without gradient,
refreshed every ``REFRESH_UPDATES`` updates), takes the actor's Jacobian (the learner's exact one,
differentiable in its weights) at the equilibrium and at points around it (``PROBE_GAP_OFFSETS_M``,
``PROBE_RELATIVE_SPEEDS_MPS``: the states a small disturbance passes through), and charges

    string_weight * mean over probes of relu(max over ``FREQUENCIES_RADPS`` of |Gamma| - bound(w)),

bound 1, and 1 - ``MARGIN`` from ``MARGIN_FROM_RADPS`` up. The hinge is linear, not squared: a
squared hinge's gradient vanishes at the bound, so against the reward's gradient it settles
wherever the two balance, above the bound (with weight 10 the selected models' peaks were
1.03-1.7); a linear one is an exact penalty, whose minimum keeps the bound once the weight
exceeds the constraint's Lagrange multiplier,

plus the same weight on any probe whose gap gain k_p or damping k_d - k_v falls below
``MIN_GAIN`` (the formula's |Gamma| means nothing for a loop that is not stable). A speed with no
equilibrium on the grid is left out for that agent. This is not in the paper (docs/deviations.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import torch

from runtime import constants as C
from runtime.platoon.measures import sampled_car_and_gap

PROBE_SPEEDS_MPS: tuple[float, ...] = (4.0, 5.0, 7.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0)
"""Where the gain is charged: cf-platoon's sweep equilibria (5-35 m/s; its dip is at 25 m/s) and
two speeds between them where the gains of city traffic change fastest."""
PROBE_GAP_OFFSETS_M: tuple[float, ...] = (-3.0, 0.0, 3.0)
PROBE_RELATIVE_SPEEDS_MPS: tuple[float, ...] = (-1.0, 0.0, 1.0)
"""Around each equilibrium, the probes' gap and relative-speed offsets: the states a small disturbance passes
through (the dip at 25 m/s takes the cars about a metre per second off their leaders)."""
FREQUENCIES_RADPS: tuple[float, ...] = tuple(float(w) for w in np.geomspace(0.05, 6.0, 24))
GRID_GAPS_M: tuple[float, float, float] = (1.0, 150.0, 0.5)
"""The equilibrium search: gaps from, to, step (m)."""
MARGIN: float = 0.02
"""From ``MARGIN_FROM_RADPS`` up, the gain is charged above 1 - MARGIN: the instrument's sines of
0.5 m/s see a few tenths of a metre more of the network than the probes' slopes. (Below it every
string-stable law's |Gamma| tends to 1 as w -> 0, so no margin can be asked there.)"""
MARGIN_FROM_RADPS: float = 0.5
REFRESH_UPDATES: int = 50
MIN_GAIN: float = 0.02
"""Smallest gap gain (1/s^2) and damping (1/s) a probe may have before it is charged."""


def sampled_responses(delay_s: float, lag_s: float, dt_s: float = C.DT_S,
                      frequencies_radps: Sequence[float] = FREQUENCIES_RADPS) -> tuple[np.ndarray, np.ndarray]:
    """(P, Q) on the unit circle at each frequency: the car's sampled command-to-speed response and the
    gap's trapezoidal integrator, as the platoon instrument has them (``runtime.platoon.measures``)."""
    return sampled_car_and_gap(np.asarray(frequencies_radps, dtype=np.float64), delay_s, lag_s, dt_s)


def gain_squared(kp: torch.Tensor, kv: torch.Tensor, kd: torch.Tensor, pr: torch.Tensor, pi: torch.Tensor,
                 qi: torch.Tensor) -> torch.Tensor:
    """|Gamma|^2 [..., W] for gains [..., 1] and the responses' parts [W], in real arithmetic (a third of the
    operations of complex tensors on the CPU): Q is imaginary on the unit circle, Q = i qi, so C = k_d + i k_p qi, and
    |Gamma|^2 = |P|^2 |C|^2 / |1 + P C - k_v P|^2 with P = pr + i pi."""
    ci = kp * qi
    pc_r, pc_i = pr * kd - pi * ci, pr * ci + pi * kd
    den = (1.0 + pc_r - kv * pr).square() + (pc_i - kv * pi).square()
    return (pr.square() + pi.square()) * (kd.square() + ci.square()) / den


class StringPenalty:
    """The term for K agents. ``policy(obs)`` maps physical states [K, M, 3] to accelerations [K, M, 1] in
    m/s^2 (for the equilibria), ``jacobian(obs)`` to the partial derivatives (k_p, k_v, k_d) [K, M, 3],
    differentiably in the actor's weights (``train.rl.ddpg.PopulationDDPG.physical_jacobian``)."""

    def __init__(self, weights: Sequence[float], delay_s: float, lag_s: float, dtype: torch.dtype,
                 device: torch.device) -> None:
        self.k = len(weights)
        self.weights = torch.tensor(list(weights), dtype=dtype, device=device).view(-1, 1)
        p, q = sampled_responses(delay_s, lag_s)
        if np.abs(q.real).max() > 1e-9:
            raise AssertionError("the gap's integrator is imaginary on the unit circle")
        self.pr, self.pi, self.qi = (torch.tensor(a, dtype=dtype, device=device) for a in (p.real, p.imag, q.imag))
        bound = [1.0 - MARGIN if w >= MARGIN_FROM_RADPS else 1.0 for w in FREQUENCIES_RADPS]
        self.bound = torch.tensor(bound, dtype=dtype, device=device)
        self.dtype, self.device = dtype, device
        self.speeds = torch.tensor(PROBE_SPEEDS_MPS, dtype=dtype, device=device)
        lo, hi, step = GRID_GAPS_M
        self.grid = torch.arange(lo, hi + step / 2, step, dtype=dtype, device=device)
        offsets = [(dg, dv) for dg in PROBE_GAP_OFFSETS_M for dv in PROBE_RELATIVE_SPEEDS_MPS]
        self.offsets = torch.tensor(offsets, dtype=dtype, device=device)  # [O, 2]
        self.equilibria: torch.Tensor | None = None  # [K, S], NaN where none
        self._probes: tuple[torch.Tensor, torch.Tensor] | None = None  # probes() of the equilibria

    @torch.no_grad()
    def equilibrium_gaps(self, policy: Callable[[torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """[K, S] each agent's gap where its command crosses 0 from below at each probe speed
        (linear between grid points; NaN where it never does), as ``runtime.platoon.simulator.
        equilibrium_gap_m`` finds it."""
        s, g = len(self.speeds), len(self.grid)
        obs = torch.stack([self.grid.repeat(s), self.speeds.repeat_interleave(g),
                           torch.zeros(s * g, dtype=self.dtype, device=self.device)], 1)
        accel = policy(obs.expand(self.k, -1, -1))[..., 0].view(self.k, s, g)
        up = (accel[..., :-1] < 0) & (accel[..., 1:] >= 0)
        first = torch.where(up.any(-1), up.float().argmax(-1), torch.full_like(up[..., 0], -1, dtype=torch.long))
        j = first.clamp(min=0)
        a0, a1 = accel.gather(-1, j[..., None])[..., 0], accel.gather(-1, j[..., None] + 1)[..., 0]
        gap = self.grid[j] + (self.grid[j + 1] - self.grid[j]) * (-a0) / (a1 - a0)
        return torch.where(first >= 0, gap, torch.full_like(gap, float("nan")))

    def probes(self) -> tuple[torch.Tensor, torch.Tensor]:
        """States [K, S O, 3] around each equilibrium, and which are valid [K, S O]."""
        eq = self.equilibria
        gap = (eq[:, :, None] + self.offsets[:, 0]).reshape(self.k, -1)
        speed = self.speeds[:, None].expand(-1, len(self.offsets)).reshape(-1).expand(self.k, -1)
        rel = self.offsets[:, 1].repeat(len(self.speeds)).expand(self.k, -1)
        valid = torch.isfinite(gap) & (gap > 0.5)
        return torch.stack([torch.where(valid, gap, torch.ones_like(gap)), speed, rel], -1), valid

    def gain(self, jacobian: Callable[[torch.Tensor], torch.Tensor], states: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """|Gamma| [K, M, W] of the policy's linearisation at ``states`` [K, M, 3], with its k_p, k_v, k_d [K, M]."""
        kp, kv, kd = jacobian(states).unbind(-1)
        squared = gain_squared(kp[..., None], kv[..., None], kd[..., None], self.pr, self.pi, self.qi)
        return squared.clamp(min=1e-12).sqrt(), kp, kv, kd

    def loss(self, policy: Callable[[torch.Tensor], torch.Tensor], jacobian: Callable[[torch.Tensor], torch.Tensor],
             update: int = 0) -> torch.Tensor:
        """The term summed over agents (each agent's own weighted mean) at the learner's ``update``:
        the equilibria are found again every ``REFRESH_UPDATES`` updates, and after ``peak_gain``
        (which evaluations call) or a resume, from the same weights either way."""
        if self.equilibria is None or update % REFRESH_UPDATES == 0:
            self.equilibria = self.equilibrium_gaps(policy)
            self._probes = self.probes()
        states, valid = self._probes
        gain, kp, kv, kd = self.gain(jacobian, states)
        excess = torch.relu((gain - self.bound).amax(-1))
        weak = torch.relu(MIN_GAIN - kp).square() + torch.relu(MIN_GAIN - (kd - kv)).square()
        per_probe = torch.where(valid, excess + weak, torch.zeros_like(excess))
        per_agent = per_probe.sum(-1, keepdim=True) / valid.sum(-1, keepdim=True).clamp(min=1)
        return (self.weights * per_agent).sum()

    @torch.no_grad()
    def peak_gain(self, policy: Callable[[torch.Tensor], torch.Tensor],
                  jacobian: Callable[[torch.Tensor], torch.Tensor]) -> np.ndarray:
        """[K] each agent's largest |Gamma| over its valid probes and the frequencies (NaN: none)."""
        self.equilibria = self.equilibrium_gaps(policy)
        self._probes = states, valid = self.probes()
        gain = self.gain(jacobian, states)[0].amax(-1)
        peak = torch.where(valid, gain, torch.full_like(gain, -math.inf)).amax(-1)
        return torch.where(valid.any(-1), peak, torch.full_like(peak, math.nan)).cpu().numpy()
