"""The driver's controls of the adaptive cruise control: engage, cancel, set speed, resume, the gap
setting, brake and gas; the state machine that turns them into the cruise's engagement; and a
scripted driver for the simulators.

States (``AccState``) and transitions, checked in this order each period (brake first: the
driver's foot always wins):

=================  =====================================================================================
input              transition
=================  =====================================================================================
brake pressed      any engaged state -> DISENGAGED (``brake``); the set speed is kept for a resume
cancel             any engaged state -> DISENGAGED (``cancel``)
engage             DISENGAGED -> ENGAGED (``engage``), at the set speed given, else at the car's speed
resume             DISENGAGED -> ENGAGED (``resume``) at the last set speed (none yet: ignored)
gas pressed        ENGAGED -> GAS_OVERRIDE (``gas``); released: GAS_OVERRIDE -> ENGAGED (``gas_released``)
set speed          while engaged: the new set speed (counted as ``set_speed``)
gap setting        at any time: the personality used (counted as ``gap``)
=================  =====================================================================================

What the runtime commands in each state (``runtime.safety.supervisor``): DISENGAGED: nothing of its own
(the command is 0 m/s^2 and the state says DISENGAGED; the driver drives); ENGAGED: the cruise
over the follower; GAS_OVERRIDE: the same, but never braking (``max(command, 0)``). Faults fall
back as ever, in every state.

``DriverScript`` is a driver for the simulators: presses at given times (``--driver-script``).
"""

from __future__ import annotations

import enum
import json
import math
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from runtime.safety.cruise import check_set_speed

DRIVER_BRAKE_MPS2 = -2.0
"""The scripted driver's braking while the brake pedal is held (firm, not an emergency)."""
DRIVER_GAS_MPS2 = 1.0
"""The scripted driver's acceleration while the gas pedal is held."""

GAP_SETTINGS: tuple[str, ...] = ("relaxed", "standard", "aggressive")
"""The gap button's settings, as openpilot's personalities (``runtime.scoring.reward.PERSONALITY_TARGET_GAP_S``)."""
DEFAULT_GAP = "standard"


class AccState(enum.IntEnum):
    DISENGAGED = 0
    ENGAGED = 1
    GAS_OVERRIDE = 2


@dataclass(frozen=True)
class DriverInput:
    """One period of the driver's controls (buttons are presses this period; pedals are held)."""

    engage: bool = False
    cancel: bool = False
    resume: bool = False
    set_speed_mps: float | None = None
    """A set speed chosen this period (None: unchanged)."""
    gap: str | None = None
    """A gap setting chosen this period (None: unchanged)."""
    brake: bool = False
    gas: bool = False


class DriverStateMachine:
    """The engagement of one car; every transition is counted and kept (step, from, to, why)."""

    def __init__(self, engaged: bool = False, set_speed_mps: float | None = None, gap: str = DEFAULT_GAP) -> None:
        self.state = AccState.ENGAGED if engaged else AccState.DISENGAGED
        self.set_speed_mps = set_speed_mps
        self.gap = gap
        self.counts: Counter[str] = Counter()
        self.transitions: list[tuple[int, str, str, str]] = []
        self.settings: list[tuple[int, str, Any]] = []
        """Every change of a setting (step, ``gap`` or ``set_speed``, the new value), in order."""

    def _go(self, step: int, to: AccState, why: str) -> None:
        if to != self.state:
            self.transitions.append((step, self.state.name, to.name, why))
            self.state = to
        self.counts[why] += 1

    def step(self, step: int, inp: DriverInput, speed_mps: float) -> AccState:
        """Apply this period's controls; the state after them."""
        engaged = self.state != AccState.DISENGAGED
        if inp.gap is not None and inp.gap != self.gap:
            if inp.gap not in GAP_SETTINGS:
                raise ValueError(f"gap setting {inp.gap!r}: choose from {', '.join(GAP_SETTINGS)}")
            self.gap = inp.gap
            self.counts["gap"] += 1
            self.settings.append((step, "gap", inp.gap))
        if inp.brake and engaged:
            self._go(step, AccState.DISENGAGED, "brake")
        elif inp.cancel and engaged:
            self._go(step, AccState.DISENGAGED, "cancel")
        elif not engaged and not inp.brake and inp.engage:
            self.set_speed_mps = check_set_speed(inp.set_speed_mps if inp.set_speed_mps is not None
                                                 else max(speed_mps, 0.0))
            self._go(step, AccState.ENGAGED, "engage")
        elif not engaged and not inp.brake and inp.resume and self.set_speed_mps is not None:
            self._go(step, AccState.ENGAGED, "resume")
        elif engaged:
            if inp.set_speed_mps is not None and inp.set_speed_mps != self.set_speed_mps:
                self.set_speed_mps = check_set_speed(inp.set_speed_mps)
                self.counts["set_speed"] += 1
                self.settings.append((step, "set_speed", self.set_speed_mps))
            if inp.gas and self.state == AccState.ENGAGED:
                self._go(step, AccState.GAS_OVERRIDE, "gas")
            elif not inp.gas and self.state == AccState.GAS_OVERRIDE:
                self._go(step, AccState.ENGAGED, "gas_released")
        return self.state

    def summary(self) -> dict[str, Any]:
        return {"state": self.state.name, "set_speed_mps": self.set_speed_mps, "gap": self.gap,
                "events": dict(sorted(self.counts.items())), "transitions": len(self.transitions)}


