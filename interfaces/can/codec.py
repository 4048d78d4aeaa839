"""The car-following CAN messages: pack, unpack and check them (``car_following.dbc``).

The DBC file beside this module is the single description of the bus: every frame id,
signal name, scale and valid range used anywhere in the project is read from it here
(``python -m interfaces.can.codec`` prints them as the table in ``docs/can.md``). The
decoded frame types are generated from it too: a ``CF_SENSOR`` frame has one field per
signal, named after it (``GAP_M`` -> ``gap_m``), plus ``counter``. This module adds what a
DBC cannot say: the CRC-8, the rolling counter and the receiver's checks, the way
opendbc's ``CANPacker`` / ``CANParser`` fill and check counters and checksums.

**Values out of range.** The sender saturates a finite value into the signal's valid
range (a radar reports 250 m, not 300 m) and encodes a non-finite value as the
signal-not-available raw value (all ones unsigned, most negative signed), which lies
outside the valid range. The receiver rejects every frame whose decoded value is outside
the valid range (status ``range``): a NaN never comes out of :meth:`CanCodec.decode`.

**CRC.** AUTOSAR CRC8H2F (polynomial 0x2F, initial value 0xFF, final XOR 0xFF, not
reflected; check value 0xDF for ``b"123456789"``), computed over the frame id as two
bytes (low, high), so a frame cannot pass for another id, then over every payload byte
before the CRC byte (the CRC is the last byte of each frame, or of a secured frame's
authentic PDU). Bit-identical to cantools' AUTOSAR E2E profile-2 CRC (a test says so); the
table below stays because that one runs through ``crccheck`` byte by byte in Python, about
15 times slower, and a flood's receive budget checks one CRC per frame.

**Receiver checks** (:class:`RxChecker`, one per received message, fed every frame from
the bus with its receive time, and told when each period begins and ends), in order:

1. unknown id (counted, ignored); frames of the other message (ignored);
2. **future**: a bus stamp more than ``FUTURE_TOLERANCE_S`` ahead of the receiver's clock;
3. **age**: a frame received more than ``max_age_s`` (one period) before the period's
   deadline is ``aged``: it is never used as fresh, whatever it carries (a frame that sat
   in a queue behind a flood);
4. wrong DLC, CRC; for a secured message (``*_SECURED``, ``interfaces.can.secoc``) the MAC
   (``auth``) and the freshness value (``freshness``: not newer than the last one taken;
   ``future``; ``aged`` by the sender's authenticated send time);
5. **two senders**: one sender sends one frame per period, so a frame whose counter is
   ahead of a frame already taken in this period (accepted or repeated), or one behind it
   whose counter was never missed (a counter seen again after a frame ahead of it), is
   ``two_senders``, and the whole period is a fault. The piggyback attack (a copy of each
   real frame with the counter one ahead) shows this way in its first period. A sender
   catching up after a stall looks the same and is refused too; the frames refused count
   towards the loss allowance, so its next frame is no impossible loss;
6. the rolling counter, with ``d = (counter - last) mod 16``:

   * ``d == 0``: the same counter again, a duplicated frame or a frozen counter ->
     ``repeated``; but a *different* frame with the counter just accepted, in the same
     period, is a second sender -> ``replayed``. This is how a replay shows: a captured
     frame sent again just before the real one, with the counter the receiver expects
     next, is accepted, and the real frame then arrives with the same counter.
   * ``1 <= d <= MAX_COUNTER_JUMP`` (13): ``d - 1`` frames are missing, which must be
     possible: at one frame per period, no more frames can be missing than periods (or
     periods of receive time) have passed since the last trusted frame. A jump beyond
     that (a replayed or forged frame from further ahead, a sender that reset its
     counter) -> ``impossible_loss``, rejected. Otherwise accepted; frames that arrived
     corrupt, aged or impossible in between are already counted as such, so
     ``frames_lost`` grows by ``d - 1`` minus those: every frame sent ends up in exactly
     one bucket (accepted, crc, dlc, repeated, late, range, aged, impossible_loss, replayed,
     or lost).
   * ``d`` in 14, 15 (at most ``MAX_LATE_FRAMES`` = 2 behind): an old frame arriving after
     newer ones -> ``late`` (rejected; if it was counted lost, it is taken off ``frames_lost``).
   * After more than ``MAX_COUNTER_JUMP`` periods without a trusted frame (a long outage),
     the counter cannot tell how many frames were lost (it wraps at 16): the next frame is
     accepted as a resynchronisation (``resyncs``) and no loss is inferred.
7. range.

What the checks cannot do without a key: a forged frame that carries a valid counter, a
valid CRC and new values, sent in place of the real one, cannot be told apart from it. The
counter and CRC guard against faults, not against an attacker on the bus; the checks above
only catch the attacks that leave a trace (two frames in one period or for one counter, a
jump the clock rules out). Authenticated frames (``--can-key``) close that gap. A copy of an
earlier frame is not recognised by its bytes: frames repeat legitimately (a command
saturated at 3 m/s^2, a car standing still, with the counter where it was 16 frames before).

Staleness over several periods (no fresh frame for ``runtime.safety.supervisor.STALE_PERIODS``)
is the supervisor's rule, applied to the readings; the receiver only says whether a
period brought a fresh frame.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, make_dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

import cantools

from interfaces.can.secoc import (
    AUTHENTICATOR_SIGNAL,
    FRESHNESS_PER_S,
    FRESHNESS_SIGNAL,
    SECURED_SUFFIX,
    SecOC,
    secoc_specifics,
)

DBC_PATH = Path(__file__).with_name("car_following.dbc")

SENSOR_MESSAGE = "CF_SENSOR"
"""Vehicle -> controller: the radar and ego-speed measurement."""
COMMAND_MESSAGE = "CF_ACCEL_CMD"
"""Controller -> vehicle: the acceleration command."""
COUNTER_SIGNAL = "COUNTER"
CRC_SIGNAL = "CRC"

MAX_LATE_FRAMES = 2
"""How far behind the newest frame an old frame may be to be recognised as late."""
FUTURE_TOLERANCE_S = 0.01
"""How far a frame's bus timestamp may lie ahead of the receiver's own clock before the frame
is a fault (``future``). Stamp and receiver read the same machine's ``time.time()`` (the kernel
for socketcan, the sending bus for ``virtual``, the bus server for ``remote``), so an honest
stamp is never ahead; a tenth of a 10 Hz period covers a coarse clock (Windows: 15.6 ms ticks
are rounded down, not up)."""

# Receiver statuses. The ones that reject a frame of the checked message map to the
# ``SensorReading.fault`` names below.
OK = "ok"
CRC = "crc"
DLC = "dlc"
REPEATED = "repeated"
LATE = "late"
RANGE = "range"
AGED = "aged"
REPLAYED = "replayed"
IMPOSSIBLE_LOSS = "impossible_loss"
TWO_SENDERS = "two_senders"
FUTURE = "future"
AUTH = "auth"
FRESHNESS = "freshness"
UNKNOWN_ID = "unknown_id"
IGNORED = "ignored"
FAULT_OF_STATUS: Mapping[str, str] = {
    CRC: "crc", DLC: "dlc", REPEATED: "counter", LATE: "counter", RANGE: "range", AGED: "stale_age",
    REPLAYED: "replayed", IMPOSSIBLE_LOSS: "impossible_loss", TWO_SENDERS: "two_senders", FUTURE: "future_stamp",
    AUTH: "auth", FRESHNESS: "freshness",
}
INTRUSION_FAULTS = frozenset({FAULT_OF_STATUS[REPLAYED], FAULT_OF_STATUS[IMPOSSIBLE_LOSS],
                              FAULT_OF_STATUS[TWO_SENDERS]})
"""Faults that mark the whole period, even when a valid frame came too: someone else is
sending this message, so no frame of the period can be trusted."""


# --- CRC-8 ---------------------------------------------------------------------------------
CRC8H2F_POLY = 0x2F
CRC8H2F_INIT = 0xFF
CRC8H2F_XOROUT = 0xFF
CRC8H2F_CHECK = 0xDF
"""CRC8H2F of b"123456789" (AUTOSAR SWS CRC Library)."""


def _crc8_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8H2F_TABLE = _crc8_table(CRC8H2F_POLY)


def crc8_h2f(data: bytes | bytearray | memoryview) -> int:
    """AUTOSAR CRC8H2F of ``data`` (poly 0x2F, init 0xFF, xorout 0xFF, no reflection)."""
    crc = CRC8H2F_INIT
    table = _CRC8H2F_TABLE
    for byte in bytes(data):
        crc = table[crc ^ byte]
    return crc ^ CRC8H2F_XOROUT


def frame_crc(frame_id: int, payload: bytes | bytearray) -> int:
    """The CRC byte of a frame: CRC8H2F over the id (low, high byte) and ``payload``
    (every byte of the frame before the CRC byte)."""
    return crc8_h2f(bytes((frame_id & 0xFF, (frame_id >> 8) & 0xFF)) + bytes(payload))


# --- the DBC, read once ----------------------------------------------------------------------
class FrameError(ValueError):
    """A frame that fails a check; ``reason`` is one of ``dlc``, ``crc``, ``range``, ``unknown_id``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class SignalSpec:
    """One signal of the DBC, as the codec uses it."""

    name: str
    """The DBC's name (``GAP_M``)."""
    field: str
    """The decoded frame's field (``gap_m``)."""
    kind: type
    """bool (one unsigned bit), int (an enumeration, ``VAL_``) or float (scaled)."""
    scale: float
    offset: float
    minimum: float
    maximum: float
    unit: str
    raw_min: int
    raw_max: int
    """Valid raw range, from the DBC's [min|max]."""
    sna: int
    """Signal-not-available raw value (outside the valid range)."""
    choices: Mapping[int, str]
    comment: str


