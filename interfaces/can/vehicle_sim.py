"""The vehicle and its radar at the other end of the CAN bus (``VehicleSim``).

The leader is replayed from car-following events; the follower is moved by the
acceleration commands received, through the project's one simulator
(``runtime.simulation.BatchSimulator`` with one slot, hence the same kinematics as replay
and training). The sim is a :class:`interfaces.can.endpoint.CanEndpoint`: each period it
receives every ``CF_ACCEL_CMD`` frame (checked exactly as the runtime checks its input,
bounded in time) and sends one ``CF_SENSOR`` frame (gap, ego speed, relative speed,
lead-valid, counter, CRC).

Use it in-process (what ``cf-runtime --source <ch> --can-interface virtual
--with-vehicle-sim`` and the tests do)::

    with VehicleSim("ch0", "virtual", events, event_index=0) as sim, CanSource("ch0", "virtual") as src:
        while not sim.finished:
            sim.step()                  # apply the last command, send this period's frame
            reading = src.read()
            src.send(Command(policy(reading)))

or paced at 10 Hz as its own process: ``cf-vehicle-sim`` (``interfaces.can.cli``,
over ``interfaces.can.vehicle_sim_run.run_realtime``).

Timing of a step: step 0 sends the event's first row and does not move. Every later
step first applies the newest valid command received since the previous step, moving
the follower one dt, then sends the new state; so the command computed from frame k
moves the car to frame k+1, exactly as the ``replay`` source does. The step that reaches
an event's last row (or a collision) still sends its frame. With ``event_index=None``
the sim drives every event in turn: the next step starts the next event at its first
row (sent, not moved). After the last event the sim is ``finished`` and later steps do
nothing.

Commands: until the first valid command arrives the sim waits (keeps sending the first
row; ``wait_for_command=False`` starts at once with 0 m/s^2). After that it holds the last
valid command while none arrives; after ``command_timeout_s`` (0.5 s) without one, the
vehicle brakes on its own at ``timeout_decel_mps2`` (-2 m/s^2, or the held command if it
brakes harder) until commands return: a car whose controller falls silent slows down
instead of cruising on. Rejected command frames (CRC, counter, range, DLC, aged, replayed)
are counted in ``command_counts`` and ignored. The plant takes every command the DBC's
``ACCEL_CMD_MPS2`` can carry (its valid range, which includes the supervisor's emergency
braking), not only the policy's [-3, 3].

Radar: a gap beyond the sensor frame's ``GAP_M`` range is sent as its maximum with
``lead_valid`` false.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from interfaces.can.codec import COMMAND_MESSAGE, SENSOR_MESSAGE
from interfaces.can.driver_frame import DRIVER_MESSAGE, encode_driver
from interfaces.can.endpoint import CanEndpoint
from runtime import constants as C
from runtime.contracts import ControllerState
from runtime.data.events import Event, validate_event
from runtime.data.selection import select_events
from runtime.safety.cruise import check_set_speed
from runtime.safety.driver import DriverInput, DriverScript
from runtime.simulation import BatchSimulator

COMMAND_TIMEOUT_S = 0.5
"""Without a valid command for this long, the vehicle brakes on its own."""
TIMEOUT_DECEL_MPS2 = -2.0
"""The vehicle's own braking after the command timeout: firm, not an emergency stop."""


@dataclass(frozen=True)
class VehicleState:
    """The vehicle after one :meth:`VehicleSim.step` (ground truth, for logs and tests)."""

    step: int
    """Index of the step that produced this state (0: the first)."""
    event_number: int
    """Position of the event being driven in ``VehicleSim.events``."""
    row: int
    """The event's data row the state corresponds to."""
    time_s: float
    """Event time, row * dt."""
    spacing_m: float
    follower_speed_mps: float
    relative_speed_mps: float
    leader_speed_mps: float
    accel_applied_mps2: float
    """The acceleration that moved the follower into this state (0 when it did not move)."""
    moved: bool
    command_state: ControllerState | None
    """Controller state of the command held (None: none yet)."""
    command_fresh: bool
    """A valid command arrived since the previous step."""
    command_timed_out: bool
    frame_sent: bool
    collided: bool
    """The current event ended in a collision (gap <= 0)."""
    finished: bool
    """The last event is over: further steps do nothing."""


def as_events(events: Sequence[Event | np.ndarray]) -> list[Event]:
    """Events as given, (T, 4) matrices wrapped (and validated) as events of source 'array'."""
    return [e if isinstance(e, Event) else Event(validate_event(e, "array", i), "array", i)
            for i, e in enumerate(events)]


