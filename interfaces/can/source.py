"""The CAN source: observations from ``CF_SENSOR`` frames, commands as ``CF_ACCEL_CMD``.

``CanSource(channel="vcan0", interface="socketcan", period_s=0.1, *, rx_wait_s=0.0, **endpoint)``
is a :class:`interfaces.can.endpoint.CanEndpoint` (the bus, the bounded receive, the
counters, the CRC and rolling counter; its keywords ``bus``, ``own_bus``, ``rx_budget_s``,
``max_frames``, ``max_age_s``, ``clock``, ...) and a ``runtime.contracts.Source``.

``interface`` is any python-can interface name: ``socketcan`` on Linux (``vcan0`` or a real
``can0``), ``virtual`` for python-can's in-process bus (two buses on the same channel name
see each other's frames; what the tests and ``--with-vehicle-sim`` use), ``remote`` for
the websocket bus of ``cf-bus-server`` (two processes on one machine without a kernel vcan;
the channel is ``ws://127.0.0.1:PORT/``). ``--can-key FILE`` authenticates the frames
(``interfaces.can.secoc``).

Each period the runtime calls :meth:`CanSource.read` once: one receive of the endpoint
(bounded in time and frames; with ``rx_wait_s > 0`` it first waits up to that long for a
frame), which returns the newest accepted frame of the period:

* ``fresh=True, fault=None``: a valid frame received within one period of this period's
  deadline (frames rejected in the same period are only counted).
* ``fresh=False, fault=<name>``: the period cannot be trusted: ``crc``, ``dlc``, ``counter``
  (repeated or late), ``range`` (out of range / SNA), ``stale_age`` (only frames older than
  one period), ``replayed``, ``impossible_loss``, ``two_senders`` (a second sender beside the
  real one), ``future_stamp``, ``auth`` / ``freshness`` (with a key: forged or replayed
  frames only), ``rx_overload`` (the drain hit its bound), ``bus`` (the bus failed; it is
  reopened in the background). The supervisor falls back at once on any of them.
* ``fresh=False, fault=None``: nothing arrived. The values are those of the last valid
  frame (NaN before the first one); the supervisor's stale rule applies.

:meth:`CanSource.send` packs the command with the node's rolling counter and CRC; a
failed send is counted, never raised. :meth:`CanSource.summary` gives the receiver's and
sender's counters for the run summary.
"""

from __future__ import annotations

import math
import re
import time
from collections.abc import Iterator
from typing import Any

from interfaces.can.codec import COMMAND_MESSAGE, SENSOR_MESSAGE
from interfaces.can.driver_frame import DRIVER_MESSAGE, driver_input
from interfaces.can.endpoint import DEFAULT_PERIOD_S, BusUnavailableError, CanEndpoint, open_bus
from interfaces.can.secoc import KeyFileError, secoc_from_key_file
from runtime.contracts import (
    Command,
    Run,
    RunContext,
    SensorReading,
    Source,
    SourceOpenError,
    SourcePlugin,
)

__all__ = ["BusUnavailableError", "CanPlugin", "CanSource", "PLUGIN", "open_bus"]


class CanSource(CanEndpoint, Source):
    """A ``runtime.contracts.Source`` on a python-can bus with the ``car_following.dbc`` frames."""

    name = "can"
    rx_message = SENSOR_MESSAGE
    tx_message = COMMAND_MESSAGE
    side_messages = (DRIVER_MESSAGE,)
    """The driver's controls (``CF_DRIVER``), when the vehicle sends them: ``SensorReading.driver``."""

    def __init__(self, channel: str = "vcan0", interface: str = "socketcan", period_s: float = DEFAULT_PERIOD_S,
                 *, rx_wait_s: float = 0.0, **endpoint: Any) -> None:
        super().__init__(channel, interface, period_s, **endpoint)
        self.rx_wait_s = min(max(rx_wait_s, 0.0), period_s)
        self.name = f"can:{channel}"
        self._last: Any = None
        self._pending: Any = None
        """What ``wait_for_first_frame`` received: the first period's frame."""

    @property
    def label(self) -> str:
        return f"{self.interface}:{self.channel}"

    def wait_for_first_frame(self, timeout_s: float) -> bool:
        """Before the first period: wait up to ``timeout_s`` for the vehicle's first valid sensor frame, which
        the first ``read`` then returns (so a run whose vehicle is already sending starts with data, not with a
        period of none), and return half a period after it. The run's periods then begin midway between the
        vehicle's frames, as far from both as they can be: begun right at a frame, the two 10 Hz grids would
        share their phase, and jitter would put two frames in one period (a second sender) and none in the
        next. False: none came."""
        end = time.monotonic() + timeout_s
        while (left := end - time.monotonic()) > 0:
            got = self.receive(min(left, self.period_s))
            if got.fresh:
                self._pending = got
                time.sleep(HALF_PERIOD * self.period_s)
                return True
        return False

    def read(self) -> SensorReading:
        got = self._pending if self._pending is not None else self.receive(self.rx_wait_s)
        self._pending = None
        if got.frame is not None:
            self._last = got.frame
        f = self._last
        driver = driver_input(got.side[DRIVER_MESSAGE]) if DRIVER_MESSAGE in got.side else None
        if f is None:
            return SensorReading(math.nan, math.nan, math.nan, lead_valid=False, fresh=False, fault=got.fault,
                                 driver=driver)
        return SensorReading(f.gap_m, f.ego_speed_mps, f.rel_speed_mps, lead_valid=f.lead_valid, fresh=got.fresh,
                             fault=got.fault, leader_speed_mps=f.ego_speed_mps + f.rel_speed_mps, driver=driver)

    def send(self, command: Command) -> None:
        self.transmit(accel_cmd_mps2=command.accel_mps2, controller_state=int(command.state))

    def summary(self) -> dict[str, Any]:
        """Receiver and sender counters, flat, for the run's JSON summary."""
        return self.endpoint_counters()