@dataclass(frozen=True)
class MessageSpec:
    """One message of the DBC: its id, length, payload signals and generated frame type."""

    name: str
    frame_id: int
    length: int
    senders: tuple[str, ...]
    signals: tuple[SignalSpec, ...]
    """Every signal but COUNTER and CRC, in DBC order."""
    counter_modulo: int
    frame_type: type
    """The frozen dataclass of a decoded frame: one field per signal, then ``counter``."""
    comment: str
    by_name: Mapping[str, SignalSpec] = field(repr=False)
    pdu_length: int = 0
    """Bytes of the authentic PDU: the signals, COUNTER and CRC (the whole frame unless secured)."""
    plain: str = ""
    """The plain message a secured one carries (``CF_SENSOR`` for ``CF_SENSOR_SECURED``); its own name if plain."""
    secured: bool = False
    """A SecOC secured frame: the plain frame's PDU, then FRESHNESS and AUTHENTICATOR (``interfaces.can.secoc``)."""


def _field_name(signal: str) -> str:
    return signal.lower()


def _class_name(message: str) -> str:
    return "".join(part.title() for part in message.split("_")) + "Frame"


def _signal_spec(s: Any) -> SignalSpec:
    lo = round((s.minimum - s.offset) / s.scale)
    hi = round((s.maximum - s.offset) / s.scale)
    sna = -(1 << (s.length - 1)) if s.is_signed else (1 << s.length) - 1
    choices = {int(k): str(v) for k, v in (s.choices or {}).items()}
    kind = bool if (s.length == 1 and not s.is_signed) else int if choices else float
    return SignalSpec(s.name, _field_name(s.name), kind, float(s.scale), float(s.offset), float(s.minimum),
                      float(s.maximum), s.unit or "", min(lo, hi), max(lo, hi), sna, choices, s.comment or "")


