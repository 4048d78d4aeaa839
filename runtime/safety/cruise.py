"""Adaptive cruise control: the driver's set speed above the car follower, no lead as a mode,
standstill and go, and the ISO 15622 comfort profile. The one home of these rules: the
runtime's supervisor runs them for one car each period, ``runtime.simulation.rollout`` for a
batch (the same function on arrays), so replay, CAN and the scenario suite drive alike.

The paper's controller follows a leader and knows nothing else. A cruise control also holds
the driver's set speed v_set, keeps driving when the radar loses the leader, and stops and
starts behind a leader in a queue. Off unless a set speed is given (``CruiseConfig``,
``cf-runtime --set-speed``): without one the runtime is the paper's car follower, command for
command (the pinned command hashes), and a lost leader is a fault as before.

**The rule, each period, per car** (:func:`cruise_step`; float32 like the envelope below it):

1. Cruise command: ``a_cruise = clip(CRUISE_GAIN_PER_S * (v_set - v), -CRUISE_DECEL_MPS2,
   ISO_ACCEL_MAX_MPS2)``: the speed error closed with a 2.5 s time constant, accelerating at
   most as ISO 15622 allows and slowing for a lower set speed gently (a first-order approach
   never overshoots v_set).
2. Arbitration: with a lead, ``a = min(a_cruise, a_follower)`` (the follower: the learned
   policy or any controller), so the car never drives faster than v_set and never closer than
   the follower wants; without a lead (``lead_valid`` false: beyond the radar's 250 m, or a
   lane change) ``a = a_cruise``. No lead is a mode, not a fault.
3. Standstill (:data:`STANDSTILL_MPS` and the rules below): behind a stopped leader (its speed
   at most ``LEAD_STOPPED_MPS``) a follower slower than ``STOP_SPEED_MPS`` within
   ``STOP_GAP_M`` is brought to a full stop at ``STOP_ACCEL_MPS2``, and a stopped follower
   (speed at most ``STANDSTILL_MPS``) within ``HOLD_GAP_M`` of a stopped leader is held at
   ``HOLD_ACCEL_MPS2`` (a brake hold: the speed stays 0) until the leader moves. Then the
   command is the arbitration's again the same period, and a follower that would still wait
   is given ``LAUNCH_ACCEL_MPS2`` for as long as the leader pulls away from a gap under
   ``HOLD_GAP_M``, so it starts within one or two periods of the leader (a stock ACC starts
   when the car ahead does). **After a long standstill** it resumes on its own, however long
   it stood: the leader's motion is measured every period, and the envelope stays under the
   launch; the driver's resume button is needed only after a brake press disengaged it (the
   driver's controls).
4. ISO 15622 profile (``CruiseConfig.iso_profile``, on by default with the cruise): the
   command is clipped to [-ISO_DECEL_MAX_MPS2, ISO_ACCEL_MAX_MPS2] = [-3.5, 2.0] m/s^2 and
   moves from the last command sent by at most ``iso_jerk_limit_mps3(v) * dt`` per period (a
   standing car does not move whatever its brake command: the hold's braking comes at once, and a
   start rises from 0).
   Deeper or faster braking is the safety envelope's (``runtime.safety.envelope``), below this rule,
   as AEB is below a car's ACC.

Every number here is at one named place below, with its source.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.contracts import RADAR_RANGE_M

F32 = np.float32

# -- ISO 15622:2018, Intelligent transport systems - Adaptive cruise control systems -----------------
ISO_ACCEL_MAX_MPS2: float = 2.0
"""Largest automatic acceleration in normal operation (ISO 15622, 'a_max')."""
ISO_DECEL_MAX_MPS2: float = 3.5
"""Largest automatic deceleration in normal operation, averaged over 2 s (ISO 15622, 'd_max'); the
profile never commands more, so every 2 s average holds too."""
ISO_DECEL_AVERAGE_S: float = 2.0
"""The window of ISO 15622's deceleration limit."""
ISO_JERK_LOW_SPEED_MPS3: float = 5.0
"""Largest rate of change of the automatic deceleration at low speed (ISO 15622, below 5 m/s)."""
ISO_JERK_HIGH_SPEED_MPS3: float = 2.5
"""The same at high speed (ISO 15622, above 20 m/s); linear in the speed between."""
ISO_JERK_SPEEDS_MPS: tuple[float, float] = (5.0, 20.0)
"""Where ISO 15622's jerk limit is the low-speed and the high-speed value."""
ISO_JERK_AVERAGE_S: float = 1.0
"""The window over which ISO 15622 averages the jerk (the profile limits every period, so it holds)."""

