"""A time-to-collision guard for the actor's loss: where the car closes in on its leader with a TTC
under a horizon (the paper's 7 s by default), the actor is charged for every m/s^2 it commands above
the braking that stops the TTC from falling.

The paper's F_TTC reaches the actor only through the critic, as one reward among the headway's and
the jerk's, and the string term (``train.rl.string_penalty``) pulls the other way: a policy held to
a car-to-car gain <= 1 behind a delayed, lagged car reacts more gently, and more NGSIM events dip
below a minimum TTC of 5 s (docs/string-stability.md). This term states the safety side as directly
as the string term states its own, on the replayed states, which are the states NGSIM visits.

With g the gap, c = -relative speed > 0 the closing speed and TTC = g / c, the TTC changes as

    dTTC/dt = -1 - g (a_f - a_l) / c^2,

a_f and a_l the follower's and the leader's accelerations, so the TTC stops falling when
a_f <= a_l - c^2 / g (van der Horst's TTC-derivative criterion with a floor of 0 on dTTC/dt; drivers
brake at about -0.5, van der Horst 1990). The state does not hold a_l: the guard takes it as 0, or
(``ttc_guard_leader``) as the leader's acceleration over the replayed transition s -> s', which the
policy cannot see but which charges it, on average, for the leaders that brake in such states. The term is

    ttc_guard_weight * mean over the minibatch of relu(mu(s) - a_l + c^2 / g) [0 < TTC <= ttc_guard_ttc_s],

linear (an exact penalty, like the string term's hinge). The horizon is the paper's 7 s by default; a
string-stable policy is under 7 s in fewer than 1 % of its steps and already brakes -c^2 / g there, so
a longer one lets the guard act where the low-TTC events begin. It is 0 at every equilibrium (c = 0),
so the string term's probes there see it only where they are closing. This is not in the paper, and no
preset uses it: with a_l = 0 it changed nothing; with the leader's acceleration from 12 s it brings 7 of
10 standard seeds inside their bar, and costs the shorter gaps reward and headway (docs/string-stability.md,
"What each way did").
"""

from __future__ import annotations

import torch

from runtime import constants as C

MIN_GAP_M: float = 0.01
"""The gap is floored here before dividing by it (a collision's gap of 0 would divide by zero)."""


def braking_needed_mps2(spacing_m: torch.Tensor, relative_speed_mps: torch.Tensor,
                        leader_accel_mps2: torch.Tensor | float = 0.0,
                        ttc_s: torch.Tensor | float = C.TTC_THRESHOLD_S) -> tuple[torch.Tensor, torch.Tensor]:
    """(a_req, where) for physical states: a_req = a_l - c^2 / g, the acceleration at or below which the
    TTC stops falling, and ``where`` the states whose TTC is in (0, ``ttc_s``] (default the paper's 7 s)."""
    closing_mps = torch.relu(-relative_speed_mps)
    gap_m = spacing_m.clamp(min=MIN_GAP_M)
    where = (closing_mps > 0) & (gap_m <= ttc_s * closing_mps)
    return leader_accel_mps2 - closing_mps.square() / gap_m, where


def excess_mps2(spacing_m: torch.Tensor, relative_speed_mps: torch.Tensor, accel_mps2: torch.Tensor,
                leader_accel_mps2: torch.Tensor | float = 0.0,
                ttc_s: torch.Tensor | float = C.TTC_THRESHOLD_S) -> torch.Tensor:
    """relu(a - a_req) where the TTC is in (0, ``ttc_s``], else 0: how many m/s^2 the command exceeds the
    braking that stops the TTC from falling (the term's per-state charge, differentiable in a)."""
    needed, where = braking_needed_mps2(spacing_m, relative_speed_mps, leader_accel_mps2, ttc_s)
    return torch.where(where, torch.relu(accel_mps2 - needed), torch.zeros_like(accel_mps2))


def leader_accel_mps2(obs: torch.Tensor, next_obs: torch.Tensor, dt_s: float = C.DT_S) -> torch.Tensor:
    """The leader's acceleration over a replayed transition, from the physical states [..., 3] before and
    after it: its speed is v + dv, so a_l = ((v' + dv') - (v + dv)) / dt [..., 1]."""
    return ((next_obs[..., 1:2] + next_obs[..., 2:3]) - (obs[..., 1:2] + obs[..., 2:3])) / dt_s
