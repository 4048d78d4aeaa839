"""A time-to-collision guard for the actor's loss: where the car closes in on its leader with a TTC
under the paper's 7 s, the actor is charged for every m/s^2 it commands above the braking that
stops the TTC from falling.

The paper's F_TTC reaches the actor only through the critic, as one reward among the headway's and
the jerk's, and the string term (``train.rl.string_penalty``) pulls the other way: a policy held to
a car-to-car gain <= 1 behind a delayed, lagged car reacts more gently, and more NGSIM events dip
below a minimum TTC of 5 s (docs/string-stability.md). This term states the safety side as directly
as the string term states its own, on the replayed states, which are the states NGSIM visits.

With g the gap, c = -relative speed > 0 the closing speed and TTC = g / c, the TTC changes as

    dTTC/dt = -1 - g (a_f - a_l) / c^2,

a_f and a_l the follower's and the leader's accelerations. The state does not hold a_l; taking it
as 0, the TTC stops falling when a_f <= -c^2 / g (van der Horst's TTC-derivative criterion with a
floor of 0 on dTTC/dt; drivers brake at about -0.5, van der Horst 1990). The term is

    ttc_guard_weight * mean over the minibatch of relu(mu(s) + c^2 / g) [0 < TTC <= 7 s],

linear (an exact penalty, like the string term's hinge). It is 0 at every equilibrium (c = 0), so
the string term's probes there see it only where they are closing. This is not in the paper, and no
preset uses it: with weights 10 and 100 it did not bring the short time gaps' minimum-TTC share under
the bar (docs/string-stability.md, "What each way did").
"""

from __future__ import annotations

import torch

from runtime import constants as C


def braking_needed_mps2(spacing_m: torch.Tensor, relative_speed_mps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(a_req, where) for physical states: a_req = -c^2 / g, the acceleration at or below which the
    TTC stops falling (leader at constant speed), and ``where`` the states whose TTC is in (0, 7 s]."""
    closing_mps = torch.relu(-relative_speed_mps)
    gap_m = spacing_m.clamp(min=C.TTC_FLOOR_S)
    where = (closing_mps > 0) & (gap_m <= C.TTC_THRESHOLD_S * closing_mps)
    return -closing_mps.square() / gap_m, where


def excess_mps2(spacing_m: torch.Tensor, relative_speed_mps: torch.Tensor, accel_mps2: torch.Tensor) -> torch.Tensor:
    """relu(a - a_req) where the TTC is in (0, 7 s], else 0: how many m/s^2 the command exceeds the
    braking that stops the TTC from falling (the term's per-state charge, differentiable in a)."""
    needed, where = braking_needed_mps2(spacing_m, relative_speed_mps)
    return torch.where(where, torch.relu(accel_mps2 - needed), torch.zeros_like(accel_mps2))
