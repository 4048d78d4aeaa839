"""One node on the car-following CAN bus: the part the runtime's source and the vehicle
simulator share (python-can's ``BusABC`` pattern: the receive loop and the checks exist
once, here; a subclass says which message it receives and which it sends).

* **Bus**: opened by name (``open_bus``: any python-can interface, one-line error that
  says how to fix it) or handed in (``bus=``, e.g. a fault injector); shut down by
  :meth:`CanEndpoint.close` unless ``own_bus=False``. ``close`` is idempotent and the
  endpoint is a context manager.
* **Send** (:meth:`CanEndpoint.transmit`): the frame packed from the DBC with this node's
  own rolling counter and the CRC. The counter advances even when the send fails (the
  receiver then sees the frame as lost). A failed send is counted, never raised.
* **Receive** (:meth:`CanEndpoint.receive`, once per period): the template method. It
  drains the frames waiting on the bus without blocking (after an optional bounded wait
  for the first) and checks each with :class:`interfaces.can.codec.RxChecker` against the
  period's deadline. The drain is bounded per period **in time** (``rx_budget_s`` of this
  thread's CPU time, a tenth of the period by default; and three times that in wall time)
  and in frames (``max_frames``). A drain that spends its budget or its frames with frames
  still waiting gives its period the fault ``rx_overload`` (a drain cut short by wall time
  alone, preempted, does not); the frames left are read, aged, in later periods. A flood
  of any size therefore costs each period at most its budget and leads to fallback, never
  to stale data used as fresh.

**Fresh means recent, by this node's own clock.** The grid of deadlines and the arrival of
every frame are on this node's monotonic clock (``time.monotonic``). python-can's
``Message.timestamp`` (the kernel's for socketcan, the sending bus's for ``virtual``,
``cf-bus-server``'s for ``remote``; the ``time.time()`` clock) only says how long a frame
waited before it reached this process: it counts as received that much before its arrival
here, never after, and a stamp more than ``FUTURE_TOLERANCE_S`` in the future is the fault
``future`` (``interfaces.can.codec``). A frame received more than one period before its
period's deadline is ``aged`` and never used as fresh. The deadline is this node's own
estimate of its grid: the grid starts when the endpoint is made; a read within one period
after the last deadline plus one period is on the grid (that deadline); an earlier read (a
loop run as fast as possible) or a later one (a loop that missed a whole period, counted in
``late_reads``) starts the grid anew at the read. So a reader that pauses for less than two
periods between a frame's arrival and its read still finds it fresh.

**A bus that fails** (any exception of ``recv`` or ``send``) is the fault ``bus`` for the
period, never an exception. A bus the endpoint opened by name is shut down and reopened by a
:class:`Reconnector` thread with backoff (``RECONNECT_FIRST_S`` doubling to
``RECONNECT_MAX_S``); receives meanwhile return ``bus`` at once. Shutting a bus down never
raises (``shutdown_quietly``: the error is kept for the summary, and the bus is marked shut
so python-can's ``BusABC.__del__`` stays quiet).

**Authentication**: with ``secoc=`` the endpoint sends and receives its messages' secured
forms only (``interfaces.can.secoc``).

The period's verdict, in order: ``bus`` (receiving failed), ``rx_overload``, an intrusion
(``replayed``, ``impossible_loss``, ``two_senders``: someone else sends this message, so
nothing of the period is trusted), else fresh when a frame was accepted, else the reason of the newest
rejected frame (``crc``, ``dlc``, ``counter``, ``range``, ``stale_age``, ``future_stamp``,
``auth``, ``freshness``), else nothing arrived.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can

from interfaces.can.codec import INTRUSION_FAULTS, CanCodec, RxChecker, RxCounts, default_codec
from interfaces.can.secoc import SecOC

DEFAULT_PERIOD_S = 0.1
RX_BUDGET_FRACTION = 0.1
"""Share of the period one receive may spend draining: 10 ms at 10 Hz (a clean period takes ~0.1 ms)."""
WALL_BUDGET_FACTOR = 3.0
"""The drain also stops after this many budgets of wall time (the thread preempted, or another
thread holding the GIL): the rest waits for the next period, without an overload fault."""
MAX_FRAMES_PER_PERIOD = 4096
"""Frames one receive checks at most: above a 1 Mbit/s bus's ~2,000 frames per 100 ms."""
SEND_TIMEOUT_S = 0.01
OVERLOAD_FAULT = "rx_overload"
BUS_FAULT = "bus"
BUS_ERRORS = (Exception,)
"""What a bus may raise: python-can's CanOperationError on a closed bus, OSError on a downed
interface, and whatever else a backend raises (python-can-remote's WebsocketClosed when its
server goes away): any of them is a bus fault, never the end of the run."""
RECONNECT_FIRST_S = 0.1
"""First wait before reopening a bus that failed (one 10 Hz period)."""
RECONNECT_MAX_S = 2.0
"""The wait doubles after each failed attempt, up to this: a server that comes back is found
within two seconds, and a dead one costs one attempt every two seconds."""


