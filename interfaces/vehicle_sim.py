"""``cf-vehicle-sim``: the vehicle and its radar at the other end of the CAN bus.

The leader is replayed from a car-following event (NGSIM, or any file the data layer
reads); the follower is moved by the acceleration commands it receives, through the
project's one simulator (``runtime.simulation.BatchSimulator`` with one slot, hence the
same kinematics and clipping as replay and training). Each period it sends one
``CF_SENSOR`` frame (gap, ego speed, relative speed, lead-valid, counter, CRC) and reads
every ``CF_ACCEL_CMD`` frame that came in, checked like the runtime checks its input.

Use it in-process (what ``cf-runtime --source <ch> --can-interface virtual
--with-vehicle-sim`` and the tests do)::

    with VehicleSim("ch0", "virtual", events, event_index=0) as sim, CanSource("ch0", "virtual") as src:
        while not sim.finished:
            sim.step()                  # apply the last command, send this period's frame
            reading = src.read()
            src.send(Command(policy(reading)))

or as its own process, paced at 10 Hz: ``cf-vehicle-sim --channel vcan0``.

Timing of a step: step 0 sends the event's first row and does not move. Every later
step first applies the newest valid command received since the previous step, moving
the follower one dt, then sends the new state; so the command computed from frame k
moves the car to frame k+1, exactly as the ``replay`` source does. The step that reaches
an event's last row (or a collision, gap <= 0) still sends its frame. With
``event_index=None`` the sim drives every event in turn: the next step starts the next
event at its first row (sent, not moved). After the last event the sim is ``finished``
and later steps do nothing.

Commands: until the first valid command arrives the sim waits (keeps sending the first
row; ``wait_for_command=False`` starts at once with 0 m/s^2). After that it holds the last
valid command while none arrives; after ``command_timeout_s`` (0.5 s) without one, the
vehicle brakes on its own at ``timeout_decel_mps2`` (-2 m/s^2, or the held command if it
brakes harder) until commands return: a car whose controller falls silent slows down
instead of cruising on. Rejected command frames (CRC, counter, range, DLC) are counted in
``command_counts`` and ignored.

Radar: a gap beyond 250 m (the sensor frame's range) is sent as 250 m with LEAD_VALID=0.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np

from interfaces.can_codec import (
    COMMAND_FRAME_ID,
    COUNTER_MODULO,
    SENSOR_FRAME_ID,
    CanCodec,
    CommandFrame,
    RxChecker,
    RxCounts,
    default_codec,
)
from interfaces.can_source import MAX_FRAMES_PER_READ, BusUnavailableError, open_bus
from runtime import constants as C
from runtime.atomic import write_json_atomic
from runtime.contracts import ControllerState
from runtime.data.events import Event, EventDataError, EventSet, validate_event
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


def resolve_events(events: object = None, event_index: int | None = 0) -> list[Event]:
    """The events to drive, in order: one (``event_index``) or all (``event_index=None``).

    ``events``: an Event, a (T, 4) matrix, a sequence of them or an EventSet, a file
    path, or None for the downloaded NGSIM data (FileNotFoundError without it).
    """
    if isinstance(events, Event):
        return [events]
    if isinstance(events, np.ndarray):
        return [Event(validate_event(events, "array", 0), "array", 0)]
    if events is None or isinstance(events, (str, os.PathLike)):
        from runtime.data import load_events
        from runtime.data.ngsim import require_event_files

        files = require_event_files() if events is None else [Path(events)]
        events = load_events(files)
    seq: Sequence[object] = events.events if isinstance(events, EventSet) else list(events)  # type: ignore[arg-type]
    if not seq:
        raise IndexError("no events to drive")
    if event_index is None:
        picked = list(enumerate(seq))
    elif -len(seq) <= event_index < len(seq):
        picked = [(event_index % len(seq), seq[event_index])]
    else:
        raise IndexError(f"event {event_index} does not exist: the data has {len(seq)} events (0..{len(seq) - 1})")
    return [e if isinstance(e, Event) else Event(validate_event(e, "events", i), "events", i) for i, e in picked]


def resolve_event(events: object = None, event_index: int = 0) -> Event:
    """The one event ``event_index`` of ``events`` (see :func:`resolve_events`)."""
    return resolve_events(events, event_index)[0]


class VehicleSim:
    """The vehicle end of the bus: one event's leader replayed, the follower commanded over CAN."""

    def __init__(
        self,
        channel: str = "vcan0",
        interface: str = "socketcan",
        events: object = None,
        event_index: int | None = 0,
        *,
        period_s: float = C.DT_S,
        bus: can.BusABC | None = None,
        own_bus: bool = True,
        wait_for_command: bool = True,
        command_timeout_s: float = COMMAND_TIMEOUT_S,
        timeout_decel_mps2: float = TIMEOUT_DECEL_MPS2,
        codec: CanCodec | None = None,
        **bus_kwargs: object,
    ) -> None:
        if not period_s > 0 or not command_timeout_s > 0:
            raise ValueError("period_s and command_timeout_s must be positive")
        self.events = resolve_events(events, event_index)
        self.codec = codec or default_codec()
        self.period_s = period_s
        self.wait_for_command = wait_for_command
        self.command_timeout_periods = max(1, int(round(command_timeout_s / period_s)))
        self.timeout_decel_mps2 = timeout_decel_mps2
        self.gap_max_m = self.codec.spec(SENSOR_FRAME_ID, "GAP_M").maximum
        self.bus = bus if bus is not None else open_bus(channel, interface, **bus_kwargs)
        self._own_bus = own_bus
        self.channel = channel
        self.checker = RxChecker(COMMAND_FRAME_ID, self.codec)
        self._command: CommandFrame | None = None
        self._periods_since_command = 0
        self._tx_counter = 0
        self.steps = 0
        self.moved_steps = 0
        self.frames_sent = 0
        self.tx_errors = 0
        self.rx_errors = 0
        self.timeout_periods = 0
        """Steps driven by the command timeout's braking."""
        self.collisions = 0
        self.rows_driven = 0
        self.min_gap_m = math.inf
        self._closed = False
        self.event_number = -1
        """Position in ``events`` of the event being driven."""
        self._start_next_event()
        self.state = self._state(-1, accel=0.0, moved=False, fresh=False, timed_out=False, sent=False)
        """The latest state (step -1: before the first step)."""

    # -- one period ----------------------------------------------------------------------
    def _start_next_event(self) -> None:
        self.event_number += 1
        self.event = self.events[self.event_number]
        self._sim = BatchSimulator([self.event], n_slots=1, dt_s=self.period_s)
        self._sim.load([0], [0])
        self.collided = False
        """The current event ended in a collision."""
        self._event_fresh = True  # its first row is sent before anything moves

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
        fresh = self._receive()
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
            self.timeout_periods += timed_out
        sent = self._send_frame()
        self.min_gap_m = min(self.min_gap_m, float(self._sim.spacing_m[0]))
        self.state = self._state(self.steps, accel, moved, fresh, timed_out, sent)
        self.steps += 1
        return self.state

    def _receive(self) -> bool:
        fresh = False
        try:
            for _ in range(MAX_FRAMES_PER_READ):
                msg = self.bus.recv(timeout=0.0)
                if msg is None:
                    break
                res = self.checker.check(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame,
                                         msg.is_error_frame)
                if res.ok:
                    self._command = res.frame  # type: ignore[assignment]
                    fresh = True
        except (can.CanError, OSError, ValueError):
            self.rx_errors += 1
        self.checker.end_period()
        self._periods_since_command = 0 if fresh else self._periods_since_command + 1
        return fresh

    def _accel(self) -> tuple[float, bool]:
        held = self._command.accel_mps2 if self._command is not None else 0.0
        if self._command is not None and self._periods_since_command >= self.command_timeout_periods:
            return min(held, self.timeout_decel_mps2), True
        return held, False

    def _send_frame(self) -> bool:
        gap = float(self._sim.spacing_m[0])
        data = self.codec.encode_sensor(gap, float(self._sim.follower_speed_mps[0]),
                                        float(self._sim.relative_speed_mps[0]), gap <= self.gap_max_m,
                                        self._tx_counter)
        self._tx_counter = (self._tx_counter + 1) % COUNTER_MODULO
        try:
            self.bus.send(can.Message(arbitration_id=SENSOR_FRAME_ID, data=data, is_extended_id=False), timeout=0.01)
        except (can.CanError, OSError, ValueError):
            self.tx_errors += 1
            return False
        self.frames_sent += 1
        return True

    def _state(self, step: int, accel: float, moved: bool, fresh: bool, timed_out: bool, sent: bool
               ) -> VehicleState:
        s = self._sim
        row = int(s.t[0])
        return VehicleState(
            step=step, event_number=self.event_number,
            row=row, time_s=row * self.period_s,
            spacing_m=float(s.spacing_m[0]), follower_speed_mps=float(s.follower_speed_mps[0]),
            relative_speed_mps=float(s.relative_speed_mps[0]), leader_speed_mps=float(s.leader_speed_mps()[0]),
            accel_applied_mps2=float(accel), moved=moved,
            command_state=self._command.state if self._command is not None else None,
            command_fresh=fresh, command_timed_out=timed_out, frame_sent=sent,
            collided=self.collided, finished=self.finished,
        )

    # -- lifetime ---------------------------------------------------------------------------
    @property
    def command_counts(self) -> RxCounts:
        return self.checker.counts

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
            "frames_sent": self.frames_sent,
            "tx_errors": self.tx_errors,
            "rx_errors": self.rx_errors,
            "command_timeout_periods": self.timeout_periods,
            "commands": self.command_counts.as_dict(),
        }

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._own_bus:
            self.bus.shutdown()

    def __enter__(self) -> VehicleSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def run_realtime(sim: VehicleSim, seconds: float | None = None, progress: bool = True) -> dict[str, object]:
    """Step ``sim`` at 1 / period_s on a monotonic deadline grid until the event ends,
    ``seconds`` of running have passed, or Ctrl-C. Returns the summary (+ pacing)."""
    from tqdm import tqdm

    from runtime.ratekeeper import Ratekeeper

    max_steps = None if seconds is None else max(1, int(round(seconds / sim.period_s)))
    total = max_steps if max_steps is not None else sum(e.steps for e in sim.events)
    rk = Ratekeeper(1.0 / sim.period_s)
    interrupted = False
    bar = tqdm(total=total, unit="step", disable=not progress, desc=f"vehicle sim {sim.channel}")
    try:
        while not sim.finished and (max_steps is None or sim.steps < max_steps):
            state = sim.step()
            bar.update(1)
            if state.command_state is None and sim.steps % 10 == 1:
                bar.set_postfix_str("waiting for the first command")
            elif state.moved:
                bar.set_postfix(gap_m=f"{state.spacing_m:.1f}", v_mps=f"{state.follower_speed_mps:.1f}")
            rk.keep_time()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    out = sim.summary()
    out.update(interrupted=interrupted, overruns=rk.overruns)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cf-vehicle-sim",
        description="Play the vehicle and its radar on a CAN bus at 10 Hz: replay an event's leader, move the "
                    "follower by the CF_ACCEL_CMD frames received, send a CF_SENSOR frame every period "
                    "(frames in interfaces/car_following.dbc). Run cf-runtime --source <channel> against it.",
    )
    p.add_argument("--channel", default="vcan0", help="CAN channel to use (default vcan0)")
    p.add_argument("--can-interface", default="socketcan",
                   help="python-can interface (default socketcan; 'virtual' only reaches buses in this process)")
    p.add_argument("--events", type=Path, default=None,
                   help="event file (.mat/.npy/.csv/.parquet); default: the downloaded NGSIM data, else the "
                        "bundled scenarios")
    p.add_argument("--event", default="0", metavar="N|all",
                   help="index of the event in the data (default 0), or 'all' to drive every event in turn")
    p.add_argument("--seconds", type=float, default=None,
                   help="stop after this many seconds of running (default: until the event ends or Ctrl-C)")
    p.add_argument("--command-timeout", type=float, default=COMMAND_TIMEOUT_S, metavar="S",
                   help=f"brake at {TIMEOUT_DECEL_MPS2} m/s^2 after S seconds without a valid command "
                        f"(default {COMMAND_TIMEOUT_S})")
    p.add_argument("--no-wait", action="store_true",
                   help="start the event at once instead of waiting for the first command (0 m/s^2 until then)")
    p.add_argument("--json", type=Path, default=None, help="write the run summary to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _default_events() -> object:
    """The NGSIM data if downloaded, else the bundled scenarios (and say so)."""
    from runtime.data.ngsim import NGSIM_FILES, default_data_dir, default_event_files

    if len(default_event_files()) == len(NGSIM_FILES):
        return None
    from runtime.scenarios import scenario_events

    print(f"cf-vehicle-sim: no NGSIM data in {default_data_dir()}; driving the bundled scenarios", file=sys.stderr)
    return scenario_events()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.seconds is not None and not args.seconds > 0:
        print("cf-vehicle-sim: --seconds must be positive", file=sys.stderr)
        return 2
    if not args.command_timeout > 0:
        print("cf-vehicle-sim: --command-timeout must be positive", file=sys.stderr)
        return 2
    if args.event == "all":
        event_index = None
    else:
        try:
            event_index = int(args.event)
        except ValueError:
            print(f"cf-vehicle-sim: --event: expected an index or 'all', got {args.event!r}", file=sys.stderr)
            return 2
    try:
        events = args.events if args.events is not None else _default_events()
        sim = VehicleSim(args.channel, args.can_interface, events, event_index, wait_for_command=not args.no_wait,
                         command_timeout_s=args.command_timeout)
    except (FileNotFoundError, EventDataError, IndexError, BusUnavailableError) as exc:
        where = f"--events {args.events}: " if isinstance(exc, (FileNotFoundError, EventDataError)) and args.events \
            else "--event: " if isinstance(exc, IndexError) else ""
        print(f"cf-vehicle-sim: {where}{exc}", file=sys.stderr)
        return 2
    with sim:
        what = (f"event {sim.event.source}#{sim.event.index} ({sim.event.steps} rows)" if len(sim.events) == 1
                else f"{len(sim.events)} events ({sum(e.steps for e in sim.events)} rows)")
        print(f"cf-vehicle-sim: {what} on {args.can_interface}:{args.channel}", file=sys.stderr)
        summary = run_realtime(sim, args.seconds, progress=not args.quiet)
    summary.update(channel=args.channel, interface=args.can_interface)
    c = summary["commands"]
    min_gap = summary["min_gap_m"]
    print(f"steps {summary['steps']}, events {summary['events_started']}/{summary['events']}, rows driven "
          f"{summary['rows_driven']}, collisions {summary['collisions']}, min gap "
          f"{'-' if min_gap is None else f'{min_gap:.2f} m'}, "
          f"commands accepted {c['accepted']} (crc {c['crc']}, counter {c['repeated'] + c['late']}, "
          f"lost {c['frames_lost']}), timeout periods {summary['command_timeout_periods']}, "
          f"overruns {summary['overruns']}")
    if args.json is not None:
        write_json_atomic(args.json, summary, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())

__all__ = ["COMMAND_TIMEOUT_S", "TIMEOUT_DECEL_MPS2", "VehicleSim", "VehicleState", "main", "resolve_event",
           "resolve_events", "run_realtime"]
