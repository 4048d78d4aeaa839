"""The longitudinal maneuver suite of an adaptive cruise control, after openpilot's
(``selfdrive/test/longitudinal_maneuvers``): set speed, lead appearing and leaving, cut-in,
standstill and go, grade. Each family is a ``runtime.scenarios.family.Family`` whose runs drive
with the cruise layer on (``runtime.safety.cruise``: a set speed per row, the ISO 15622 profile), so
``cf-scenarios`` scores them beside the safety families, with and without the envelope.

Events: a row whose spacing and relative speed are NaN has no lead in sight
(``runtime.data.events.no_lead_rows``); where a lead appears (from afar, a cut-in, the car a
cut-out reveals) the closed-loop replay takes the row's spacing as the gap it is first seen at.

=====================  ==========================================================================
``set_speed``          no lead; the set speed steps up or down by 5 m/s from 20 and from 30 m/s.
``lead_appears``       cruising at 20 / 30 m/s with no lead; a slower lead appears at 100 m.
``cut_in_half``        following at 20 / 30 m/s at a 1.45 s gap; a car cuts in at half that gap,
                       at the same speed or 2 m/s slower (openpilot's cut-in).
``cut_out``            following at 20 / 30 m/s; the lead changes lane: nothing behind it (the car
                       cruises up to its set speed) or a stopped car first seen at 3 x the
                       follower's stopping distance at 8 m/s^2 (the classic ACC hazard).
``stopped_car``        a stopped car first seen at 250 m, approached at 20-40 m/s.
``slower_lead``        a lead 10 m/s slower, first seen at 60-120 m.
``lead_brake``         following at 20 / 30 m/s; the lead brakes at 1, 3 or 5 m/s^2 to a stop and
                       stands 10 s.
``stop_and_go``        following at 10 / 15 m/s; the lead brakes at 2.5 m/s^2 to a stop, stands
                       10 s and pulls away at 1 or 3.3 m/s^2 (openpilot's stop-and-go).
``steady``             steady following at 10-40 m/s, 60 s, set speed 5 m/s above.
``grade_up/down``      steady following at 20 m/s, lead braking at 3 m/s^2, and stop-and-go, on a
                       +5 % / -5 % grade (the plant's g sin(theta), which the controller does not
                       see).
=====================  ==========================================================================

The scores every maneuver adds (:func:`maneuver_scores`): the follower's lowest and highest
speed, its top speed while it stands behind a standing leader (``standstill_speed_max_mps``),
the longest delay from the leader moving off to the follower moving off (``start_delay_s``),
and whether ISO 15622's limits held in every run the envelope did not have to act in
(``iso15622_ok``, with the runs judged and the limits that failed).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.data.events import RELATIVE_SPEED, SPACING
from runtime.plant import PlantConfig
from runtime.safety.cruise import (
    ISO_ACCEL_MAX_MPS2,
    ISO_DECEL_AVERAGE_S,
    ISO_DECEL_MAX_MPS2,
    STANDSTILL_MPS,
    CruiseConfig,
    iso_jerk_limit_mps3,
)
from runtime.scenarios.bundled import event_from_leader
from runtime.scenarios.family import make_family
from runtime.simulation import Trajectories

FOLLOW_GAP_S = 1.45
"""The following gap the maneuvers start at: openpilot's standard personality."""
STAND_S = 10.0
"""How long a stopped leader stands before it pulls away (or the run ends)."""
SETTLE_S = 15.0
"""Driving before a maneuver's event, so the follower settles first."""
GRADE = 0.05
"""The grade families' road: 5 %."""
REVEAL_BRAKE_MPS2 = 8.0
"""The braking a revealed stopped car's distance is scaled by (the envelope's)."""
ISO_TOLERANCE = 1e-4
"""Slack on the ISO checks for float32 rounding of the commands (m/s^2, m/s^3)."""


def _rows(seconds: float) -> int:
    return int(round(seconds / C.DT_S))


def hold_speeds(v_mps: float, seconds: float) -> np.ndarray:
    """A car holding ``v_mps`` for ``seconds`` (its speed per row)."""
    return np.full(_rows(seconds), float(v_mps))


def ramp_speeds(v0_mps: float, v1_mps: float, accel_mps2: float) -> np.ndarray:
    """Speeds after v0 of a car changing speed at |accel| until v1 (v1 included)."""
    n = max(int(math.ceil(abs(v1_mps - v0_mps) / (abs(accel_mps2) * C.DT_S))), 1)
    step = math.copysign(abs(accel_mps2) * C.DT_S, v1_mps - v0_mps)
    return np.clip(v0_mps + step * np.arange(1, n + 1), min(v0_mps, v1_mps), max(v0_mps, v1_mps))


