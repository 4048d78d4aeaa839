"""The CAN source: observations from ``CF_SENSOR`` frames, commands as ``CF_ACCEL_CMD``.

Signature (for the runtime's source registry)::

    CanSource(channel: str = "vcan0", interface: str = "socketcan", period_s: float = 0.1, *,
              bus: can.BusABC | None = None, own_bus: bool = True, rx_wait_s: float = 0.0,
              send_timeout_s: float = 0.01, stale_periods: int = 3, codec: CanCodec | None = None,
              **bus_kwargs)

``interface`` is any python-can interface name: ``socketcan`` on Linux (``vcan0`` or a real
``can0``), ``virtual`` for python-can's in-process bus (two buses on the same channel name
see each other's frames; what the tests and ``--with-vehicle-sim`` use). A ``bus`` passed
in (for example an :class:`interfaces.faults.FaultyBus`) is used instead of opening one,
and shut down by :meth:`close` unless ``own_bus=False``. A socketcan channel that does not
exist raises :class:`BusUnavailableError` saying how to create it.

Each period the runtime calls :meth:`read` once: it drains every frame waiting on the bus
(non-blocking; with ``rx_wait_s > 0`` it first waits up to that long for a frame), checks
each with :class:`interfaces.can_codec.RxChecker` and returns the newest accepted one:

* ``fresh=True, fault=None``: a valid frame arrived this period (other frames rejected in
  the same period are only counted).
* ``fresh=False, fault=<name>``: no valid frame, and the newest rejected one failed a
  check: ``crc``, ``dlc``, ``counter`` (repeated or late), ``range`` (out of range / SNA).
* ``fresh=False, fault="bus"``: the bus failed (closed, interface down).
* ``fresh=False, fault=None``: nothing arrived. The values are those of the last valid
  frame (NaN before the first one); the supervisor's stale rule (3 periods) applies.

:meth:`send` packs the command with its own rolling counter and CRC; a failed send is
counted (``send_errors``), never raised. ``counts``/:meth:`summary` give the receiver's
counters for the run summary.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator
from typing import Any

import can

from interfaces.can_codec import (
    COMMAND_FRAME_ID,
    COUNTER_MODULO,
    SENSOR_FRAME_ID,
    STALE_PERIODS,
    CanCodec,
    RxChecker,
    RxCounts,
    SensorFrame,
    default_codec,
)
from runtime.contracts import (
    Command,
    ControllerState,
    Run,
    RunContext,
    SensorReading,
    Source,
    SourceOpenError,
    SourcePlugin,
)

DEFAULT_PERIOD_S = 0.1
MAX_FRAMES_PER_READ = 1000
"""Upper bound on the frames one read drains, so a flooded bus cannot stall the loop."""


class BusUnavailableError(OSError):
    """The CAN channel cannot be opened; the message says how to fix it."""


def vcan_hint(channel: str) -> str:
    return (f"create it with: sudo ip link add dev {channel} type vcan && sudo ip link set up {channel}, "
            f"or use --can-interface virtual")


def open_bus(channel: str, interface: str = "socketcan", **bus_kwargs: object) -> can.BusABC:
    """A python-can bus, or BusUnavailableError naming the channel and how to create it."""
    try:
        return can.Bus(channel=channel, interface=interface, **bus_kwargs)
    except (OSError, can.CanError, ValueError, ImportError) as exc:
        hint = vcan_hint(channel) if interface == "socketcan" else "check --can-interface and the channel name"
        raise BusUnavailableError(
            f"CAN channel {channel!r} (interface {interface!r}) cannot be opened ({exc}); {hint}") from exc


class CanSource(Source):
    """A :class:`interfaces.base.Source` on a python-can bus with the ``car_following.dbc`` frames."""

    name = "can"

    def __init__(
        self,
        channel: str = "vcan0",
        interface: str = "socketcan",
        period_s: float = DEFAULT_PERIOD_S,
        *,
        bus: can.BusABC | None = None,
        own_bus: bool = True,
        rx_wait_s: float = 0.0,
        send_timeout_s: float = 0.01,
        stale_periods: int = STALE_PERIODS,
        codec: CanCodec | None = None,
        **bus_kwargs: object,
    ) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.channel = channel
        self.interface = interface
        self.period_s = period_s
        self.rx_wait_s = min(max(rx_wait_s, 0.0), period_s)
        self.send_timeout_s = send_timeout_s
        self.codec = codec or default_codec()
        self.bus = bus if bus is not None else open_bus(channel, interface, **bus_kwargs)
        self._own_bus = own_bus
        self.name = f"can:{channel}"
        self.checker = RxChecker(SENSOR_FRAME_ID, self.codec, stale_periods)
        self._last: SensorFrame | None = None
        self._tx_counter = 0
        self.commands_sent = 0
        self.send_errors = 0
        self.bus_errors = 0
        """Periods in which receiving failed (bus closed or down)."""
        self._closed = False

    # -- Source ---------------------------------------------------------------------------
    @property
    def label(self) -> str:
        return f"{self.interface}:{self.channel}"

    def read(self) -> SensorReading:
        accepted: SensorFrame | None = None
        fault: str | None = None
        try:
            timeout = self.rx_wait_s
            for _ in range(MAX_FRAMES_PER_READ):
                msg = self.bus.recv(timeout=timeout)
                if msg is None:
                    break
                timeout = 0.0
                res = self.checker.check(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame,
                                         msg.is_error_frame)
                if res.ok:
                    accepted = res.frame  # type: ignore[assignment]
                    fault = None
                elif res.fault is not None:
                    fault = res.fault
        except (can.CanError, OSError, ValueError):
            # python-can raises CanOperationError on a closed bus, OSError when the interface goes down
            self.bus_errors += 1
            fault = "bus"
        self.checker.end_period()
        if accepted is not None:
            self._last = accepted
            fault = None
        return self._reading(fresh=accepted is not None, fault=fault)

    def _reading(self, fresh: bool, fault: str | None) -> SensorReading:
        f = self._last
        if f is None:
            return SensorReading(math.nan, math.nan, math.nan, lead_valid=False, fresh=False, fault=fault)
        return SensorReading(f.gap_m, f.ego_speed_mps, f.relative_speed_mps, lead_valid=f.lead_valid, fresh=fresh,
                             fault=fault, leader_speed_mps=f.ego_speed_mps + f.relative_speed_mps)

    def send(self, command: Command) -> None:
        data = self.codec.encode_command(command.accel_mps2, ControllerState(command.state), self._tx_counter)
        # the counter advances even when the send fails: the receiver then sees the frame as lost
        self._tx_counter = (self._tx_counter + 1) % COUNTER_MODULO
        msg = can.Message(arbitration_id=COMMAND_FRAME_ID, data=data, is_extended_id=False,
                          timestamp=time.time())
        try:
            self.bus.send(msg, timeout=self.send_timeout_s)
            self.commands_sent += 1
        except (can.CanError, OSError, ValueError):
            self.send_errors += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._own_bus:
            self.bus.shutdown()

    # -- state for the run summary --------------------------------------------------------
    @property
    def counts(self) -> RxCounts:
        return self.checker.counts

    @property
    def stale(self) -> bool:
        return self.checker.stale

    def summary(self) -> dict[str, int]:
        """Receiver and sender counters, flat, for the run's JSON summary."""
        out = {f"rx_{k}": v for k, v in self.counts.as_dict().items()}
        out.update(tx_commands=self.commands_sent, tx_errors=self.send_errors, bus_errors=self.bus_errors)
        return out