# -- the cruise command ---------------------------------------------------------------------------
CRUISE_GAIN_PER_S: float = 0.4
"""Speed error to acceleration: a 2.5 s time constant (20 -> 30 m/s: 2 m/s^2 until 5 m/s short, then
exponentially; the command falls at most 0.8 m/s^3, inside the jerk limit)."""
CRUISE_DECEL_MPS2: float = 1.5
"""Deceleration toward a lower set speed with no leader to follow: a gentle lift-off and light
braking (openpilot's cruise slows at about 1.2 m/s^2); a leader that needs more gets it via the min."""
MAX_SET_SPEED_MPS: float = 70.0
"""The highest set speed: the supervisor's speed range (anything faster is a sensor error)."""

# -- standstill and go ---------------------------------------------------------------------------------
STANDSTILL_MPS: float = 0.05
"""At or below this speed the car stands (the standstill requirement: held at <= 0.05 m/s)."""
LEAD_STOPPED_MPS: float = STANDSTILL_MPS
"""A leader at or below this speed stands (one period of 1 m/s^2 from a stop is 0.1 m/s: moving)."""
STOP_SPEED_MPS: float = 1.0
"""A follower slower than this behind a stopped leader within ``STOP_GAP_M`` is brought to a stop:
creeping toward a standing car is what a stock ACC never does."""
STOP_GAP_M: float = 8.0
"""Within this gap of a stopped leader a slow follower stops (openpilot stops about 6 m behind;
the shipped models stop 3-5 m behind, so their own stop is untouched)."""
STOP_ACCEL_MPS2: float = -1.0
"""Braking that completes a stop from ``STOP_SPEED_MPS`` within 0.5 m."""
HOLD_GAP_M: float = 15.0
"""A stopped follower within this gap of a stopped leader is held (farther back it may close up)."""
HOLD_ACCEL_MPS2: float = -1.0
"""The brake hold's command: the simulated car's speed stays 0 (it does not reverse)."""
LAUNCH_ACCEL_MPS2: float = 1.0
"""The least command while a leader pulls away from a held follower (openpilot's stop-and-go starts
at about 1 m/s^2): starts the car within 0.5 s of the leader even where the follower would wait."""

MODE_FOLLOW, MODE_CRUISE, MODE_STOP, MODE_HOLD, MODE_LAUNCH = range(5)
"""What :func:`cruise_step` did per car: the follower's command passed (min), the cruise command
was the lower or there was no lead, a stop, a brake hold, a launch."""
MODES: tuple[str, ...] = ("follow", "cruise", "stop", "hold", "launch")


NO_LEAD_GAP_M: float = RADAR_RANGE_M
"""Where the follower is told the lead is while the radar sees none: at the radar's range (the
DBC's GAP_M maximum), at the follower's own speed. Its command
is not used then; the stand-in only keeps every controller's input in range."""


def no_lead_observation(follower_speed_mps) -> np.ndarray:
    """(n, 3) float32 stand-in observations for followers that see no lead (see ``NO_LEAD_GAP_M``)."""
    v = np.asarray(follower_speed_mps, dtype=F32).reshape(-1)
    return np.stack([np.full_like(v, F32(NO_LEAD_GAP_M)), v, np.zeros_like(v)], axis=1)