DEFAULT_INTERFACE = "socketcan"
HALF_PERIOD = 0.5
"""Where in the vehicle's frame period ``wait_for_first_frame`` starts the run: midway."""
CHANNEL_NAME = re.compile(r"^(v|vx|sl)?can\d+$|^[a-z][a-z0-9+.-]*://", re.IGNORECASE)
"""Names taken as CAN channels without --can-interface: can0, vcan0, vxcan1, slcan0, or a URL
(a network interface such as python-can-remote's ws://host:port/)."""


class CanPlugin(SourcePlugin):
    """``--source CHANNEL``: a CAN bus through python-can (``--source can`` is vcan0)."""

    name = "can"
    summary = ("a CAN bus through python-can: --source CHANNEL (can0, vcan0, slcan0, a URL such as "
               "ws://127.0.0.1:PORT/ for --can-interface remote; any name with --can-interface), the vehicle at "
               "the other end (cf-vehicle-sim); real time unless --fast")
    realtime_by_default = True
    borrowed_options = ("--driver-script",)  # with --with-vehicle-sim: the vehicle's driver, sent as CF_DRIVER

    def add_arguments(self, parser: Any) -> None:
        parser.add_argument("--can-interface", default=None, metavar="NAME",
                            help=f"python-can interface of the channel: {DEFAULT_INTERFACE} (Linux, the default), "
                                 "virtual (a bus inside this process, for tests and the one-process demo), remote "
                                 "(the bus of cf-bus-server, two processes without a kernel vcan: --source "
                                 "ws://127.0.0.1:PORT/), or any other python-can interface; giving it makes any "
                                 "--source name a CAN channel")
        parser.add_argument("--can-key", default=None, metavar="FILE",
                            help="authenticate the CAN frames (AUTOSAR SecOC: AES-128 CMAC and a freshness value, "
                                 "CAN FD) with the key in FILE (32 hex digits, readable by its owner only; make one "
                                 "with python -m interfaces.can.secoc FILE); the vehicle needs the same key "
                                 "(cf-vehicle-sim --can-key FILE). Unauthenticated frames are then ignored")
        parser.add_argument("--wait-for-vehicle", type=float, default=0.0, metavar="S",
                            help="before the first period, wait up to S seconds for the vehicle's first valid "
                                 "sensor frame and start the run with it, half a period later (midway between the "
                                 "vehicle's frames); none in that time: an error (default 0: start at once, falling "
                                 "back until frames come)")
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
        if not (math.isfinite(args.wait_for_vehicle) and args.wait_for_vehicle >= 0.0):
            raise SourceOpenError(f"--wait-for-vehicle: must be a number of seconds >= 0, got {args.wait_for_vehicle}")
        peers: dict[str, Any] = {}
        try:
            secoc = secoc_from_key_file(args.can_key)
        except KeyFileError as exc:
            raise SourceOpenError(f"--can-key: {exc}") from None
        if args.with_vehicle_sim:
            from interfaces.can.vehicle_sim import VehicleSim
            from interfaces.replay import driver_script_from_args

            driver = driver_script_from_args(args, context.dt_s)  # the vehicle's driver, over CF_DRIVER
            if driver is not None and secoc is not None:
                raise SourceOpenError("--driver-script: CF_DRIVER frames are plain; they are not sent beside --can-key")
            wheel = {} if driver is None else {"driver": driver, "wheel_set_speed_mps": args.set_speed}
            try:
                peers["vehicle_sim"] = VehicleSim(channel, interface, list(context.events()), None,
                                                  period_s=context.dt_s, secoc=secoc, **wheel)
            except Exception as exc:  # python-can raises OSError / CanError subclasses per backend
                raise SourceOpenError(f"--with-vehicle-sim: cannot start the vehicle simulator on {channel}: "
                                      f"{exc}") from None
        try:
            source = CanSource(channel, interface, period_s=context.dt_s, secoc=secoc)
        except Exception as exc:
            for peer in peers.values():
                peer.close()
            raise SourceOpenError(f"--source {channel}: {exc}") from None
        sim = peers.get("vehicle_sim")
        wait_s = args.wait_for_vehicle
        if wait_s > 0.0 and sim is None and not source.wait_for_first_frame(wait_s):
            source.close()
            raise SourceOpenError(f"--wait-for-vehicle {wait_s:g}: no valid sensor frame from the vehicle on {channel} "
                                  "in that time (is cf-vehicle-sim running on the same bus?)")
        yield Run(source, peers, stop=(lambda: sim.finished) if sim is not None else None)


PLUGIN = CanPlugin()