DEFAULT_INTERFACE = "socketcan"
CHANNEL_NAME = re.compile(r"^(v|vx|sl)?can\d+$|^[a-z][a-z0-9+.-]*://", re.IGNORECASE)
"""Names taken as CAN channels without --can-interface: can0, vcan0, vxcan1, slcan0, or a URL
(a network interface such as python-can-remote's ws://host:port/)."""


class CanPlugin(SourcePlugin):
    """``--source CHANNEL``: a CAN bus through python-can (``--source can`` is vcan0)."""

    name = "can"
    summary = ("a CAN bus through python-can: --source CHANNEL (can0, vcan0, slcan0, a URL; any name with "
               "--can-interface), the vehicle at the other end (cf-vehicle-sim); real time unless --fast")
    realtime_by_default = True

    def add_arguments(self, parser: Any) -> None:
        parser.add_argument("--can-interface", default=None, metavar="NAME",
                            help=f"python-can interface of the channel: {DEFAULT_INTERFACE} (Linux, the default), "
                                 "virtual (a bus inside this process, for tests and the one-process demo), or any "
                                 "other python-can interface; giving it makes any --source name a CAN channel")
        parser.add_argument("--with-vehicle-sim", action="store_true",
                            help="run the vehicle simulator (the other end of the bus) inside this process, "
                                 "stepped once per period by the loop, over --events / --event; use with "
                                 "--can-interface virtual")

    def accepts_name(self, name: str, args: Any) -> bool:
        return args.can_interface is not None or bool(CHANNEL_NAME.match(name))

    def uses_events(self, args: Any) -> bool:
        return bool(args.with_vehicle_sim)

    def runs(self, name: str, args: Any, context: RunContext) -> Iterator[Run]:
        channel = "vcan0" if name == self.name else name
        interface = args.can_interface or DEFAULT_INTERFACE
        peers: dict[str, Any] = {}
        if args.with_vehicle_sim:
            from interfaces.vehicle_sim import VehicleSim

            try:
                peers["vehicle_sim"] = VehicleSim(channel, interface, list(context.events()), None,
                                                  period_s=context.dt_s)
            except Exception as exc:  # python-can raises OSError / CanError subclasses per backend
                raise SourceOpenError(f"--with-vehicle-sim: cannot start the vehicle simulator on {channel}: "
                                      f"{exc}") from None
        try:
            source = CanSource(channel, interface, period_s=context.dt_s)
        except Exception as exc:
            for peer in peers.values():
                peer.close()
            raise SourceOpenError(f"--source {channel}: {exc}") from None
        sim = peers.get("vehicle_sim")
        yield Run(source, peers, stop=(lambda: sim.finished) if sim is not None else None)


PLUGIN = CanPlugin()