class VehicleSim(CanEndpoint):
    """The vehicle end of the bus: the events' leaders replayed, the follower commanded over CAN.

    ``events``: the events (``runtime.data.selection.choose_events`` picks them for the
    commands); ``event_index``: one of them (``select_events``: an index, negative from the
    end) or None for all in turn. The keywords of :class:`CanEndpoint` (``bus``,
    ``own_bus``, ``rx_budget_s``, ``clock``, ...) pass through.
    """

    rx_message = COMMAND_MESSAGE
    tx_message = SENSOR_MESSAGE

    def __init__(
        self,
        channel: str = "vcan0",
        interface: str = "socketcan",
        events: Sequence[Event | np.ndarray] = (),
        event_index: int | None = 0,
        *,
        period_s: float = C.DT_S,
        wait_for_command: bool = True,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
        timeout_decel_mps2: float = TIMEOUT_DECEL_MPS2,
        driver: DriverScript | None = None,
        wheel_set_speed_mps: float = 30.0,
        **endpoint: Any,
    ) -> None:
        """``driver``: a scripted driver whose controls go out as ``CF_DRIVER`` frames each period
        (before ``CF_SENSOR``) and whose pedals act on the car as in replay
        (``DriverScript.pedal_accel_mps2``); ``wheel_set_speed_mps``: the set speed on the wheel
        until the script chooses another (every frame carries it)."""
        if not command_timeout_s > 0:
            raise ValueError("command_timeout_s must be positive")
        if not len(events):
            raise ValueError("no events to drive")
        chosen = as_events(events)
        self.events = [chosen[i] for i in select_events(chosen, event_index)]
        super().__init__(channel, interface, period_s, **endpoint)
        self.wait_for_command = wait_for_command
        self.command_timeout_periods = max(1, int(round(command_timeout_s / period_s)))
        self.timeout_decel_mps2 = timeout_decel_mps2
        self.driver = driver
        self.wheel_set_speed_mps = check_set_speed(wheel_set_speed_mps, "wheel_set_speed_mps")
        self.wheel_gap = "standard"
        """The gap setting on the wheel (``runtime.safety.driver.GAP_SETTINGS``)."""
        self.driver_frames_sent = 0
        gap = self.codec.spec(SENSOR_MESSAGE, "GAP_M")
        accel = self.codec.spec(COMMAND_MESSAGE, "ACCEL_CMD_MPS2")
        self.gap_max_m = gap.maximum
        self.accel_range_mps2 = (accel.minimum, accel.maximum)
        """What the plant accepts: the valid range of the command signal."""
        self._command: Any = None
        self._periods_since_command = 0
        self.steps = 0
        self.moved_steps = 0
        self.timeout_periods = 0
        """Steps driven by the command timeout's braking."""
        self.collisions = 0
        self.rows_driven = 0
        self.min_gap_m = math.inf
        self.event_number = -1
        """Position in ``events`` of the event being driven."""
        self._start_next_event()
        self.state = self._state(-1, accel=0.0, moved=False, fresh=False, timed_out=False, sent=False)
        """The latest state (step -1: before the first step)."""

    # -- one period ----------------------------------------------------------------------
    def _start_next_event(self) -> None:
        self.event_number += 1
        self.event = self.events[self.event_number]
        self._sim = BatchSimulator([self.event], n_slots=1, dt_s=self.period_s, accel_range_mps2=self.accel_range_mps2)
        self._sim.load([0], [0])
        self.collided = False
        """The current event ended in a collision."""
        self._event_fresh = True  # its first row is sent before anything moves
        self._event_rows = 0
        """Rows of this event driven so far: the scripted driver's clock (replay's step of the event)."""
        self._driver_row = -1
        """The last row of this event whose driver controls went out."""
        if self.driver is not None:
            self.driver.reset()

    @property
    def event_over(self) -> bool:
        """The current event has reached its last row or collided."""
        return not bool(self._sim.active[0])

    @property
    def finished(self) -> bool:
        """The last event is over (or the sim is closed)."""
        return self._closed or (self.event_over and self.event_number == len(self.events) - 1)

    def step(self) -> VehicleState:
        """Read the commands, move one dt (or start the next event), send one sensor frame."""
        if self.finished:
            self.state = self._state(self.steps, 0.0, False, False, False, False)
            return self.state
        got = self.receive()
        if got.fresh:
            self._command = got.frame
        self._periods_since_command = 0 if got.fresh else self._periods_since_command + 1
        moved, accel, timed_out = False, 0.0, False
        if self.event_over:
            self._start_next_event()
        if self._event_fresh:
            self._event_fresh = False  # this step sends the event's first row, nothing moves
        elif self._command is not None or not self.wait_for_command:
            accel, timed_out = self._accel()
            res = self._sim.step(np.array([accel], dtype=np.float64))
            if res.terminated[0]:
                self.collided = True
                self.collisions += 1
            moved = True
            self.moved_steps += 1
            self.rows_driven += 1
            self._event_rows += 1
            self.timeout_periods += timed_out
        if self.driver is not None:
            self._send_driver(self._driver_input())
        s = self._sim
        gap = float(s.spacing_m[0])
        sent = self.transmit(gap_m=gap, ego_speed_mps=float(s.follower_speed_mps[0]),
                             rel_speed_mps=float(s.relative_speed_mps[0]), lead_valid=gap <= self.gap_max_m)
        self.min_gap_m = min(self.min_gap_m, gap)
        self.state = self._state(self.steps, accel, moved, got.fresh, timed_out, sent)
        self.steps += 1
        return self.state

    def _driver_input(self) -> DriverInput:
        """The script's controls at this row of the event, once per row, on the drive's clock (as replay's):
        while the event waits for the first command the car stands at its first row, and the wheel goes
        out with nothing pressed (a press before the runtime listens would be lost)."""
        row = self._event_rows
        if row == self._driver_row:
            return DriverInput()
        self._driver_row = row
        return self.driver.input(row)

    def _send_driver(self, inp: DriverInput) -> None:
        """The wheel holds its set speed and gap setting until the script chooses others; every frame carries both."""
        if inp.set_speed_mps is not None:
            self.wheel_set_speed_mps = inp.set_speed_mps
        self.wheel_gap = inp.gap or self.wheel_gap
        inp = replace(inp, gap=self.wheel_gap)
        if self.transmit_side(DRIVER_MESSAGE, lambda k: encode_driver(inp, self.wheel_set_speed_mps, k, self.codec)):
            self.driver_frames_sent += 1

    def _accel(self) -> tuple[float, bool]:
        held = self._command.accel_cmd_mps2 if self._command is not None else 0.0
        if self.driver is not None:
            held = self.driver.pedal_accel_mps2(held)  # the driver's feet act on the car, as in replay
        if self._command is not None and self._periods_since_command >= self.command_timeout_periods:
            return min(held, self.timeout_decel_mps2), True
        return held, False

    def _state(self, step: int, accel: float, moved: bool, fresh: bool, timed_out: bool, sent: bool
               ) -> VehicleState:
        s = self._sim
        row = int(s.t[0])
        cmd = self._command
        return VehicleState(
            step=step, event_number=self.event_number,
            row=row, time_s=row * self.period_s,
            spacing_m=float(s.spacing_m[0]), follower_speed_mps=float(s.follower_speed_mps[0]),
            relative_speed_mps=float(s.relative_speed_mps[0]), leader_speed_mps=float(s.leader_speed_mps()[0]),
            accel_applied_mps2=float(accel), moved=moved,
            command_state=ControllerState(cmd.controller_state) if cmd is not None else None,
            command_fresh=fresh, command_timed_out=timed_out, frame_sent=sent,
            collided=self.collided, finished=self.finished,
        )

    # -- the run summary ----------------------------------------------------------------------
    @property
    def command_counts(self):
        return self.counts

    def summary(self) -> dict[str, object]:
        return {
            "event": f"{self.event.source}#{self.event.index}",
            "events": len(self.events),
            "events_started": self.event_number + 1,
            "event_rows": sum(e.steps for e in self.events),
            "steps": self.steps,
            "moved_steps": self.moved_steps,
            "rows_driven": self.rows_driven,
            "finished": self.finished,
            "collisions": self.collisions,
            "min_gap_m": None if math.isinf(self.min_gap_m) else self.min_gap_m,
            "command_timeout_periods": self.timeout_periods,
            "frames_sent": self.frames_sent,
            "tx_errors": self.tx_errors,
            "rx_errors": self.rx_errors,
            "rx_overloaded_periods": self.overloaded_periods,
            "rx_late_reads": self.late_reads,
            "bus_error": self.bus_error,
            "bus_reconnects": self.reconnects,
            "commands": self.counts.as_dict(),
            "driver_frames_sent": self.driver_frames_sent,
        }


__all__ = ["COMMAND_TIMEOUT_S", "TIMEOUT_DECEL_MPS2", "VehicleSim", "VehicleState", "as_events"]