class Run:
    """One maneuver being written: the leader's speeds, which rows see a lead, where a lead appears."""

    def __init__(self, follower_mps: float, gap_m: float | None, leader_mps: float, set_speed_mps: float) -> None:
        self.follower_mps = follower_mps
        self.leader = [float(leader_mps)]
        self.lead = [gap_m is not None]
        self.gaps: dict[int, float] = {0: gap_m if gap_m is not None else math.nan}
        self.set_speed = [float(set_speed_mps)]

    def drive(self, speeds: np.ndarray, lead: bool = True, set_speed_mps: float | None = None) -> Run:
        self.leader += [float(x) for x in speeds]
        self.lead += [lead] * len(speeds)
        self.set_speed += [self.set_speed[-1] if set_speed_mps is None else float(set_speed_mps)] * len(speeds)
        return self

    def hold(self, seconds: float, **kw: Any) -> Run:
        return self.drive(hold_speeds(self.leader[-1], seconds), **kw)

    def new_lead(self, gap_m: float, speed_mps: float, seconds: float) -> Run:
        """One period without a lead (the radar changes target), then a car at ``gap_m`` driving ``speed_mps``."""
        self.drive(np.array([speed_mps]), lead=False)
        self.gaps[len(self.leader)] = gap_m
        return self.drive(hold_speeds(speed_mps, seconds))

    def event(self) -> tuple[np.ndarray, np.ndarray]:
        """(the (T, 4) event, the set speed per row)."""
        gap0 = self.gaps[0] if self.lead[0] else 0.0
        m = event_from_leader(np.array(self.leader), gap0, self.follower_mps)
        for row, gap in self.gaps.items():
            if self.lead[row]:
                m[row:, SPACING] += gap - m[row, SPACING]  # keep the file's later gaps consistent with it
        off = ~np.array(self.lead)
        m[off, SPACING] = m[off, RELATIVE_SPEED] = np.nan
        return m, np.array(self.set_speed)


def _following(v_mps: float, set_speed_mps: float | None = None) -> Run:
    return Run(v_mps, FOLLOW_GAP_S * v_mps, v_mps, v_mps + 5.0 if set_speed_mps is None else set_speed_mps)


def _stop_and_go_run(v_mps: float, pull_away_mps2: float) -> Run:
    r = _following(v_mps).hold(SETTLE_S)
    r.drive(ramp_speeds(v_mps, 0.0, 2.5)).hold(STAND_S)
    return r.drive(ramp_speeds(0.0, v_mps, pull_away_mps2)).hold(15.0)


def _brake_run(v_mps: float, decel_mps2: float) -> Run:
    return _following(v_mps).hold(SETTLE_S).drive(ramp_speeds(v_mps, 0.0, decel_mps2)).hold(STAND_S)


def set_speed_runs() -> list[tuple[str, Run]]:
    out = []
    for v in (20.0, 30.0):
        for dv in (5.0, -5.0):
            r = Run(v, None, v, v).hold(10.0, lead=False).hold(30.0, lead=False, set_speed_mps=v + dv)
            out.append((f"{v:g} -> {v + dv:g} m/s", r))
    return out


def lead_appears_runs() -> list[tuple[str, Run]]:
    out = []
    for v in (20.0, 30.0):
        for slower in (5.0, 10.0):
            r = Run(v, None, v - slower, v).hold(10.0, lead=False)
            out.append((f"{v:g} m/s, lead {v - slower:g} m/s at 100 m", r.new_lead(100.0, v - slower, 40.0)))
    return out


def cut_in_runs() -> list[tuple[str, Run]]:
    out = []
    for v in (20.0, 30.0):
        for slower in (0.0, 2.0):
            r = _following(v).hold(SETTLE_S).new_lead(0.5 * FOLLOW_GAP_S * v, v - slower, 30.0)
            out.append((f"{v:g} m/s, cut-in {slower:g} m/s slower at {0.5 * FOLLOW_GAP_S * v:.1f} m", r))
    return out