def describe_bus_error(exc: BaseException) -> str:
    """One line for an exception of a bus."""
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def shutdown_quietly(bus: can.BusABC) -> str | None:
    """Shut ``bus`` down; the error, if that failed (the bus is then marked shut down anyway, so
    python-can's ``BusABC.__del__`` does not try again and print a traceback at exit)."""
    try:
        bus.shutdown()
        return None
    except Exception as exc:
        with contextlib.suppress(Exception):
            can.BusABC.shutdown(bus)
        return describe_bus_error(exc)


class Reconnector:
    """Reopens a failed bus in a background thread, waiting ``RECONNECT_FIRST_S`` and doubling
    the wait after each failure up to ``RECONNECT_MAX_S``; the loop never waits for it (opening
    a remote bus can take seconds). :meth:`take` hands the new bus over once."""

    def __init__(self, open_bus_fn: Callable[[], can.BusABC], first_s: float = RECONNECT_FIRST_S,
                 max_s: float = RECONNECT_MAX_S) -> None:
        self._open = open_bus_fn
        self._first_s, self._max_s = first_s, max_s
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._bus: can.BusABC | None = None
        self.attempts = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name="can-reconnect", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        wait_s = self._first_s
        while not self._stop.wait(wait_s):
            self.attempts += 1
            try:
                bus = self._open()
            except Exception as exc:
                self.last_error = describe_bus_error(exc)
                wait_s = min(2.0 * wait_s, self._max_s)
                continue
            with self._lock:
                if self._stop.is_set():
                    shutdown_quietly(bus)
                else:
                    self._bus = bus
            return

    def take(self) -> can.BusABC | None:
        """The reopened bus (once), or None while it is not open yet."""
        with self._lock:
            bus, self._bus = self._bus, None
            return bus

    def stop(self) -> None:
        with self._lock:
            self._stop.set()
            bus, self._bus = self._bus, None
        if bus is not None:
            shutdown_quietly(bus)


class BusUnavailableError(OSError):
    """The CAN channel cannot be opened; the message says how to fix it."""


def bus_hint(channel: str, interface: str) -> str:
    """How to make ``channel`` of ``interface`` available."""
    if interface == "socketcan":
        return (f"create it with: sudo ip link add dev {channel} type vcan && sudo ip link set up {channel}, "
                f"or use --can-interface virtual (one process) or remote (two processes, no vcan)")
    if interface == "remote":
        return ("start the bus server first: cf-bus-server --port PORT, "
                "then use --channel / --source ws://127.0.0.1:PORT/")
    return "check --can-interface and the channel name"


def open_bus(channel: str, interface: str = "socketcan", **bus_kwargs: object) -> can.BusABC:
    """A python-can bus, or BusUnavailableError naming the channel and how to make it available."""
    try:
        return can.Bus(channel=channel, interface=interface, **bus_kwargs)
    except (OSError, can.CanError, ValueError, ImportError, AssertionError) as exc:
        raise BusUnavailableError(f"CAN channel {channel!r} (interface {interface!r}) cannot be opened ({exc}); "
                                  f"{bus_hint(channel, interface)}") from exc