def iso_jerk_limit_mps3(speed_mps):
    """ISO 15622's jerk limit at this speed: 5 m/s^3 up to 5 m/s, 2.5 m/s^3 from 20 m/s, linear between."""
    lo, hi = ISO_JERK_SPEEDS_MPS
    share = np.clip((np.asarray(speed_mps, dtype=F32) - F32(lo)) / F32(hi - lo), F32(0.0), F32(1.0))
    return F32(ISO_JERK_LOW_SPEED_MPS3) + share * F32(ISO_JERK_HIGH_SPEED_MPS3 - ISO_JERK_LOW_SPEED_MPS3)


def check_set_speed(set_speed_mps: float, what: str = "set speed") -> float:
    """The set speed as a float; ValueError unless 0 <= v_set <= ``MAX_SET_SPEED_MPS``."""
    v = float(set_speed_mps)
    if not (math.isfinite(v) and 0.0 <= v <= MAX_SET_SPEED_MPS):
        raise ValueError(f"{what}: must be a speed in [0, {MAX_SET_SPEED_MPS:g}] m/s, got {set_speed_mps}")
    return v


@dataclass(frozen=True)
class CruiseConfig:
    """The cruise layer above the follower (``cf-runtime --set-speed``); absent: the paper's follower."""

    set_speed_mps: float
    """The driver's set speed v_set (a driver may change it while driving: ``Cruise.set_speed_mps``)."""
    iso_profile: bool = True
    """Hold the command inside ISO 15622's acceleration, deceleration and jerk limits (``--iso-profile``)."""

    def __post_init__(self) -> None:
        check_set_speed(self.set_speed_mps, "CruiseConfig.set_speed_mps")

    def as_dict(self) -> dict[str, Any]:
        return {"set_speed_mps": self.set_speed_mps, "iso_profile": self.iso_profile}


def cruise_step(spacing_m, follower_speed_mps, relative_speed_mps, lead_valid, follower_accel_mps2, set_speed_mps,
                last_sent_mps2, iso_profile: bool = True, dt_s: float = C.DT_S):
    """(command, mode) per car: steps 1-4 of the module's rule, in float32 on arrays of any shape.

    ``follower_accel_mps2``: the follower's command (ignored where ``lead_valid`` is false);
    ``last_sent_mps2``: the command sent last period (the profile's jerk limit starts there; NaN: none yet)."""
    gap = np.asarray(spacing_m, dtype=F32)
    v = np.maximum(np.asarray(follower_speed_mps, dtype=F32), F32(0.0))
    v_l = np.maximum(v + np.asarray(relative_speed_mps, dtype=F32), F32(0.0))
    lead = np.asarray(lead_valid, dtype=bool)
    follow = np.asarray(follower_accel_mps2, dtype=F32)
    cruise = np.clip(F32(CRUISE_GAIN_PER_S) * (np.asarray(set_speed_mps, dtype=F32) - v), F32(-CRUISE_DECEL_MPS2),
                     F32(ISO_ACCEL_MAX_MPS2))
    a = np.where(lead, np.minimum(cruise, follow), cruise)
    mode = np.where(lead & (follow < cruise), MODE_FOLLOW, MODE_CRUISE)
    leader_stands = lead & (v_l <= F32(LEAD_STOPPED_MPS))
    stop = leader_stands & (v < F32(STOP_SPEED_MPS)) & (gap <= F32(STOP_GAP_M)) & (v > F32(STANDSTILL_MPS))
    hold = leader_stands & (v <= F32(STANDSTILL_MPS)) & (gap <= F32(HOLD_GAP_M))
    a = np.where(stop, np.minimum(a, F32(STOP_ACCEL_MPS2)), a)
    a = np.where(hold, np.minimum(a, F32(HOLD_ACCEL_MPS2)), a)
    launch = lead & ~leader_stands & (v <= F32(STANDSTILL_MPS)) & (gap <= F32(HOLD_GAP_M)) \
        & (np.asarray(relative_speed_mps, dtype=F32) > F32(0.0)) & (cruise > F32(0.0))
    a = np.where(launch, np.maximum(a, np.minimum(F32(LAUNCH_ACCEL_MPS2), cruise)), a)
    mode = np.where(stop, MODE_STOP, np.where(hold, MODE_HOLD, np.where(launch & (a > follow), MODE_LAUNCH, mode)))
    if iso_profile:
        step = iso_jerk_limit_mps3(v) * F32(dt_s)
        a = np.clip(a, F32(-ISO_DECEL_MAX_MPS2), F32(ISO_ACCEL_MAX_MPS2))
        prev = np.asarray(last_sent_mps2, dtype=F32)
        prev = np.where(np.isnan(prev), a, prev)  # no command sent yet: nothing to limit the change from
        # a standing car does not move whatever its brake command: braking may grow at once (the hold), and
        # a start rises from 0, not from the hold's braking (the car's own jerk stays within the limit)
        stands = v <= F32(STANDSTILL_MPS)
        low = np.where(stands, F32(-np.inf), prev - step)
        high = np.where(stands, np.maximum(prev, F32(0.0)), prev) + step
        a = np.minimum(np.maximum(a, low), high)
    return a.astype(F32), mode.astype(np.int8)


