"""The safety scenario suite: leaders that brake as hard as a car can, and what sensors do wrong.

Every scenario is a car-following event (``runtime.data.events`` format, dt = 0.1 s): the
leader's speed column is the scenario, row 0 sets the follower's start, and the follower is
moved closed loop by the controller (the later follower columns only keep the file valid:
they are no human recording, so scoring 'human' on these files means nothing). Families:

=====================  ==========================================================================
``ccrs``               Euro NCAP AEB car-to-car rear stationary: the target stands, the follower
                       drives at 10-80 km/h (5 km/h steps), starting at TTC 4 s.
``ccrm``               car-to-car rear moving: target at 20 km/h, follower at 30-80 km/h, TTC 4 s.
``ccrb``               car-to-car rear braking: both at 50 km/h, 12 m and 40 m apart; after 2 s
                       the target brakes at 2 or 6 m/s^2 to a standstill.
``brake4/6/8``         every shared (NGSIM) event; at 25, 50 and 75 % of it the leader brakes at
                       4, 6 or 8 m/s^2 to a standstill and stands for 10 s.
``sensor_delay_*``     ``brake8`` from the middle of every shared event, the readings 0.1, 0.2 or
                       0.3 s old (``PlantConfig.sensor_delay_s``).
``sensor_noise``       the same, white noise on the gap (0.5 m) and the relative speed (0.25 m/s).
``queue_end``          a stopped car at the end of a queue appears as the car ahead changes lane:
                       follower at 50-120 km/h, the stopped car at TTC 2-6 s.
``cut_in``             a slower car cuts in at 0.5, 0.75 or 1.0 s headway: follower at 60-120 km/h,
                       the new leader 10, 20 or 30 km/h slower, holding its speed.
the ACC maneuvers      set speed, lead appearing and leaving, cut-in, stopped car, standstill and go,
                       grade, driven with the cruise layer (``runtime.scenarios.maneuvers``).
=====================  ==========================================================================

Queue end and cut-in can start inside the unsafe set (a gap below the RSS distance), where
no envelope can promise anything: their scores count those runs apart (``Family.apart``).
Sensor faults are the simulated car's (``runtime.plant``), not the event file's: each
family carries its ``PlantConfig`` and the command-line options that give it.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.common.atomic import atomic_path
from runtime.data.events import FOLLOWER_SPEED, LEADER_SPEED, SPACING, Event
from runtime.plant import PlantConfig
from runtime.safety.envelope import REASON_EMERGENCY, EnvelopeConfig, in_safe_set
from runtime.scenarios.bundled import event_from_leader
from runtime.scenarios.family import Family, make_family
from runtime.scenarios.maneuvers import MANEUVER_NAMES, maneuver_family
from runtime.scoring.reward import time_to_collision_s
from runtime.simulation import Trajectories

KMH = 1.0 / 3.6
"""m/s per km/h."""
EURO_NCAP_START_TTC_S = 4.0
"""CCRs and CCRm start at this time to collision (Euro NCAP AEB C2C test protocol)."""
STAND_S = 10.0
"""How long a braked leader stands before the scenario ends."""
BRAKE_POINTS = (0.25, 0.5, 0.75)
"""Where in each shared event the leader starts to brake (share of the event's duration)."""


def _rows(seconds: float) -> int:
    return int(round(seconds / C.DT_S)) + 1


def _braking(v0_mps: float, decel_mps2: float, stand_s: float = STAND_S) -> np.ndarray:
    """Speeds after row 0 of a car braking at ``decel_mps2`` from v0 to a standstill, then standing."""
    n = int(math.ceil(v0_mps / (decel_mps2 * C.DT_S))) + _rows(stand_s)
    return np.maximum(v0_mps - decel_mps2 * C.DT_S * np.arange(1, n + 1), 0.0)


# -- Euro NCAP car-to-car rear -----------------------------------------------------------------------
def ccrs() -> Family:
    speeds = np.arange(10, 85, 5)
    mats = [event_from_leader(np.zeros(_rows(EURO_NCAP_START_TTC_S + 20.0)), v * KMH * EURO_NCAP_START_TTC_S,
                              v * KMH) for v in speeds]
    return make_family("ccrs", "Euro NCAP CCRs: stationary target, follower 10-80 km/h, from TTC 4 s", mats,
                       [f"{v} km/h" for v in speeds])


def ccrm() -> Family:
    target = 20.0
    speeds = np.arange(30, 85, 5)
    mats = [event_from_leader(np.full(_rows(EURO_NCAP_START_TTC_S + 20.0), target * KMH),
                              (v - target) * KMH * EURO_NCAP_START_TTC_S, v * KMH) for v in speeds]
    return make_family("ccrm", "Euro NCAP CCRm: target at 20 km/h, follower 30-80 km/h, from TTC 4 s", mats,
                       [f"{v} km/h" for v in speeds])


def ccrb() -> Family:
    v = 50.0 * KMH
    mats, labels = [], []
    for gap in (12.0, 40.0):
        for decel in (2.0, 6.0):
            leader = np.concatenate([np.full(_rows(2.0), v), _braking(v, decel)])
            mats.append(event_from_leader(leader, gap, v))
            labels.append(f"{gap:g} m, {decel:g} m/s^2")
    return make_family("ccrb", "Euro NCAP CCRb: both at 50 km/h, 12 m / 40 m, target braking at 2 / 6 m/s^2", mats,
                       labels)


# -- from every shared event ---------------------------------------------------------------------------
def braked(event: Event, at: float, decel_mps2: float) -> np.ndarray:
    """``event`` with its leader braking at ``decel_mps2`` to a standstill from ``at`` (share of its
    duration); the rows after that point keep the file valid (follower = leader, gap held)."""
    m = event.matrix
    tb = int(round(at * (len(m) - 1)))
    tail = _braking(float(m[tb, LEADER_SPEED]), decel_mps2)
    out = np.empty((tb + 1 + len(tail), 4))
    out[: tb + 1] = m[: tb + 1]
    out[tb + 1:, LEADER_SPEED] = tail
    out[tb + 1:, FOLLOWER_SPEED] = tail
    out[tb + 1:, SPACING] = m[tb, SPACING]
    out[:, 2] = out[:, LEADER_SPEED] - out[:, FOLLOWER_SPEED]
    return out


def brake(shared: Sequence[Event], decel_mps2: float, points: Sequence[float] = BRAKE_POINTS,
          name: str | None = None, plant: PlantConfig = PlantConfig(), description: str | None = None) -> Family:
    mats, labels = [], []
    for e in shared:
        for at in points:
            mats.append(braked(e, at, decel_mps2))
            labels.append(f"{Path(e.source).name}#{e.index} at {at:.0%}")
    return make_family(name or f"brake{decel_mps2:g}",
                       description or f"every shared event, the leader braking at {decel_mps2:g} m/s^2 to a standstill "
                       f"from {', '.join(f'{p:.0%}' for p in points)} of it", mats, labels, plant)


def sensor_delay(shared: Sequence[Event], delay_s: float) -> Family:
    return brake(shared, 8.0, (0.5,), f"sensor_delay_{delay_s:g}", PlantConfig(sensor_delay_s=delay_s),
                 f"brake8 from the middle of every shared event, readings {delay_s:g} s old")


def sensor_noise(shared: Sequence[Event], gap_noise_m: float = 0.5, rel_noise_mps: float = 0.25) -> Family:
    return brake(shared, 8.0, (0.5,), "sensor_noise",
                 PlantConfig(gap_noise_m=gap_noise_m, relative_speed_noise_mps=rel_noise_mps),
                 f"brake8 from the middle of every shared event, noise {gap_noise_m:g} m on the gap and "
                 f"{rel_noise_mps:g} m/s on the relative speed")


# -- queue end and cut-in ---------------------------------------------------------------------------------
def queue_end() -> Family:
    mats, labels = [], []
    for v in range(50, 130, 10):
        for ttc in (2.0, 3.0, 4.0, 5.0, 6.0):
            mats.append(event_from_leader(np.zeros(_rows(ttc + 15.0)), v * KMH * ttc, v * KMH))
            labels.append(f"{v} km/h, TTC {ttc:g} s")
    return make_family("queue_end", "a stopped car at the end of a queue appears (the car ahead changes lane): "
                       "follower 50-120 km/h, at TTC 2-6 s", mats, labels, apart=True)


def cut_in() -> Family:
    mats, labels = [], []
    for v in range(60, 130, 10):
        for slower in (10, 20, 30):
            for headway in (0.5, 0.75, 1.0):
                mats.append(event_from_leader(np.full(_rows(25.0), (v - slower) * KMH), headway * v * KMH, v * KMH))
                labels.append(f"{v} km/h, leader {slower} km/h slower at {headway:g} s")
    return make_family("cut_in", "a slower car cuts in at 0.5-1.0 s headway: follower 60-120 km/h, the new leader "
                       "10-30 km/h slower", mats, labels, apart=True)


BUILDERS: dict[str, tuple[Callable[..., Family], bool]] = {
    "ccrs": (ccrs, False),
    "ccrm": (ccrm, False),
    "ccrb": (ccrb, False),
    "brake4": (lambda shared: brake(shared, 4.0), True),
    "brake6": (lambda shared: brake(shared, 6.0), True),
    "brake8": (lambda shared: brake(shared, 8.0), True),
    "sensor_delay_0.1": (lambda shared: sensor_delay(shared, 0.1), True),
    "sensor_delay_0.2": (lambda shared: sensor_delay(shared, 0.2), True),
    "sensor_delay_0.3": (lambda shared: sensor_delay(shared, 0.3), True),
    "sensor_noise": (sensor_noise, True),
    "queue_end": (queue_end, False),
    "cut_in": (cut_in, False),
    **{name: (lambda name=name: maneuver_family(name), False) for name in MANEUVER_NAMES},
}
"""family name -> (builder, whether it needs the shared events); adding a family is one line (the ACC
maneuvers: one line in ``runtime.scenarios.maneuvers.MANEUVERS``)."""
FAMILY_NAMES: tuple[str, ...] = tuple(BUILDERS)


def build(names: Sequence[str] = FAMILY_NAMES, shared: Sequence[Event] | None = None) -> list[Family]:
    """The families ``names``, in that order; those that need the shared events need ``shared``."""
    out = []
    for name in names:
        if name not in BUILDERS:
            raise ValueError(f"unknown scenario family {name!r}; known: {', '.join(FAMILY_NAMES)}")
        make, needs_shared = BUILDERS[name]
        if needs_shared and not shared:
            raise ValueError(f"scenario family {name!r} is built from the shared events, and none were given")
        out.append(make(shared) if needs_shared else make())
    return out


def write_events(family: Family, path: str | Path) -> Path:
    """The family's events as a ``.npy`` object array (what ``--events`` reads), atomically."""
    path = Path(path)
    arr = np.empty(len(family.events), dtype=object)
    for i, e in enumerate(family.events):
        arr[i] = np.array(e.matrix)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, arr, allow_pickle=True)
    return path