@dataclass(frozen=True)
class Received:
    """What one period's receive brought."""

    frame: Any
    """The newest accepted frame of the period (None: none)."""
    fault: str | None
    """Why the period cannot be trusted (see the module doc); None: it can."""
    side: dict[str, Any] = field(default_factory=dict)
    """The newest accepted frame of each side message this period, by message name (absent: none)."""

    @property
    def fresh(self) -> bool:
        return self.frame is not None and self.fault is None


class CanEndpoint:
    """A node of the bus that receives ``rx_message`` and sends ``tx_message`` once per period."""

    rx_message: str
    tx_message: str
    side_messages: tuple[str, ...] = ()
    """Other messages this node receives beside ``rx_message``, each checked by its own receiver
    (counter, CRC, age) and returned in ``Received.side``; their faults never make a period's
    ``rx_message`` untrusted. Plain frames only: with ``secoc`` they are not received (an
    unauthenticated frame cannot be trusted beside authenticated ones)."""

    def __init__(
        self,
        channel: str = "vcan0",
        interface: str = "socketcan",
        period_s: float = DEFAULT_PERIOD_S,
        *,
        bus: can.BusABC | None = None,
        own_bus: bool = True,
        codec: CanCodec | None = None,
        rx_budget_s: float | None = None,
        max_frames: int = MAX_FRAMES_PER_PERIOD,
        max_age_s: float | None = None,
        send_timeout_s: float = SEND_TIMEOUT_S,
        secoc: SecOC | None = None,
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], float] = time.time,
        timer: Callable[[], float] = time.thread_time,
        **bus_kwargs: object,
    ) -> None:
        """``clock`` is this node's own monotonic clock (``time.monotonic``): the period grid and
        the arrival of every frame; ``wall_clock`` (``time.time``) is the clock of python-can's
        ``Message.timestamp``, only used to say how old a frame's bus stamp is; ``timer``
        measures the receive budget: this thread's CPU time (``time.thread_time``), so a drain
        that the scheduler or another thread holding the GIL interrupts is not taken for a
        flood; all injectable for tests. ``secoc``: authenticate both directions
        (``interfaces.can.secoc``): send and receive the messages' secured forms only."""
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        if max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        self.channel = channel
        self.interface = interface
        self.period_s = period_s
        self.codec = codec or default_codec()
        self.rx_budget_s = RX_BUDGET_FRACTION * period_s if rx_budget_s is None else rx_budget_s
        self.max_frames = max_frames
        self.send_timeout_s = send_timeout_s
        self._clock = clock
        self._wall_clock = wall_clock
        self._timer = timer
        self.secoc = secoc
        rx_name, tx_name = self.rx_message, self.tx_message
        if secoc is not None:
            rx_name, tx_name = self.codec.secured_form(rx_name), self.codec.secured_form(tx_name)
            if interface == "socketcan":
                bus_kwargs.setdefault("fd", True)  # secured frames are CAN FD
        self.checker = RxChecker(rx_name, self.codec, period_s=period_s, max_age_s=max_age_s, secoc=secoc)
        self._side_names = {} if secoc is not None else {self.codec.message(name).frame_id: name
                                                         for name in self.side_messages}
        self.side_checkers: dict[int, RxChecker] = {
            frame_id: RxChecker(name, self.codec, period_s=period_s, max_age_s=max_age_s)
            for frame_id, name in self._side_names.items()}
        self._side_tx_counters: dict[str, int] = {}
        self._tx = self.codec.message(tx_name)
        self._tx_dbmsg = self.codec.db.get_message_by_frame_id(self._tx.frame_id)
        self._tx_counter = 0
        self._deadline_s = clock()  # the grid starts at construction, as if a period ended then
        self.frames_sent = 0
        self.tx_errors = 0
        self.rx_errors = 0
        """Periods in which receiving failed (bus closed or down)."""
        self.overloaded_periods = 0
        """Periods whose drain hit its time or frame bound."""
        self.late_reads = 0
        """Receives more than one period after their deadline (the caller missed a period)."""
        self.max_accepted_age_s = 0.0
        """Oldest frame accepted as fresh, against its period's deadline."""
        self.last_accepted_rx_s: float | None = None
        """Receive time of the newest frame accepted as fresh (on ``clock``)."""
        self.bus = bus if bus is not None else open_bus(channel, interface, **bus_kwargs)
        self._own_bus = own_bus
        self._closed = False
        # a bus this endpoint opened by name is reopened when it fails; a bus handed in is not
        self._reopen: Callable[[], can.BusABC] | None = (
            (lambda: open_bus(channel, interface, **bus_kwargs)) if bus is None and own_bus else None)
        self._reconnector: Reconnector | None = None
        self.bus_error: str | None = None
        """The last error of the bus (None: none), for the summary."""
        self.bus_down_periods = 0
        """Periods spent waiting for a failed bus to be reopened."""
        self.reconnects = 0
        self.close_error: str | None = None
        """Why shutting the bus down at the end failed (None: it did not)."""

    # -- receive: the template method -------------------------------------------------------
    def _period_deadline(self, now_s: float) -> float:
        late_by = now_s - (self._deadline_s + self.period_s)
        if 0.0 <= late_by < self.period_s:
            self._deadline_s += self.period_s
        else:
            self.late_reads += late_by >= self.period_s
            self._deadline_s = now_s
        return self._deadline_s

    def _bus_failed(self, exc: BaseException) -> None:
        """Note a bus error; a bus this endpoint opened is dropped and reopened in the background."""
        self.bus_error = describe_bus_error(exc)
        if self._reopen is not None and self._reconnector is None and not self._closed:
            shutdown_quietly(self.bus)
            self._reconnector = Reconnector(self._reopen)

    def _bus_ready(self) -> bool:
        """False while a failed bus is being reopened; adopts the new bus once it is open."""
        if self._reconnector is None:
            return True
        bus = self._reconnector.take()
        if bus is None:
            return False
        self.bus, self._reconnector = bus, None
        self.reconnects += 1
        return True

    def receive(self, wait_s: float = 0.0) -> Received:
        """Drain and check this period's frames (see the module doc); never raises."""
        checker = self.checker
        deadline = self._period_deadline(self._clock())
        for c in (checker, *self.side_checkers.values()):
            c.begin_period(deadline)
        side: dict[str, Any] = {}
        if not self._bus_ready():
            self.rx_errors += 1
            self.bus_down_periods += 1
            self._end_periods()
            return Received(None, BUS_FAULT)
        accepted = accepted_time = None
        fault: str | None = None
        intrusion: str | None = None
        overloaded = stop = False
        try:
            msg = self.bus.recv(timeout=wait_s) if wait_s > 0 else self.bus.recv(timeout=0.0)
            cpu_end = self._timer() + self.rx_budget_s
            wall_end = time.perf_counter() + WALL_BUDGET_FACTOR * self.rx_budget_s
            n = 0
            while msg is not None:
                arrival = self._clock()
                stamp_age = self._wall_clock() - msg.timestamp if msg.timestamp else None
                # as old as the bus stamp says, never younger than its arrival here (a stamp
                # can only age a frame; one from the future is a fault)
                rx_time = arrival - max(0.0, stamp_age or 0.0)
                by = self.side_checkers.get(msg.arbitration_id, checker)
                res = by.check(msg.arbitration_id, msg.data, msg.is_extended_id, msg.is_remote_frame,
                               msg.is_error_frame, rx_time_s=rx_time, stamp_age_s=stamp_age)
                if by is not checker:
                    if res.ok:
                        side[self._side_names[msg.arbitration_id]] = res.frame
                elif res.ok:
                    accepted, accepted_time, fault = res.frame, rx_time, None
                elif res.fault in INTRUSION_FAULTS:
                    intrusion = res.fault
                elif res.fault is not None:
                    fault = res.fault
                n += 1
                if stop:
                    break
                msg = self.bus.recv(timeout=0.0)
                if msg is not None:
                    # out of budget with frames still waiting: this one is checked (no frame goes
                    # uncounted), the rest wait for the next period, where they may be aged
                    overloaded = n >= self.max_frames or self._timer() >= cpu_end
                    stop = overloaded or time.perf_counter() >= wall_end
        except BUS_ERRORS as exc:
            self.rx_errors += 1
            fault = BUS_FAULT
            self._bus_failed(exc)
        self._end_periods()
        if fault != BUS_FAULT:
            if overloaded:
                self.overloaded_periods += 1
                fault = OVERLOAD_FAULT
            elif intrusion is not None:
                fault = intrusion
            elif accepted is not None:
                fault = None
                self.max_accepted_age_s = max(self.max_accepted_age_s, deadline - accepted_time)
                self.last_accepted_rx_s = accepted_time
        return Received(accepted, fault, side)

    def _end_periods(self) -> None:
        for c in (self.checker, *self.side_checkers.values()):
            c.end_period()

    # -- send ------------------------------------------------------------------------------
    def transmit(self, **fields: Any) -> bool:
        """Send one ``tx_message`` frame with this node's next counter; False when the send failed."""
        data = self.codec.encode(self._tx.name, self._tx_counter, **fields)
        if self.secoc is not None:
            data = self.secoc.protect(self._tx_dbmsg, data)
        self._tx_counter = (self._tx_counter + 1) % self._tx.counter_modulo
        return self._send(self._tx.frame_id, data)

    def transmit_side(self, message: str, data_for_counter: Callable[[int], bytes]) -> bool:
        """Send one plain frame of another ``message`` (its payload from ``data_for_counter(counter)``)
        with that message's own rolling counter; False when the send failed."""
        counter = self._side_tx_counters.get(message, 0)
        self._side_tx_counters[message] = (counter + 1) % self.codec.message(message).counter_modulo
        return self._send(self.codec.message(message).frame_id, data_for_counter(counter))

    def _send(self, frame_id: int, data: bytes) -> bool:
        msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, is_fd=len(data) > 8)
        if not self._bus_ready():
            self.tx_errors += 1
            return False
        try:
            self.bus.send(msg, timeout=self.send_timeout_s)
        except BUS_ERRORS as exc:
            self.tx_errors += 1
            self._bus_failed(exc)
            return False
        self.frames_sent += 1
        return True

    # -- lifetime and counters ------------------------------------------------------------------
    @property
    def counts(self) -> RxCounts:
        return self.checker.counts

    def endpoint_counters(self) -> dict[str, Any]:
        """The receiver's and sender's counters, flat (``rx_*``, ``tx_*``)."""
        out: dict[str, Any] = {f"rx_{k}": v for k, v in self.counts.as_dict().items()}
        for frame_id, c in self.side_checkers.items():
            out[f"rx_{self._side_names[frame_id].lower()}"] = {k: v for k, v in c.counts.as_dict().items() if v}
        out.update(rx_errors=self.rx_errors, rx_overloaded_periods=self.overloaded_periods,
                   rx_late_reads=self.late_reads, rx_max_accepted_age_ms=round(self.max_accepted_age_s * 1e3, 3),
                   tx_frames=self.frames_sent, tx_errors=self.tx_errors, bus_error=self.bus_error,
                   bus_down_periods=self.bus_down_periods, bus_reconnects=self.reconnects,
                   bus_close_error=self.close_error)
        return out

    def close(self) -> None:
        """Shut the bus down (when this endpoint owns it); safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._reconnector is not None:
            self._reconnector.stop()
        elif self._own_bus:
            self.close_error = shutdown_quietly(self.bus)

    def __enter__(self) -> CanEndpoint:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