class Cruise:
    """The cruise layer's state for ``n`` cars: the set speed and the last command sent."""

    def __init__(self, config: CruiseConfig, n: int = 1, dt_s: float = C.DT_S) -> None:
        self.config = config
        self.dt_s = dt_s
        self.reset(n)

    def reset(self, n: int) -> None:
        self.n = n
        self.set_speed_mps = np.full(n, self.config.set_speed_mps, dtype=F32)
        self.last_sent_mps2 = np.full(n, np.nan, dtype=F32)

    def command(self, observation: np.ndarray, lead_valid: np.ndarray, follower_accel_mps2: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
        """(command as float64, mode) for the follower's commands at ``observation`` (n, 3)."""
        obs = np.asarray(observation, dtype=np.float64).reshape(self.n, 3)
        follow = np.nan_to_num(np.asarray(follower_accel_mps2, dtype=np.float64).reshape(self.n), nan=0.0)
        a, mode = cruise_step(obs[:, 0], obs[:, 1], obs[:, 2], np.asarray(lead_valid, dtype=bool).reshape(self.n),
                              follow, self.set_speed_mps, self.last_sent_mps2, self.config.iso_profile, self.dt_s)
        return a.astype(np.float64), mode

    def sent(self, accel_mps2: np.ndarray) -> None:
        """Record the commands finally sent (the envelope's and the fallback's included)."""
        self.last_sent_mps2 = np.asarray(accel_mps2, dtype=F32).reshape(self.n).copy()


def add_cruise_arguments(parser: Any) -> None:
    """``--set-speed`` and ``--iso-profile`` (argparse ``add_argument``)."""
    parser.add_argument("--set-speed", type=float, metavar="MPS",
                        help="adaptive cruise control: the driver's set speed in m/s (runtime.safety.cruise): the car never "
                             "drives faster, cruises to it when the radar sees no lead (beyond 250 m, or a lane "
                             "change) instead of falling back, and stops and starts behind a stopped leader; default: "
                             "none, the paper's car follower (a lost lead is a fault)")
    parser.add_argument("--iso-profile", choices=("on", "off"), default="on",
                        help="with --set-speed: hold the command inside ISO 15622's limits (accel <= 2.0, decel <= "
                             "3.5 m/s^2, jerk <= 2.5-5 m/s^3); deeper braking is the envelope's (default on)")


def cruise_from_args(args: Any) -> CruiseConfig | None:
    """The ``CruiseConfig`` of parsed options (None: no set speed); ValueError naming the option."""
    v = getattr(args, "set_speed", None)
    if v is None:
        return None
    return CruiseConfig(check_set_speed(v, "--set-speed"), getattr(args, "iso_profile", "on") == "on")