NOISE_BOUND_SIGMAS = 3.0
"""A sensor's noise bound, as the envelope is told it: this many standard deviations."""


def envelope_for(family: Family, envelope: EnvelopeConfig) -> EnvelopeConfig:
    """The envelope as an integration configures it for the family's known sensor: its latency, and
    its noise bounded at ``NOISE_BOUND_SIGMAS`` standard deviations (the envelope's own values when larger)."""
    p = family.plant
    return dataclasses.replace(
        envelope, sensor_delay_s=max(envelope.sensor_delay_s, p.sensor_delay_s),
        gap_error_m=max(envelope.gap_error_m, NOISE_BOUND_SIGMAS * p.gap_noise_m),
        relative_speed_error_mps=max(envelope.relative_speed_error_mps,
                                     NOISE_BOUND_SIGMAS * p.relative_speed_noise_mps))


# -- scores -------------------------------------------------------------------------------------------
SCORE_KEYS: tuple[str, ...] = (
    "runs", "collisions", "started_unsafe", "collisions_of_safe_starts", "collisions_of_unsafe_starts",
    "min_gap_m", "min_ttc_s", "hardest_brake_mps2", "peak_jerk_mps3", "intervention_share",
    "runs_with_intervention", "runs_with_emergency",
)
"""What :func:`score_runs` returns, per family, controller and envelope setting."""