def _layout(msg: Any, leave_out: tuple[str, ...]) -> list[tuple]:
    """Where and how each signal of ``msg`` sits in the frame (all but ``leave_out``)."""
    return [(s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset, s.minimum, s.maximum)
            for s in msg.signals if s.name not in leave_out]


class CanCodec:
    """Packs and checks the frames of one DBC (default: ``car_following.dbc``)."""

    def __init__(self, dbc_path: str | Path = DBC_PATH) -> None:
        self.path = Path(dbc_path)
        self.db = cantools.database.load_file(str(self.path), database_format="dbc", strict=True)
        self.messages: dict[str, MessageSpec] = {}
        self._by_id: dict[int, MessageSpec] = {}
        # plain messages first: a secured one shares its plain message's signals and frame type
        for msg in sorted(self.db.messages, key=lambda m: m.name.endswith(SECURED_SUFFIX)):
            spec = self._message_spec(msg)
            self.messages[msg.name] = spec
            self._by_id[spec.frame_id] = spec
        self.frame_ids = frozenset(self._by_id)

    def _message_spec(self, msg: Any) -> MessageSpec:
        names = [s.name for s in msg.signals]
        secured = msg.name.endswith(SECURED_SUFFIX)
        trailer = (FRESHNESS_SIGNAL, AUTHENTICATOR_SIGNAL) if secured else ()
        if names[len(names) - len(trailer):] != list(trailer) or COUNTER_SIGNAL not in names or \
                names[len(names) - len(trailer) - 1] != CRC_SIGNAL:
            raise ValueError(f"{self.path}: {msg.name} must have a {COUNTER_SIGNAL} and end with a {CRC_SIGNAL} "
                             f"byte{' then ' + ' and '.join(trailer) if trailer else ''}")
        crc = msg.get_signal_by_name(CRC_SIGNAL)
        pdu_length = crc.start // 8 + 1
        if crc.start % 8 or crc.length != 8 or (not secured and pdu_length != msg.length):
            raise ValueError(f"{self.path}: {msg.name}.{CRC_SIGNAL} must be the last byte of the "
                             f"{'authentic PDU' if secured else 'frame'}")
        signals = tuple(_signal_spec(s) for s in msg.signals if s.name not in (COUNTER_SIGNAL, CRC_SIGNAL, *trailer))
        plain = msg.name[:-len(SECURED_SUFFIX)] if secured else msg.name
        if secured:
            base = self.messages.get(plain)
            fresh, auth = (msg.get_signal_by_name(n) for n in trailer)
            # SecOC's trailer, as cantools packs it: big-endian, right after the PDU, to the end
            if base is None or _layout(msg, trailer) != _layout(self.db.get_message_by_name(plain), ()) or \
                    fresh.byte_order != "big_endian" or auth.byte_order != "big_endian" or \
                    fresh.start != 8 * pdu_length + 7 or 8 * pdu_length + fresh.length + auth.length != 8 * msg.length:
                raise ValueError(f"{self.path}: {msg.name} must be {plain}'s bytes, then {FRESHNESS_SIGNAL} and "
                                 f"{AUTHENTICATOR_SIGNAL} (big-endian) to the end of the frame")
            msg.autosar = secoc_specifics(pdu_length, int(msg.frame_id), fresh.length, auth.length)
            frame_type, signals = base.frame_type, base.signals  # the plain message's names, choices, comments
        else:
            frame_type = make_dataclass(
                _class_name(msg.name), [(s.field, s.kind) for s in signals] + [("counter", int)], frozen=True,
                namespace={"__doc__": f"A decoded, checked {msg.name} frame (fields from {self.path.name}): "
                                      f"{msg.comment or ''}",
                           "__module__": __name__})
        return MessageSpec(msg.name, int(msg.frame_id), int(msg.length), tuple(msg.senders), signals,
                           1 << msg.get_signal_by_name(COUNTER_SIGNAL).length, frame_type, msg.comment or "",
                           {s.name: s for s in signals}, pdu_length, plain, secured)

    # -- lookup ------------------------------------------------------------------------------
    def message(self, key: str | int) -> MessageSpec:
        """A message by name or frame id."""
        return self.messages[key] if isinstance(key, str) else self._by_id[key]

    def frame_id(self, message: str) -> int:
        return self.messages[message].frame_id

    def secured_form(self, message: str) -> str:
        """The name of ``message``'s SecOC secured form (KeyError: the DBC has none)."""
        name = message + SECURED_SUFFIX
        if name not in self.messages:
            raise KeyError(f"{self.path} has no {name}")
        return name

    def spec(self, message: str | int, signal: str) -> SignalSpec:
        """A payload signal by its DBC name."""
        return self.message(message).by_name[signal]

    # -- raw values ----------------------------------------------------------------------------
    @staticmethod
    def to_raw(spec: SignalSpec, value: Any) -> int:
        """Raw value of a physical one: saturated into the valid range; non-finite -> SNA;
        an enumeration passes unchanged (the receiver rejects an invalid one)."""
        if spec.kind is bool:
            return int(bool(value))
        if spec.kind is int:
            return int(value)
        value = float(value)
        if not math.isfinite(value):
            return spec.sna
        return min(max(round((value - spec.offset) / spec.scale), spec.raw_min), spec.raw_max)

    def encode_raw(self, frame_id: int, raw: Mapping[str, int]) -> bytes:
        """Pack raw signal values (every signal but CRC) and append the CRC byte."""
        msg = self.db.get_message_by_frame_id(frame_id)
        values = {name: int(v) for name, v in raw.items()}
        values[CRC_SIGNAL] = 0
        if self._by_id[frame_id].secured:
            values.setdefault(FRESHNESS_SIGNAL, 0)  # filled by interfaces.can.secoc
            values.setdefault(AUTHENTICATOR_SIGNAL, 0)
        data = bytearray(msg.encode(values, scaling=False, strict=False))
        end = self._by_id[frame_id].pdu_length - 1
        data[end] = frame_crc(frame_id, data[:end])
        return bytes(data)

    def decode_raw(self, frame_id: int, data: bytes | bytearray) -> dict[str, int]:
        """Raw signal values of a frame after the DLC and CRC checks (raises FrameError)."""
        spec = self._by_id.get(frame_id)
        if spec is None:
            raise FrameError(UNKNOWN_ID, f"unknown frame id 0x{frame_id:X}")
        data = bytes(data)
        if len(data) != spec.length:
            raise FrameError(DLC, f"{spec.name}: {len(data)} data bytes, expected {spec.length}")
        end = spec.pdu_length - 1
        crc = frame_crc(frame_id, data[:end])
        if data[end] != crc:
            raise FrameError(CRC, f"{spec.name}: CRC 0x{data[end]:02X}, expected 0x{crc:02X}")
        msg = self.db.get_message_by_frame_id(frame_id)
        return {k: int(v) for k, v in msg.decode(data, decode_choices=False, scaling=False).items()}

    # -- frames ------------------------------------------------------------------------------
    def encode(self, message: str | int, counter: int = 0, **fields: Any) -> bytes:
        """A frame of ``message`` from its physical values, one keyword per signal
        (``codec.encode("CF_SENSOR", 3, gap_m=31.5, ...)``); counter mod the counter's range,
        CRC filled in. Saturating; NaN/inf -> SNA, which the receiver rejects."""
        spec = self.message(message)
        missing = [s.field for s in spec.signals if s.field not in fields]
        unknown = sorted(set(fields) - {s.field for s in spec.signals})
        if missing or unknown:
            raise TypeError(f"{spec.name}: missing {missing}, unknown {unknown}")
        raw = {s.name: self.to_raw(s, fields[s.field]) for s in spec.signals}
        raw[COUNTER_SIGNAL] = int(counter) % spec.counter_modulo
        return self.encode_raw(spec.frame_id, raw)

    def frame_from_raw(self, frame_id: int, raw: Mapping[str, int]) -> Any:
        """The typed frame of raw values that passed the DLC and CRC checks (raises FrameError('range'))."""
        spec = self._by_id[frame_id]
        values: dict[str, Any] = {}
        for s in spec.signals:
            r = raw[s.name]
            if not s.raw_min <= r <= s.raw_max:
                what = "not available" if r == s.sna else f"{r * s.scale + s.offset:g}"
                raise FrameError(RANGE, f"{s.name} = {what}, valid {s.minimum:g}..{s.maximum:g}")
            values[s.field] = s.kind(r) if s.kind is not float else r * s.scale + s.offset
        return spec.frame_type(counter=raw[COUNTER_SIGNAL], **values)

    def decode(self, frame_id: int, data: bytes | bytearray) -> Any:
        """A checked frame of any message of the DBC (raises FrameError: unknown_id, dlc, crc, range)."""
        return self.frame_from_raw(frame_id, self.decode_raw(frame_id, data))

    # -- documentation ---------------------------------------------------------------------------
    def markdown_table(self) -> str:
        """The frames as the markdown table of ``docs/can.md`` (kept equal by a test)."""
        lines = ["| frame | id | DLC | sender | signal | resolution | valid range | unit |",
                 "|---|---|---|---|---|---|---|---|"]
        for spec in sorted(self.messages.values(), key=lambda m: m.frame_id, reverse=True):
            first = f"`{spec.name}` | 0x{spec.frame_id:03X} | {spec.length} | {', '.join(spec.senders)}"
            for s in spec.signals:
                rng = ", ".join(f"{k} {v}" for k, v in sorted(s.choices.items())) if s.choices else \
                    f"{s.minimum:g} .. {s.maximum:g}"
                lines.append(f"| {first} | `{s.name}` | {s.scale:g} | {rng} | {s.unit} |")
                first = " |  |  | "
            bits = self.db.get_message_by_frame_id(spec.frame_id).get_signal_by_name(COUNTER_SIGNAL).length
            lines.append(f"| {first} | `{COUNTER_SIGNAL}` | 1 | 0 .. {spec.counter_modulo - 1} ({bits} bit) | |")
            where = f"byte {spec.pdu_length - 1}" if spec.secured else "last byte"
            lines.append(f"|  |  |  |  | `{CRC_SIGNAL}` | 1 | CRC8H2F, {where} | |")
            if spec.secured:
                msg = self.db.get_message_by_frame_id(spec.frame_id)
                fresh, auth = (msg.get_signal_by_name(n) for n in (FRESHNESS_SIGNAL, AUTHENTICATOR_SIGNAL))
                lines.append(f"|  |  |  |  | `{FRESHNESS_SIGNAL}` | 1 | low {fresh.length} bits of the freshness "
                             f"value | us |")
                lines.append(f"|  |  |  |  | `{AUTHENTICATOR_SIGNAL}` | 1 | leading {auth.length} bits of the "
                             f"AES-128 CMAC | |")
        return "\n".join(lines)