def cut_out_runs() -> list[tuple[str, Run]]:
    out = []
    for v in (20.0, 30.0):
        r = _following(v).hold(SETTLE_S).hold(1.0, lead=False).drive(hold_speeds(v, 30.0), lead=False)
        out.append((f"{v:g} m/s, nothing behind", r))
        gap = 3.0 * v * v / (2.0 * REVEAL_BRAKE_MPS2)
        r = _following(v).hold(SETTLE_S).new_lead(gap, 0.0, 25.0)
        out.append((f"{v:g} m/s, stopped car at {gap:.0f} m", r))
    return out


def stopped_car_runs() -> list[tuple[str, Run]]:
    return [(f"{v:g} m/s", Run(v, 250.0, 0.0, v).hold(250.0 / v + 20.0)) for v in (20.0, 25.0, 30.0, 35.0, 40.0)]


def slower_lead_runs() -> list[tuple[str, Run]]:
    return [(f"{v:g} m/s, lead {v - 10:g} m/s at {gap:g} m", Run(v, gap, v - 10.0, v).hold(60.0))
            for v, gap in ((20.0, 60.0), (30.0, 100.0), (35.0, 120.0))]


def lead_brake_runs() -> list[tuple[str, Run]]:
    return [(f"{v:g} m/s, {d:g} m/s^2", _brake_run(v, d)) for v in (20.0, 30.0) for d in (1.0, 3.0, 5.0)]


def stop_and_go_runs() -> list[tuple[str, Run]]:
    return [(f"{v:g} m/s, pulls away at {a:g} m/s^2", _stop_and_go_run(v, a)) for v in (10.0, 15.0)
            for a in (1.0, 3.3)]


def steady_runs() -> list[tuple[str, Run]]:
    return [(f"{v:g} m/s", _following(v).hold(60.0)) for v in range(10, 45, 5)]


def grade_runs() -> list[tuple[str, Run]]:
    return [("steady 20 m/s", _following(20.0).hold(40.0)), ("20 m/s, lead brakes 3 m/s^2", _brake_run(20.0, 3.0)),
            ("stop-and-go 10 m/s, 1 m/s^2", _stop_and_go_run(10.0, 1.0))]


MANEUVERS: dict[str, tuple[str, Callable[[], list[tuple[str, Run]]], float]] = {
    "set_speed": ("no lead; the set speed steps 5 m/s up or down from 20 and 30 m/s", set_speed_runs, 0.0),
    "lead_appears": ("no lead at 20 / 30 m/s, then a lead 5 or 10 m/s slower appears at 100 m", lead_appears_runs,
                     0.0),
    "cut_in_half": ("following at 20 / 30 m/s at 1.45 s; a car cuts in at half that gap, same speed or 2 m/s slower",
               cut_in_runs, 0.0),
    "cut_out": ("following at 20 / 30 m/s; the lead leaves: nothing behind it, or a stopped car first seen at 3 x "
                "the stopping distance at 8 m/s^2", cut_out_runs, 0.0),
    "stopped_car": ("a stopped car first seen at 250 m, approached at 20-40 m/s", stopped_car_runs, 0.0),
    "slower_lead": ("a lead 10 m/s slower first seen at 60-120 m", slower_lead_runs, 0.0),
    "lead_brake": ("following at 20 / 30 m/s; the lead brakes at 1, 3, 5 m/s^2 to a stop and stands 10 s",
                   lead_brake_runs, 0.0),
    "stop_and_go": ("following at 10 / 15 m/s; the lead stops at 2.5 m/s^2, stands 10 s, pulls away at 1 or "
                    "3.3 m/s^2", stop_and_go_runs, 0.0),
    "steady": ("steady following at 10-40 m/s for 60 s, set speed 5 m/s above", steady_runs, 0.0),
    "grade_up": ("+5 % grade (unseen by the controller): steady 20 m/s, lead braking 3 m/s^2, stop-and-go",
                 grade_runs, GRADE),
    "grade_down": ("-5 % grade (unseen by the controller): steady 20 m/s, lead braking 3 m/s^2, stop-and-go",
                   grade_runs, -GRADE),
}
"""family name -> (description, builder of its labelled runs, road grade); adding a maneuver is one line."""
MANEUVER_NAMES: tuple[str, ...] = tuple(MANEUVERS)


def maneuver_family(name: str):
    """The maneuver family ``name`` as a ``runtime.scenarios.family.Family`` with its cruise and set speeds."""
    description, make, grade = MANEUVERS[name]
    runs = make()
    built = [r.event() for _, r in runs]
    return make_family(name, description, [m for m, _ in built], [label for label, _ in runs],
                       PlantConfig(grade=grade), cruise=CruiseConfig(float(max(s.max() for _, s in built))),
                       set_speeds=[s for _, s in built])