def started_unsafe(family: Family, envelope: EnvelopeConfig = EnvelopeConfig()) -> np.ndarray:
    """Per run: does it start inside the unsafe set (gap below the RSS distance + the envelope's min gap)?"""
    first = np.array([e.matrix[0] for e in family.events])
    seen = np.isfinite(first[:, SPACING])  # a run that starts without a lead starts safe
    return seen & ~in_safe_set(np.where(seen, first[:, SPACING], 0.0), first[:, FOLLOWER_SPEED],
                               first[:, LEADER_SPEED], envelope)


def score_runs(traj: Trajectories, family: Family, envelope: EnvelopeConfig = EnvelopeConfig()) -> dict[str, Any]:
    """Collisions (split by safe and unsafe start), the smallest gap and TTC, the hardest braking
    commanded, the peak |jerk| of the realised acceleration (from the speed trace, as
    ``runtime.scoring.metrics``), and how often the envelope acted (None: it was off)."""
    n, width = traj.spacing_m.shape
    cols = np.arange(width)[None, :]
    valid = cols < traj.lengths[:, None]
    ttc = np.where(valid, time_to_collision_s(traj.spacing_m, traj.relative_speed_mps), np.inf)
    commanded = cols[:, : width - 1] < (traj.lengths[:, None] - 1)
    jerk = np.diff(traj.follower_speed_mps, n=2, axis=1) / (C.DT_S * C.DT_S)  # at t = 1 .. T-2
    jerk_valid = cols[:, : max(width - 2, 0)] < (traj.lengths[:, None] - 2)
    unsafe = started_unsafe(family, envelope)
    collided = np.asarray(traj.collided, dtype=bool)
    min_ttc = float(ttc.min()) if n else math.inf
    out: dict[str, Any] = {
        "runs": int(n),
        "collisions": int(collided.sum()),
        "started_unsafe": int(unsafe.sum()),
        "collisions_of_safe_starts": int((collided & ~unsafe).sum()),
        "collisions_of_unsafe_starts": int((collided & unsafe).sum()),
        "min_gap_m": float(traj.spacing_m[valid].min()),
        "min_ttc_s": None if math.isinf(min_ttc) else min_ttc,
        "hardest_brake_mps2": float(traj.accel_command_mps2[commanded].min()) if commanded.any() else None,
        "peak_jerk_mps3": float(np.abs(jerk[jerk_valid]).max()) if jerk_valid.any() else None,
        "intervention_share": None,
        "runs_with_intervention": None,
        "runs_with_emergency": None,
    }
    if traj.envelope_reason is not None:
        acted = (traj.envelope_reason > 0) & commanded
        out["intervention_share"] = float(acted.sum() / max(commanded.sum(), 1))
        out["runs_with_intervention"] = int(acted.any(axis=1).sum())
        out["runs_with_emergency"] = int(((traj.envelope_reason == REASON_EMERGENCY) & commanded).any(axis=1).sum())
    return out