@lru_cache(maxsize=1)
def default_codec() -> CanCodec:
    """The codec of the committed ``car_following.dbc`` (loaded once)."""
    return CanCodec()


SENSOR_FRAME_ID = default_codec().frame_id(SENSOR_MESSAGE)
COMMAND_FRAME_ID = default_codec().frame_id(COMMAND_MESSAGE)
COUNTER_MODULO = default_codec().message(SENSOR_MESSAGE).counter_modulo
MAX_COUNTER_JUMP = COUNTER_MODULO - 1 - MAX_LATE_FRAMES
"""Largest counter step still read as 'frames lost' (up to 12 in a row); also the number
of periods without a trusted frame after which the counter is resynchronised (13)."""
SensorFrame = default_codec().message(SENSOR_MESSAGE).frame_type
CommandFrame = default_codec().message(COMMAND_MESSAGE).frame_type


# --- receiver-side checks --------------------------------------------------------------------
@dataclass
class RxCounts:
    """What a receiver saw; each frame of the checked message sent is counted in exactly
    one of accepted, crc, dlc, repeated, late, range, aged, impossible_loss, future_stamp and
    frames_lost (see the module doc); frames someone else sent are counted as replayed or
    two_senders."""

    frames: int = 0
    """Frames received, any id."""
    accepted: int = 0
    crc: int = 0
    dlc: int = 0
    repeated: int = 0
    """Same counter again: duplicated frames, frozen counter."""
    late: int = 0
    """Old frames arriving after newer ones (delayed, reordered)."""
    range: int = 0
    """Decoded value outside the valid range (SNA / NaN sent, corrupt sender)."""
    aged: int = 0
    """Received more than one period before the deadline of the period that read them."""
    replayed: int = 0
    """A second, different frame for one counter in one period."""
    impossible_loss: int = 0
    """Counter jumps claiming more lost frames than the elapsed time allows."""
    two_senders: int = 0
    """A frame ahead of one already taken in the same period: one sender sends one frame per
    period, a second sender (or a sender catching up after a stall, which is no fresher) two."""
    future_stamp: int = 0
    """Bus timestamp (or authenticated freshness value) ahead of the receiver's clock by more
    than ``FUTURE_TOLERANCE_S``."""
    auth: int = 0
    """Secured frames whose MAC is wrong: forged, or corrupted past the CRC (with a key only)."""
    freshness: int = 0
    """Authentic secured frames whose freshness value is not newer than the last one taken: a
    replay of a genuine frame, a duplicate (with a key only)."""
    frames_lost: int = 0
    """Frames that never arrived, from the counter."""
    counter_jumps: int = 0
    """Gaps in the counter with frames lost (each gap once)."""
    resyncs: int = 0
    """Counter resynchronisations after long outages (loss unknown)."""
    unknown_id: int = 0
    """Frames whose id the DBC does not know (ignored)."""
    ignored: int = 0
    """Frames of other DBC messages, remote and error frames (ignored)."""
    periods: int = 0

    @property
    def rejected(self) -> int:
        return (self.crc + self.dlc + self.repeated + self.late + self.range + self.aged + self.replayed
                + self.impossible_loss + self.two_senders + self.future_stamp + self.auth + self.freshness)

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True)
class RxResult:
    """The verdict on one received frame."""

    status: str
    """``ok`` or why not: aged, crc, dlc, replayed, repeated, impossible_loss, late, range,
    unknown_id, ignored."""
    frame: Any = None
    lost: int = 0
    """Frames found missing before this one (counter jump)."""
    detail: str = ""

    @property
    def ok(self) -> bool:
        return self.status == OK

    @property
    def fault(self) -> str | None:
        """The ``SensorReading.fault`` name of a rejection, None otherwise."""
        return FAULT_OF_STATUS.get(self.status)


