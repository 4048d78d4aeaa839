"""Fault injection on a python-can bus, for tests of the CAN path.

:class:`FaultyBus` wraps the *sending* side's bus (the vehicle sim's, for sensor-frame
faults; the runtime's, with ``target_id=COMMAND_FRAME_ID``, for command faults or to
close the runtime's own bus) and mangles the frames of one id according to a list of
:class:`Fault` s. Faults are scheduled by *frame index*: the count of target frames
offered to ``send`` so far (0-based; one per period at 10 Hz, so frame = step), which
keeps every run deterministic, in real time or as fast as possible::

    from interfaces.can.faults import Fault, FaultyBus
    bus = FaultyBus(can.Bus(channel="ch", interface="virtual"), [
        Fault.drop(0.10, start=0, frames=200),      # 10 % of frames 0..199, seeded
        Fault.outage(start=300, frames=10),          # 1 s without sensor frames
        Fault.corrupt_crc(start=400),
        Fault.close_bus(at=900),
    ], seed=0)
    sim = VehicleSim(bus=bus, events=...)
    ...
    bus.injected                 # InjectedCounts: what was done, frame by frame
    bus.expected_rx_counts()     # what an RxChecker on the other side must count

Faults (each counted in :class:`InjectedCounts`; receiver's count in brackets):

===================  ==============================================================  ===============
``drop(p)``          each frame of the window lost with probability p (seeded)       [frames_lost]
``outage(n)``        n consecutive frames lost                                       [frames_lost]
``delay(by)``        frame held back, sent after the next ``by`` frames (by <= 2)    [late]
``duplicate``        frame sent twice                                                [repeated]
``corrupt_crc``      CRC byte flipped                                                [crc]
``freeze_counter``   frames carry the previous frame's counter (new data); after     [repeated]
                     the window the counter resumes where it stopped
``nan_payload``      the sender's values are NaN: every physical signal is sent as   [range]
                     the signal-not-available raw value, with a valid counter and CRC
``wrong_dlc(dlc)``   frame truncated to ``dlc`` bytes (default one byte short)       [dlc]
``unknown_id(id)``   an extra frame with an id the DBC does not know (the real one   [unknown_id]
                     is sent too)
``replay(age)``      an attacker's copy of the frame sent ``age`` frames earlier     [replayed, or
                     (captured, byte for byte), sent just before the real frame;      impossible_loss]
                     ``age`` 16 (or 32, ...) gives the counter expected next (the
                     real frame is then the one flagged), 4..14 mod 16 a counter
                     too far ahead
``counter_jump(by)`` the frame's counter is ``by`` ahead (a forged counter, a        [impossible_loss]
                     sender that reset), its values new; the next frame is normal
``piggyback(gap)``   an attacker's forged frame right after the real one: its copy    [two_senders]
                     with the counter one ahead and ``GAP_M`` = ``gap`` (200 m), CRC
                     recomputed (the attack that takes over while the sender still
                     transmits; the real frame is sent too)
``close_bus(at)``    the wrapped bus is shut down at that frame; every later send or  (stale; the
                     recv raises ``CanOperationError`` like a closed python-can bus   sender's errors)
===================  ==============================================================  ===============

A frame gets at most one fault: the first in the list whose window covers it (drop faults
draw their random number for every frame of their window, so adding other faults does not
change which frames a drop hits). :meth:`FaultyBus.expected_rx_counts` is exact when
faults are a few frames apart (adjacent faults interact: a frozen counter right after a
drop repeats the dropped frame's counter) and the run goes on a few frames past the
last fault (a loss shows only when a later frame arrives).
"""

from __future__ import annotations

import random
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import can

from interfaces.can.codec import COUNTER_SIGNAL, CRC_SIGNAL, SENSOR_FRAME_ID, CanCodec, default_codec

FAULT_KINDS = ("drop", "outage", "delay", "duplicate", "corrupt_crc", "freeze_counter", "nan_payload", "wrong_dlc",
               "unknown_id", "replay", "counter_jump", "piggyback", "close_bus")
UNKNOWN_ID_DEFAULT = 0x7FF
CRC_FLIP = 0x5A
"""XORed into the CRC byte: changes it, and a CRC never equals itself XOR a non-zero byte."""


def seconds_to_frames(seconds: float, period_s: float = 0.1) -> int:
    """Frames in ``seconds`` at one frame per period."""
    return int(round(seconds / period_s))