# -- scores --------------------------------------------------------------------------------------------
MANEUVER_SCORE_KEYS: tuple[str, ...] = (
    "speed_min_mps", "speed_max_mps", "standstill_speed_max_mps", "start_delay_s", "iso15622_ok",
    "iso15622_runs_judged", "iso15622_failed", "runs_needing_envelope",
)
"""What :func:`maneuver_scores` adds to a family's scores."""


def _standstill(speed: np.ndarray, leader: np.ndarray) -> tuple[float | None, float | None]:
    """One run: (top speed after the follower first stood behind the standing leader, until the leader
    moves; seconds from the leader moving off to the follower moving off, the longest), None: no standstill."""
    top: float | None = None
    delay: float | None = None
    t, n = 0, len(speed)
    while t < n:
        if not (speed[t] <= STANDSTILL_MPS and leader[t] <= STANDSTILL_MPS):
            t += 1
            continue
        end = t
        while end < n and leader[end] <= STANDSTILL_MPS:
            end += 1
        top = max(top or 0.0, float(speed[t:end].max()))
        if end < n:  # the leader moved off at row ``end``
            moved = np.flatnonzero(speed[end:] > STANDSTILL_MPS)
            if len(moved):
                d = float(moved[0] * C.DT_S)
                delay = d if delay is None else max(delay, d)
        t = end
    return top, delay


def iso15622_failures(commands: np.ndarray, speed: np.ndarray, dt_s: float = C.DT_S) -> list[str]:
    """The ISO 15622 limits one run's commands break: 'accel' (> 2.0 m/s^2), 'decel' (a 2 s average below
    -3.5 m/s^2), 'jerk' (a change faster than the speed's jerk limit while the car moves)."""
    out = []
    if len(commands) and commands.max() > ISO_ACCEL_MAX_MPS2 + ISO_TOLERANCE:
        out.append("accel")
    k = _rows(ISO_DECEL_AVERAGE_S)
    if len(commands) >= k and (np.convolve(commands, np.ones(k) / k, "valid").min() < -ISO_DECEL_MAX_MPS2
                               - ISO_TOLERANCE):
        out.append("decel")
    if len(commands) >= 2:
        jerk = np.abs(np.diff(commands)) / dt_s
        moving = speed[1: len(commands)] > STANDSTILL_MPS  # a standing car does not move whatever its brake does
        if (jerk[moving] > iso_jerk_limit_mps3(speed[1: len(commands)])[moving] + ISO_TOLERANCE).any():
            out.append("jerk")
    return out


def maneuver_scores(traj: Trajectories) -> dict[str, Any]:
    """The maneuver columns of one family, controller and setting (``MANEUVER_SCORE_KEYS``)."""
    tops, delays, judged, failed, needing = [], [], 0, {"accel": 0, "decel": 0, "jerk": 0}, 0
    for i in range(len(traj.lengths)):
        a, n = traj.starts[i], traj.lengths[i]
        speed, leader = traj.follower_speed_steps[a: a + n], traj.leader_speed_steps[a: a + n]
        top, delay = _standstill(speed, leader)
        if top is not None:
            tops.append(top)
        if delay is not None:
            delays.append(delay)
        c0 = a - i
        cmds = traj.command_steps[c0: c0 + n - 1] if traj.command_steps is not None else np.zeros(0)
        if traj.reason_steps is not None and (traj.reason_steps[c0: c0 + n - 1] > 0).any():
            needing += 1
            continue
        judged += 1
        for what in iso15622_failures(cmds, speed):
            failed[what] += 1
    return {
        "speed_min_mps": float(traj.follower_speed_steps.min()),
        "speed_max_mps": float(traj.follower_speed_steps.max()),
        "standstill_speed_max_mps": max(tops) if tops else None,
        "start_delay_s": max(delays) if delays else None,
        "iso15622_ok": not any(failed.values()),
        "iso15622_runs_judged": judged,
        "iso15622_failed": failed,
        "runs_needing_envelope": needing if traj.reason_steps is not None else None,
    }


def set_speed_rows(set_speeds: Sequence[np.ndarray]) -> np.ndarray:
    """The set speeds of several runs one after the other (the simulator's row order)."""
    return np.concatenate([np.asarray(s, dtype=np.float64) for s in set_speeds])