class RxChecker:
    """Receiver-side checks of one message (default ``CF_SENSOR``) over a stream of frames.

    Each control period: :meth:`begin_period` with the period's deadline (optional: without
    it no frame is aged), :meth:`check` for every frame from the bus with its receive time,
    then :meth:`end_period`. ``period_s`` is the sender's period, for the age limit (one
    period, unless ``max_age_s`` says otherwise) and the time allowance of a counter jump.
    Counts in :attr:`counts`.
    """

    def __init__(self, message: str | int = SENSOR_MESSAGE, codec: CanCodec | None = None, *,
                 period_s: float | None = None, max_age_s: float | None = None, secoc: SecOC | None = None) -> None:
        self.codec = codec or default_codec()
        try:
            spec = self.codec.message(message)
        except KeyError:
            what = message if isinstance(message, str) else f"frame id 0x{message:X}"
            raise ValueError(f"{what} is not in {self.codec.path}") from None
        if spec.secured and secoc is None:
            raise ValueError(f"{spec.name} is a secured message: checking it needs the key (secoc=)")
        self.secoc = secoc if spec.secured else None
        self._dbmsg = self.codec.db.get_message_by_frame_id(spec.frame_id)
        self._last_freshness: int | None = None
        self.frame_id = spec.frame_id
        self.modulo = spec.counter_modulo
        self.period_s = period_s
        self.max_age_s = max_age_s if max_age_s is not None else period_s
        self.counts = RxCounts()
        self._period = 0
        self._deadline_s: float | None = None
        self._last_counter: int | None = None
        self._last_trusted_period = 0
        self._last_trusted_time_s: float | None = None
        self._last_bytes = b""
        self._ahead = 0  # frames refused as two senders' since the last trusted one
        self._between = 0  # frames of this id since the last trusted one that the sender did send (crc, dlc, aged, ...)
        self._missing: set[int] = set()  # counters counted lost that a late frame may still bring
        self._accepted_this_period = False
        self._period_counter: int | None = None  # counter of this period's frame in sequence (accepted or repeated)
        self._periods_without_valid: int | None = None  # None: nothing accepted yet
        self.last_frame: Any = None

    # -- per period ------------------------------------------------------------------------
    def begin_period(self, deadline_s: float | None) -> None:
        """The deadline of the period whose frames come next (None: no age check)."""
        self._deadline_s = deadline_s

    def end_period(self) -> None:
        """Close the current period."""
        self.counts.periods += 1
        if self._accepted_this_period:
            self._periods_without_valid = 0
        elif self._periods_without_valid is not None:
            self._periods_without_valid += 1
        self._accepted_this_period = False
        self._period_counter = None
        self._period += 1

    @property
    def periods_without_valid(self) -> int | None:
        """Periods ended since the last accepted frame (None: none accepted yet)."""
        return self._periods_without_valid

    # -- per frame -------------------------------------------------------------------------
    def check(self, frame_id: int, data: bytes | bytearray, is_extended_id: bool = False,
              is_remote_frame: bool = False, is_error_frame: bool = False,
              rx_time_s: float | None = None, stamp_age_s: float | None = None) -> RxResult:
        """The verdict on one frame received at ``rx_time_s`` (on the clock of the deadlines;
        None: unknown). ``stamp_age_s``: how old the frame's bus timestamp is by the receiver's
        own clock (None: no stamp); a stamp more than ``FUTURE_TOLERANCE_S`` in the future is
        the fault ``future``."""
        c = self.counts
        c.frames += 1
        if is_error_frame or is_remote_frame:
            c.ignored += 1
            return RxResult(IGNORED, detail="error or remote frame")
        if is_extended_id or frame_id not in self.codec.frame_ids:
            c.unknown_id += 1
            return RxResult(UNKNOWN_ID, detail=f"id 0x{frame_id:X}")
        if frame_id != self.frame_id:
            c.ignored += 1
            return RxResult(IGNORED, detail=f"id 0x{frame_id:X} is not checked here")
        if stamp_age_s is not None and stamp_age_s < -FUTURE_TOLERANCE_S:
            c.future_stamp += 1
            self._between += 1
            return RxResult(FUTURE, detail=f"stamped {-stamp_age_s:.3f} s ahead of the receiver's clock")
        if (rx_time_s is not None and self._deadline_s is not None and self.max_age_s is not None
                and self._deadline_s - rx_time_s > self.max_age_s):
            c.aged += 1
            self._between += 1
            return RxResult(AGED, detail=f"received {self._deadline_s - rx_time_s:.3f} s before the deadline")
        try:
            raw = self.codec.decode_raw(frame_id, data)
        except FrameError as exc:
            self._between += 1
            if exc.reason == DLC:
                c.dlc += 1
            else:
                c.crc += 1
            return RxResult(exc.reason, detail=str(exc))
        if self.secoc is not None:
            refused = self._check_authentic(bytes(data), raw[FRESHNESS_SIGNAL], rx_time_s, stamp_age_s)
            if refused is not None:
                return refused
        status, lost = self._check_counter(raw[COUNTER_SIGNAL], bytes(data)[:self.codec.message(frame_id).pdu_length],
                                           rx_time_s)
        if status != OK:
            return RxResult(status, lost=lost)
        try:
            frame = self.codec.frame_from_raw(frame_id, raw)
        except FrameError as exc:
            c.range += 1
            return RxResult(RANGE, lost=lost, detail=str(exc))
        c.accepted += 1
        self._accepted_this_period = True
        self.last_frame = frame
        return RxResult(OK, frame, lost)

    def _check_authentic(self, data: bytes, truncated: int, rx_time_s: float | None,
                         stamp_age_s: float | None) -> RxResult | None:
        """SecOC: the MAC, then the freshness value (newer than the last taken, not in the
        future, and as old as it says for the age rule); None when the frame passes."""
        c = self.counts
        now_s = self.secoc.wall_clock()
        fv = self.secoc.verify(self._dbmsg, data, truncated, now_s)
        if fv is None:
            c.auth += 1
            return RxResult(AUTH, detail="the MAC does not match")
        sent_age_s = now_s - fv / FRESHNESS_PER_S
        if sent_age_s < -FUTURE_TOLERANCE_S:
            c.future_stamp += 1
            self._between += 1
            return RxResult(FUTURE, detail=f"freshness value {-sent_age_s:.3f} s ahead of the receiver's clock")
        if self._last_freshness is not None and fv <= self._last_freshness:
            c.freshness += 1
            return RxResult(FRESHNESS, detail="freshness value not newer than the last one taken")
        self._last_freshness = fv
        if rx_time_s is not None and self._deadline_s is not None and self.max_age_s is not None:
            sent_s = rx_time_s - max(0.0, sent_age_s - max(0.0, stamp_age_s or 0.0))
            if self._deadline_s - sent_s > self.max_age_s:
                c.aged += 1
                self._between += 1
                return RxResult(AGED, detail=f"sent {self._deadline_s - sent_s:.3f} s before the deadline")
        return None

    def _possible_loss(self, rx_time_s: float | None) -> int:
        """Frames the sender can have sent since the last trusted one, less one: the periods
        passed (plus the frames refused as two senders', which a sender catching up after a
        stall did send), or the periods of receive time passed, whichever is more."""
        periods = self._period - self._last_trusted_period + self._ahead
        if rx_time_s is not None and self._last_trusted_time_s is not None and self.period_s:
            periods = max(periods, round((rx_time_s - self._last_trusted_time_s) / self.period_s))
        return periods

    def _check_counter(self, counter: int, key: bytes, rx_time_s: float | None) -> tuple[str, int]:
        c = self.counts
        if self._period_counter is not None and 1 <= (counter - self._period_counter) % self.modulo <= MAX_COUNTER_JUMP:
            c.two_senders += 1  # one sender, one frame per period: a frame ahead of this period's is someone else's
            self._between += 1
            self._ahead += 1
            return TWO_SENDERS, 0
        since = self._period - self._last_trusted_period
        if self._last_counter is None or since > MAX_COUNTER_JUMP:
            if self._last_counter is not None:
                c.resyncs += 1
            self._trust(counter, key, rx_time_s)
            return OK, 0
        d = (counter - self._last_counter) % self.modulo
        if d == 0:
            if since == 0 and key != self._last_bytes:
                c.replayed += 1  # two different frames for one counter in one period: a second sender
                return REPLAYED, 0
            c.repeated += 1
            self._last_trusted_period = self._period  # a frozen counter keeps arriving: no resync
            self._period_counter = counter
            return REPEATED, 0
        if d <= MAX_COUNTER_JUMP:
            if d - 1 > self._possible_loss(rx_time_s):
                c.impossible_loss += 1
                self._between += 1
                return IMPOSSIBLE_LOSS, 0
            lost = max(0, d - 1 - self._between)
            if lost:
                c.counter_jumps += 1
            c.frames_lost += lost
            if lost == d - 1:  # unambiguous: these counters never arrived
                self._missing.update((self._last_counter + k) % self.modulo for k in range(1, d))
            self._trust(counter, key, rx_time_s)
            return OK, lost
        if counter not in self._missing and self._period_counter is not None:
            # behind a frame of this period and never missed: its counter was taken already
            # (a frame ran ahead of the real one): a counter seen again after a frame ahead of it
            c.two_senders += 1
            return TWO_SENDERS, 0
        c.late += 1
        if counter in self._missing:  # it was counted lost; it did arrive, only late
            self._missing.discard(counter)
            c.frames_lost -= 1
        return LATE, 0

    def _trust(self, counter: int, key: bytes, rx_time_s: float | None) -> None:
        self._last_counter = counter
        self._period_counter = counter
        self._last_trusted_period = self._period
        self._last_trusted_time_s = rx_time_s
        self._last_bytes = key
        self._between = 0
        self._ahead = 0
        # keep only the counters a late frame may still carry (at most MAX_LATE_FRAMES behind)
        self._missing = {m for m in self._missing if 0 < (counter - m) % self.modulo <= MAX_LATE_FRAMES}


def main() -> None:
    """Print the frames of the DBC as the markdown table of docs/can.md."""
    print(default_codec().markdown_table())


if __name__ == "__main__":
    main()