@dataclass(frozen=True)
class Fault:
    """One scheduled fault on frames ``start .. start + frames - 1`` of the target id."""

    kind: str
    start: int = 0
    """First target frame index affected."""
    frames: int | None = 1
    """Frames in the window (None: to the end of the run)."""
    probability: float = 1.0
    """Chance that a frame of the window is hit (``drop``)."""
    by: int = 1
    """``delay``: frames sent before the held one; ``replay``: how many frames earlier the copied
    frame was sent; ``counter_jump``: how far the counter jumps ahead."""
    dlc: int | None = None
    """``wrong_dlc``: the length sent (None: one byte short)."""
    arbitration_id: int = UNKNOWN_ID_DEFAULT
    """``unknown_id``: the id of the extra frame."""
    gap_m: float = 200.0
    """``piggyback``: the gap the forged frame claims."""

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault kind {self.kind!r}; one of {', '.join(FAULT_KINDS)}")
        if self.start < 0 or (self.frames is not None and self.frames < 1):
            raise ValueError(f"{self.kind}: start must be >= 0 and frames >= 1")
        if not 0.0 <= self.probability <= 1.0:
            raise ValueError(f"{self.kind}: probability must be in [0, 1]")
        if self.by < 1:
            raise ValueError("delay: by must be >= 1")
        if self.dlc is not None and not 0 <= self.dlc <= 8:
            raise ValueError("wrong_dlc: dlc must be in 0..8 (classic CAN)")
        if self.kind == "replay" and not (self.by % 16 == 0 or 4 <= self.by % 16 <= 14):
            raise ValueError("replay: age must be a multiple of 16 (the counter expected next) or 4..14 mod 16 "
                             "(a counter 3..13 ahead); the others pass for a loss or a late frame")

    def covers(self, index: int) -> bool:
        return index >= self.start and (self.frames is None or index < self.start + self.frames)

    # -- constructors ------------------------------------------------------------------------
    @classmethod
    def drop(cls, fraction: float, start: int = 0, frames: int | None = None) -> Fault:
        return cls("drop", start, frames, probability=fraction)

    @classmethod
    def outage(cls, start: int, frames: int) -> Fault:
        return cls("outage", start, frames)

    @classmethod
    def delay(cls, start: int, frames: int = 1, by: int = 1) -> Fault:
        return cls("delay", start, frames, by=by)

    @classmethod
    def duplicate(cls, start: int, frames: int = 1) -> Fault:
        return cls("duplicate", start, frames)

    @classmethod
    def corrupt_crc(cls, start: int, frames: int = 1) -> Fault:
        return cls("corrupt_crc", start, frames)

    @classmethod
    def freeze_counter(cls, start: int, frames: int) -> Fault:
        return cls("freeze_counter", start, frames)

    @classmethod
    def nan_payload(cls, start: int, frames: int = 1) -> Fault:
        return cls("nan_payload", start, frames)

    @classmethod
    def wrong_dlc(cls, start: int, frames: int = 1, dlc: int | None = None) -> Fault:
        return cls("wrong_dlc", start, frames, dlc=dlc)

    @classmethod
    def unknown_id(cls, start: int, frames: int = 1, arbitration_id: int = UNKNOWN_ID_DEFAULT) -> Fault:
        return cls("unknown_id", start, frames, arbitration_id=arbitration_id)

    @classmethod
    def replay(cls, start: int, frames: int = 1, age: int = 16) -> Fault:
        return cls("replay", start, frames, by=age)

    @classmethod
    def counter_jump(cls, start: int, frames: int = 1, by: int = 5) -> Fault:
        return cls("counter_jump", start, frames, by=by)

    @classmethod
    def piggyback(cls, start: int, frames: int | None = 1, gap_m: float = 200.0) -> Fault:
        return cls("piggyback", start, frames, gap_m=gap_m)

    @classmethod
    def close_bus(cls, at: int) -> Fault:
        return cls("close_bus", at, 1)


@dataclass
class InjectedCounts:
    """What a :class:`FaultyBus` did to the target frames (and how many it passed on)."""

    offered: int = 0
    """Target frames handed to ``send`` while the bus was open."""
    sent: int = 0
    """Target frames put on the bus (faulty ones included, duplicates once)."""
    dropped: int = 0
    """By ``drop`` and ``outage``."""
    outage: int = 0
    """Of ``dropped``, the ones of outages."""
    delayed: int = 0
    late: int = 0
    """Delayed frames that went out after a newer one."""
    held: int = 0
    """Delayed frames not sent yet (after a close: never)."""
    duplicated: int = 0
    corrupt_crc: int = 0
    frozen: int = 0
    nan_payload: int = 0
    wrong_dlc: int = 0
    unknown_id: int = 0
    replayed: int = 0
    """Copies of earlier frames sent (extra frames: the real one is sent too)."""
    replayed_ahead: int = 0
    """Of ``replayed``, the copies whose counter is 3 or more ahead (impossible losses)."""
    counter_jumps: int = 0
    piggybacked: int = 0
    """Forged frames sent right after the real one (counter one ahead)."""
    closed: int = 0
    """1 once a ``close_bus`` fault fired."""
    after_close: int = 0
    """Send and recv calls refused once closed (the closing send included)."""
    passthrough: int = 0
    """Frames of other ids sent unchanged."""

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass
class _Held:
    index: int
    release_at: int
    msg: can.Message