_BUTTONS = ("engage", "cancel", "resume")
_PEDALS = ("brake", "gas")


class DriverScript:
    """A driver for the simulators: at each listed time (s of simulated time), presses and settings.

    The script is JSON: a list of ``{"t_s": 12.0, "engage": true, "set_speed_mps": 30}``-style entries;
    buttons (engage, cancel, resume) are pressed for that one period, pedals (brake, gas: true/false)
    held until changed, a set speed or gap setting chosen that period."""

    def __init__(self, entries: list[dict[str, Any]], dt_s: float) -> None:
        self.dt_s = dt_s
        self._at: dict[int, dict[str, Any]] = {}
        known = {"t_s", "set_speed_mps", "gap", *_BUTTONS, *_PEDALS}
        for i, e in enumerate(entries):
            if not isinstance(e, dict) or "t_s" not in e:
                raise ValueError(f"driver script entry {i}: needs an object with t_s")
            unknown = set(e) - known
            if unknown:
                raise ValueError(f"driver script entry {i}: unknown keys {', '.join(sorted(unknown))}; known: "
                                 f"{', '.join(sorted(known))}")
            t = float(e["t_s"])
            if not (math.isfinite(t) and t >= 0.0):
                raise ValueError(f"driver script entry {i}: t_s must be a time >= 0, got {e['t_s']}")
            if e.get("gap") is not None and e["gap"] not in GAP_SETTINGS:
                raise ValueError(f"driver script entry {i}: gap must be one of {', '.join(GAP_SETTINGS)}")
            if e.get("set_speed_mps") is not None:
                check_set_speed(e["set_speed_mps"], f"driver script entry {i}: set_speed_mps")
            self._at.setdefault(int(round(t / dt_s)), {}).update(e)
        self._pedals = {p: False for p in _PEDALS}

    @classmethod
    def load(cls, path: str | Path, dt_s: float) -> DriverScript:
        try:
            entries = json.loads(Path(path).read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable JSON driver script ({exc})") from None
        if not isinstance(entries, list):
            raise ValueError(f"{path}: a driver script is a JSON list of timed entries")
        return cls(entries, dt_s)

    def reset(self) -> None:
        self._pedals = {p: False for p in _PEDALS}

    def pedal_accel_mps2(self, command_mps2: float) -> float:
        """What the car does with the command while the driver's feet are on the pedals (the vehicle side)."""
        if self._pedals["brake"]:
            return min(command_mps2, DRIVER_BRAKE_MPS2)
        if self._pedals["gas"]:
            return max(command_mps2, DRIVER_GAS_MPS2)
        return command_mps2

    def input(self, step: int) -> DriverInput:
        """The controls at this step of a run."""
        e = self._at.get(step, {})
        for p in _PEDALS:
            if p in e:
                self._pedals[p] = bool(e[p])
        inp = DriverInput(**{b: bool(e.get(b, False)) for b in _BUTTONS}, set_speed_mps=e.get("set_speed_mps"),
                          gap=e.get("gap"))
        return replace(inp, **self._pedals)