class FaultyBus(can.BusABC):
    """A python-can bus that injects :class:`Fault` s into the frames it sends with one id."""

    def __init__(self, bus: can.BusABC, faults: Sequence[Fault] = (), *, target_id: int = SENSOR_FRAME_ID,
                 seed: int = 0, codec: CanCodec | None = None, own_bus: bool = True, **kwargs: Any) -> None:
        self.inner = bus
        self.faults = list(faults)
        self.target_id = target_id
        self.codec = codec or default_codec()
        if target_id not in self.codec.frame_ids:
            raise ValueError(f"target id 0x{target_id:X} is not in {self.codec.path}")
        self._own_bus = own_bus
        self._rng = random.Random(seed)  # drop decisions only
        self._payload_rng = random.Random(seed + 1)  # unknown-id payloads: never shifts the drops
        self.injected = InjectedCounts()
        self._index = 0
        self._held: list[_Held] = []
        self._max_emitted = -1
        self._counter_offset = 0  # frames the counter stood still (freeze_counter)
        self._last_counter: int | None = None
        self._sent_data: dict[int, bytes] = {}  # target frames as sent, by index, for ``replay``
        self._replay_depth = max([f.by for f in self.faults if f.kind == "replay"], default=0) + 1
        self._bus_closed = False
        self.channel_info = f"faulty({getattr(bus, 'channel_info', bus)})"
        super().__init__(channel=getattr(bus, "channel", None), **kwargs)

    # -- python-can surface ----------------------------------------------------------------
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        self._check_open()
        return self.inner.recv(timeout), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_open()
        if msg.arbitration_id != self.target_id or msg.is_extended_id:
            self.injected.passthrough += 1
            self.inner.send(msg, timeout)
            return
        i = self._index
        self._index += 1
        if any(f.kind == "close_bus" and f.start == i for f in self.faults):
            self.injected.closed = 1
            self._close_inner()
            self._check_open()  # raises
        self.injected.offered += 1
        msg = self._copy(msg)
        if self._counter_offset:
            msg.data = bytearray(self._with_raw(msg.data, **{COUNTER_SIGNAL: self._counter(msg.data)
                                                             - self._counter_offset}))
        counter = self._counter(msg.data)
        previous_counter, self._last_counter = self._last_counter, counter
        fault = self._pick(i)
        kind = fault.kind if fault else None
        n = self.injected
        if kind in ("drop", "outage"):
            n.dropped += 1
            n.outage += kind == "outage"
        elif kind == "delay":
            n.delayed += 1
            self._held.append(_Held(i, i + fault.by, msg))
        elif kind == "freeze_counter":
            n.frozen += 1
            self._counter_offset += 1
            # a stuck sender repeats its own last counter
            self._last_counter = counter if previous_counter is None else previous_counter
            msg.data = bytearray(self._with_raw(msg.data, **{COUNTER_SIGNAL: self._last_counter}))
        elif kind == "nan_payload":
            n.nan_payload += 1
            sna = {s.name: s.sna for s in self.codec.message(self.target_id).signals}
            msg.data = bytearray(self._with_raw(msg.data, **sna))
        elif kind == "counter_jump":
            n.counter_jumps += 1
            msg.data = bytearray(self._with_raw(msg.data, **{COUNTER_SIGNAL: counter + fault.by}))
        elif kind == "replay" and i - fault.by in self._sent_data:
            n.replayed += 1
            n.replayed_ahead += fault.by % 16 != 0
            self.inner.send(can.Message(arbitration_id=self.target_id, is_extended_id=False,
                                        data=self._sent_data[i - fault.by]), timeout)
        elif kind == "corrupt_crc":
            n.corrupt_crc += 1
            msg.data[-1] ^= CRC_FLIP
        elif kind == "wrong_dlc":
            n.wrong_dlc += 1
            length = fault.dlc if fault.dlc is not None else len(msg.data) - 1
            msg.data = bytearray((bytes(msg.data) + bytes(8))[:length])
            msg.dlc = length
        self._sent_data[i] = bytes(msg.data)
        self._sent_data.pop(i - self._replay_depth, None)
        if kind not in ("drop", "outage", "delay"):
            self._emit(i, msg, timeout)
            if kind == "duplicate":
                n.duplicated += 1
                self.inner.send(self._copy(msg), timeout)
            elif kind == "piggyback":
                n.piggybacked += 1
                gap = self.codec.spec(self.target_id, "GAP_M")
                forged = self._with_raw(msg.data, **{COUNTER_SIGNAL: counter + 1,
                                                     "GAP_M": self.codec.to_raw(gap, fault.gap_m)})
                self.inner.send(can.Message(arbitration_id=self.target_id, is_extended_id=False, data=forged),
                                timeout)
            elif kind == "unknown_id":
                n.unknown_id += 1
                self.inner.send(can.Message(arbitration_id=fault.arbitration_id, is_extended_id=False,
                                            data=bytes(self._payload_rng.randrange(256) for _ in range(8))), timeout)
        for held in [h for h in self._held if h.release_at <= i]:
            self._held.remove(held)
            n.late += self._max_emitted > held.index
            self._emit(held.index, held.msg, timeout)
        n.held = len(self._held)

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._close_inner()  # frames still held are never sent (counted in ``held``)
        super().shutdown()

    # -- what the receiver must count --------------------------------------------------------
    def expected_rx_counts(self) -> dict[str, int]:
        """The :class:`interfaces.can.codec.RxCounts` fields an honest receiver must reach
        (frames of the target id only; see the module doc for when this is exact)."""
        n = self.injected
        lost = n.dropped + n.held
        rejected = n.corrupt_crc + n.wrong_dlc + n.frozen + n.nan_payload + n.late + n.counter_jumps
        return {
            "accepted": n.offered - lost - rejected,
            "crc": n.corrupt_crc,
            "dlc": n.wrong_dlc,
            "repeated": n.duplicated + n.frozen,
            "late": n.late,
            "range": n.nan_payload,
            "replayed": n.replayed - n.replayed_ahead,
            "impossible_loss": n.counter_jumps + n.replayed_ahead,
            # a forged frame: two senders without a key; with one, its MAC is wrong
            "two_senders": 0 if self.codec.message(self.target_id).secured else n.piggybacked,
            "auth": n.piggybacked if self.codec.message(self.target_id).secured else 0,
            "frames_lost": lost,
            "unknown_id": n.unknown_id,
        }

    # -- helpers -----------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._bus_closed:
            if self.injected.closed:
                self.injected.after_close += 1
            raise can.CanOperationError("Cannot operate on a closed bus (closed by fault injection)")

    def _close_inner(self) -> None:
        if not self._bus_closed:
            self._bus_closed = True
            if self._own_bus:
                self.inner.shutdown()

    def _pick(self, i: int) -> Fault | None:
        hit = None
        for f in self.faults:
            if not f.covers(i) or f.kind == "close_bus":
                continue
            # every drop fault draws for every frame of its window, hit or not (see module doc)
            chosen = self._rng.random() < f.probability if f.kind == "drop" else True
            if chosen and hit is None:
                hit = f
        return hit

    def _emit(self, index: int, msg: can.Message, timeout: float | None) -> None:
        self.inner.send(msg, timeout)
        self.injected.sent += 1
        self._max_emitted = max(self._max_emitted, index)

    def _counter(self, data: bytes | bytearray) -> int:
        return self.codec.decode_raw(self.target_id, data)[COUNTER_SIGNAL]

    def _with_raw(self, data: bytes | bytearray, **raw: int) -> bytes:
        values = self.codec.decode_raw(self.target_id, data)
        values.update(raw)
        values[COUNTER_SIGNAL] %= self.codec.message(self.target_id).counter_modulo
        values.pop(CRC_SIGNAL, None)
        return self.codec.encode_raw(self.target_id, values)

    @staticmethod
    def _copy(msg: can.Message) -> can.Message:
        return can.Message(timestamp=msg.timestamp, arbitration_id=msg.arbitration_id,
                           is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                           is_error_frame=msg.is_error_frame, dlc=msg.dlc, data=bytearray(msg.data),
                           is_fd=msg.is_fd, channel=msg.channel)


__all__ = ["FAULT_KINDS", "Fault", "FaultyBus", "InjectedCounts", "seconds_to_frames"]
