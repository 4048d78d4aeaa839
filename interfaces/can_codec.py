"""The car-following CAN messages: pack, unpack and check them (``car_following.dbc``).

The DBC file beside this module is the single description of the bus; cantools packs
and unpacks its signals. This module adds what a DBC cannot say: the CRC-8, the rolling
counter and the receiver's checks.

Frames (little-endian signals; details and comments in the DBC):

================  ======  ===  =====================================================
frame             id      dlc  signals (resolution, valid range)
================  ======  ===  =====================================================
``CF_SENSOR``     0x200   8    GAP_M (0.01 m, 0..250), EGO_SPEED_MPS (0.01 m/s, 0..70),
                               REL_SPEED_MPS (0.01 m/s, -50..50), LEAD_VALID, COUNTER, CRC
``CF_ACCEL_CMD``  0x180   4    ACCEL_CMD_MPS2 (0.001 m/s^2, -3.5..3.5),
                               CONTROLLER_STATE (0 ACTIVE, 1 FALLBACK, 2 OVERRIDE), COUNTER, CRC
================  ======  ===  =====================================================

**Values out of range.** The sender saturates a finite value into the signal's valid
range (a radar reports 250 m, not 300 m) and encodes a non-finite value as the
signal-not-available raw value (all ones unsigned, most negative signed), which lies
outside the valid range. The receiver rejects every frame whose decoded value is outside
the valid range (status ``range``): a NaN never comes out of :func:`decode_sensor`.

**CRC.** AUTOSAR CRC8H2F (polynomial 0x2F, initial value 0xFF, final XOR 0xFF, not
reflected; check value 0xDF for ``b"123456789"``), computed over the frame id as two
bytes (low, high), so a frame cannot pass for another id, then over every payload byte
before the CRC byte (the CRC is the last byte of each frame).

**Receiver checks** (:class:`RxChecker`, one per received message, fed every frame from
the bus and told when each period ends), in order: unknown id (counted, ignored), wrong
DLC, CRC, counter, range. The counter rules, with ``d = (counter - last) mod 16``:

* ``d == 0``: the same counter again, a duplicated frame or a frozen counter -> ``repeated``.
* ``1 <= d <= MAX_COUNTER_JUMP`` (13): accepted; ``d - 1`` frames are missing. Frames
  that arrived corrupt (CRC, DLC) in between are already counted as such, so
  ``frames_lost`` grows by ``d - 1`` minus those: every frame sent ends up in exactly one
  bucket (accepted, crc, dlc, repeated, late, range, or lost).
* ``d`` in 14, 15 (at most ``MAX_LATE_FRAMES`` = 2 behind): an old frame arriving after
  newer ones -> ``late`` (rejected; if it was counted lost, it is taken off ``frames_lost``).
* After more than ``MAX_COUNTER_JUMP`` periods without a trusted frame (a long outage),
  the counter cannot tell how many frames were lost (it wraps at 16): the next frame is
  accepted as a resynchronisation (``resyncs``) and no loss is inferred.

**Stale**: no accepted frame for ``STALE_PERIODS`` (3, the runtime's rule) consecutive
periods, or none yet.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import cantools

from runtime.contracts import ControllerState

DBC_PATH = Path(__file__).with_name("car_following.dbc")

SENSOR_MESSAGE = "CF_SENSOR"
COMMAND_MESSAGE = "CF_ACCEL_CMD"
SENSOR_FRAME_ID = 0x200
COMMAND_FRAME_ID = 0x180
COUNTER_SIGNAL = "COUNTER"
CRC_SIGNAL = "CRC"
COUNTER_MODULO = 16

STALE_PERIODS = 3
"""Periods without an accepted sensor frame after which the input is stale (runtime rule)."""
MAX_COUNTER_JUMP = 13
"""Largest counter step still read as 'frames lost' (up to 12 in a row); also the number
of periods without a trusted frame after which the counter is resynchronised."""
MAX_LATE_FRAMES = COUNTER_MODULO - 1 - MAX_COUNTER_JUMP
"""How far behind the newest frame an old frame may be to be recognised as late (2)."""

# Receiver statuses. The ones that reject a frame of the checked message map to the
# ``SensorReading.fault`` names below.
OK = "ok"
CRC = "crc"
DLC = "dlc"
REPEATED = "repeated"
LATE = "late"
RANGE = "range"
UNKNOWN_ID = "unknown_id"
IGNORED = "ignored"
FAULT_OF_STATUS: Mapping[str, str] = {CRC: "crc", DLC: "dlc", REPEATED: "counter", LATE: "counter", RANGE: "range"}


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


# --- decoded frames ------------------------------------------------------------------------
@dataclass(frozen=True)
class SensorFrame:
    """A decoded, checked ``CF_SENSOR`` frame (physical values, within the valid ranges)."""

    gap_m: float
    ego_speed_mps: float
    relative_speed_mps: float
    """Lead minus ego speed; positive: the gap opens."""
    lead_valid: bool
    counter: int


@dataclass(frozen=True)
class CommandFrame:
    """A decoded, checked ``CF_ACCEL_CMD`` frame."""

    accel_mps2: float
    state: ControllerState
    counter: int


class FrameError(ValueError):
    """A frame that fails a check; ``reason`` is one of ``dlc``, ``crc``, ``range``, ``unknown_id``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class _SignalSpec:
    name: str
    scale: float
    offset: float
    minimum: float
    maximum: float
    raw_min: int
    raw_max: int
    """Valid raw range, from the DBC's [min|max]."""
    sna: int
    """Signal-not-available raw value (outside the valid range)."""
    is_signed: bool


class CanCodec:
    """Packs and checks the frames of one DBC (default: ``car_following.dbc``)."""

    def __init__(self, dbc_path: str | Path = DBC_PATH) -> None:
        self.path = Path(dbc_path)
        self.db = cantools.database.load_file(str(self.path), database_format="dbc", strict=True)
        self.sensor = self.db.get_message_by_name(SENSOR_MESSAGE)
        self.command = self.db.get_message_by_name(COMMAND_MESSAGE)
        self._specs: dict[int, dict[str, _SignalSpec]] = {}
        for msg in self.db.messages:
            names = [s.name for s in msg.signals]
            if names[-1] != CRC_SIGNAL or COUNTER_SIGNAL not in names:
                raise ValueError(f"{self.path}: {msg.name} must end with a {CRC_SIGNAL} byte and have a "
                                 f"{COUNTER_SIGNAL}")
            crc = msg.get_signal_by_name(CRC_SIGNAL)
            if crc.start != 8 * (msg.length - 1) or crc.length != 8:
                raise ValueError(f"{self.path}: {msg.name}.{CRC_SIGNAL} must be the last byte")
            specs = {}
            for s in msg.signals:
                lo = round((s.minimum - s.offset) / s.scale)
                hi = round((s.maximum - s.offset) / s.scale)
                sna = -(1 << (s.length - 1)) if s.is_signed else (1 << s.length) - 1
                specs[s.name] = _SignalSpec(s.name, float(s.scale), float(s.offset), float(s.minimum),
                                            float(s.maximum), min(lo, hi), max(lo, hi), sna, s.is_signed)
            self._specs[msg.frame_id] = specs
        self.frame_ids = frozenset(self._specs)

    # -- generic ---------------------------------------------------------------------------
    def message(self, frame_id: int):
        return self.db.get_message_by_frame_id(frame_id)

    def length(self, frame_id: int) -> int:
        return int(self.message(frame_id).length)

    def spec(self, frame_id: int, signal: str) -> _SignalSpec:
        return self._specs[frame_id][signal]

    def to_raw(self, frame_id: int, signal: str, value: float) -> int:
        """Raw value of a physical one: saturated into the valid range; non-finite -> SNA."""
        spec = self._specs[frame_id][signal]
        value = float(value)
        if not math.isfinite(value):
            return spec.sna
        return min(max(round((value - spec.offset) / spec.scale), spec.raw_min), spec.raw_max)

    def encode_raw(self, frame_id: int, raw: Mapping[str, int]) -> bytes:
        """Pack raw signal values (every signal but CRC) and append the CRC byte."""
        msg = self.message(frame_id)
        values = {name: int(v) for name, v in raw.items()}
        values[CRC_SIGNAL] = 0
        data = bytearray(msg.encode(values, scaling=False, strict=False))
        data[-1] = frame_crc(frame_id, data[:-1])
        return bytes(data)

    def decode_raw(self, frame_id: int, data: bytes | bytearray) -> dict[str, int]:
        """Raw signal values of a frame after the DLC and CRC checks (raises FrameError)."""
        if frame_id not in self._specs:
            raise FrameError(UNKNOWN_ID, f"unknown frame id 0x{frame_id:X}")
        msg = self.message(frame_id)
        data = bytes(data)
        if len(data) != msg.length:
            raise FrameError(DLC, f"{msg.name}: {len(data)} data bytes, expected {msg.length}")
        crc = frame_crc(frame_id, data[:-1])
        if data[-1] != crc:
            raise FrameError(CRC, f"{msg.name}: CRC 0x{data[-1]:02X}, expected 0x{crc:02X}")
        return {k: int(v) for k, v in msg.decode(data, decode_choices=False, scaling=False).items()}

    def to_physical(self, frame_id: int, raw: Mapping[str, int]) -> dict[str, float]:
        """Physical values of raw ones; raises FrameError('range') outside a valid range."""
        out = {}
        for name, spec in self._specs[frame_id].items():
            if name in (CRC_SIGNAL, COUNTER_SIGNAL):
                continue
            r = raw[name]
            if not spec.raw_min <= r <= spec.raw_max:
                what = "not available" if r == spec.sna else f"{r * spec.scale + spec.offset:g}"
                raise FrameError(RANGE, f"{name} = {what}, valid {spec.minimum:g}..{spec.maximum:g}")
            out[name] = r * spec.scale + spec.offset
        return out

    # -- CF_SENSOR --------------------------------------------------------------------------
    def encode_sensor(self, gap_m: float, ego_speed_mps: float, relative_speed_mps: float,
                      lead_valid: bool = True, counter: int = 0) -> bytes:
        """A ``CF_SENSOR`` payload (saturating; NaN/inf -> SNA, which the receiver rejects)."""
        fid = SENSOR_FRAME_ID
        return self.encode_raw(fid, {
            "GAP_M": self.to_raw(fid, "GAP_M", gap_m),
            "EGO_SPEED_MPS": self.to_raw(fid, "EGO_SPEED_MPS", ego_speed_mps),
            "REL_SPEED_MPS": self.to_raw(fid, "REL_SPEED_MPS", relative_speed_mps),
            "LEAD_VALID": int(bool(lead_valid)),
            COUNTER_SIGNAL: counter % COUNTER_MODULO,
        })

    def decode_sensor(self, data: bytes | bytearray) -> SensorFrame:
        """A checked ``CF_SENSOR`` frame (raises FrameError: dlc, crc, range)."""
        return self.frame_from_raw(SENSOR_FRAME_ID, self.decode_raw(SENSOR_FRAME_ID, data))

    # -- CF_ACCEL_CMD -----------------------------------------------------------------------
    def encode_command(self, accel_mps2: float, state: ControllerState | int = ControllerState.ACTIVE,
                       counter: int = 0) -> bytes:
        """A ``CF_ACCEL_CMD`` payload (saturating into [-3.5, 3.5]; NaN/inf -> SNA)."""
        fid = COMMAND_FRAME_ID
        return self.encode_raw(fid, {
            "ACCEL_CMD_MPS2": self.to_raw(fid, "ACCEL_CMD_MPS2", accel_mps2),
            "CONTROLLER_STATE": int(state),
            COUNTER_SIGNAL: counter % COUNTER_MODULO,
        })

    def decode_command(self, data: bytes | bytearray) -> CommandFrame:
        """A checked ``CF_ACCEL_CMD`` frame (raises FrameError: dlc, crc, range)."""
        return self.frame_from_raw(COMMAND_FRAME_ID, self.decode_raw(COMMAND_FRAME_ID, data))

    def decode(self, frame_id: int, data: bytes | bytearray) -> SensorFrame | CommandFrame:
        """A checked frame of either message (raises FrameError: unknown_id, dlc, crc, range)."""
        return self.frame_from_raw(frame_id, self.decode_raw(frame_id, data))

    def frame_from_raw(self, frame_id: int, raw: Mapping[str, int]) -> SensorFrame | CommandFrame:
        """The typed frame of raw values that passed the DLC and CRC checks (raises FrameError('range'))."""
        phys = self.to_physical(frame_id, raw)
        if frame_id == SENSOR_FRAME_ID:
            return SensorFrame(phys["GAP_M"], phys["EGO_SPEED_MPS"], phys["REL_SPEED_MPS"], bool(raw["LEAD_VALID"]),
                               raw[COUNTER_SIGNAL])
        if frame_id == COMMAND_FRAME_ID:
            return CommandFrame(phys["ACCEL_CMD_MPS2"], ControllerState(raw["CONTROLLER_STATE"]), raw[COUNTER_SIGNAL])
        raise FrameError(UNKNOWN_ID, f"no typed frame for id 0x{frame_id:X}")

    def resolution(self, frame_id: int, signal: str) -> float:
        return self._specs[frame_id][signal].scale


@lru_cache(maxsize=1)
def default_codec() -> CanCodec:
    """The codec of the committed ``car_following.dbc`` (loaded once)."""
    return CanCodec()


def encode_sensor(gap_m: float, ego_speed_mps: float, relative_speed_mps: float, lead_valid: bool = True,
                  counter: int = 0) -> bytes:
    return default_codec().encode_sensor(gap_m, ego_speed_mps, relative_speed_mps, lead_valid, counter)


def decode_sensor(data: bytes | bytearray) -> SensorFrame:
    return default_codec().decode_sensor(data)


def encode_command(accel_mps2: float, state: ControllerState | int = ControllerState.ACTIVE, counter: int = 0) -> bytes:
    return default_codec().encode_command(accel_mps2, state, counter)


def decode_command(data: bytes | bytearray) -> CommandFrame:
    return default_codec().decode_command(data)


# --- receiver-side checks --------------------------------------------------------------------
@dataclass
class RxCounts:
    """What a receiver saw; each frame of the checked message sent is counted in exactly
    one of accepted, crc, dlc, repeated, late, range and frames_lost (see the module doc)."""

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
    stale_periods: int = 0
    """Periods that ended stale (after the first accepted frame)."""
    stale_events: int = 0
    """Entries into stale (after the first accepted frame)."""

    @property
    def rejected(self) -> int:
        return self.crc + self.dlc + self.repeated + self.late + self.range

    def as_dict(self) -> dict[str, int]:
        return asdict(self)


@dataclass(frozen=True)
class RxResult:
    """The verdict on one received frame."""

    status: str
    """``ok`` or why not: crc, dlc, repeated, late, range, unknown_id, ignored."""
    frame: SensorFrame | CommandFrame | None = None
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

    Feed every frame from the bus to :meth:`check`; call :meth:`end_period` once per
    control period (after the frames of that period). Counts in :attr:`counts`.
    """

    def __init__(self, frame_id: int = SENSOR_FRAME_ID, codec: CanCodec | None = None,
                 stale_periods: int = STALE_PERIODS) -> None:
        self.codec = codec or default_codec()
        if frame_id not in self.codec.frame_ids:
            raise ValueError(f"frame id 0x{frame_id:X} is not in {self.codec.path}")
        self.frame_id = frame_id
        self.stale_periods = stale_periods
        self.counts = RxCounts()
        self._period = 0
        self._last_counter: int | None = None
        self._last_trusted_period = 0
        self._integrity_rejects = 0  # corrupt frames of this id since the last trusted one
        self._missing: set[int] = set()  # counters counted lost that a late frame may still bring
        self._accepted_this_period = False
        self._periods_without_valid: int | None = None  # None: nothing accepted yet
        self.last_frame: SensorFrame | CommandFrame | None = None

    # -- per frame -------------------------------------------------------------------------
    def check(self, frame_id: int, data: bytes | bytearray, is_extended_id: bool = False,
              is_remote_frame: bool = False, is_error_frame: bool = False) -> RxResult:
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
        try:
            raw = self.codec.decode_raw(frame_id, data)
        except FrameError as exc:
            self._integrity_rejects += 1
            if exc.reason == DLC:
                c.dlc += 1
            else:
                c.crc += 1
            return RxResult(exc.reason, detail=str(exc))
        status, lost = self._check_counter(raw[COUNTER_SIGNAL])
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

    def _check_counter(self, counter: int) -> tuple[str, int]:
        c = self.counts
        since = self._period - self._last_trusted_period
        if self._last_counter is None or since > MAX_COUNTER_JUMP:
            if self._last_counter is not None:
                c.resyncs += 1
            self._trust(counter)
            return OK, 0
        d = (counter - self._last_counter) % COUNTER_MODULO
        if d == 0:
            c.repeated += 1
            self._last_trusted_period = self._period  # a frozen counter keeps arriving: no resync
            return REPEATED, 0
        if d <= MAX_COUNTER_JUMP:
            lost = max(0, d - 1 - self._integrity_rejects)
            if lost:
                c.counter_jumps += 1
            c.frames_lost += lost
            if lost == d - 1:  # unambiguous: these counters never arrived
                self._missing.update((self._last_counter + k) % COUNTER_MODULO for k in range(1, d))
            self._trust(counter)
            return OK, lost
        c.late += 1
        if counter in self._missing:  # it was counted lost; it did arrive, only late
            self._missing.discard(counter)
            c.frames_lost -= 1
        return LATE, 0

    def _trust(self, counter: int) -> None:
        self._last_counter = counter
        self._last_trusted_period = self._period
        self._integrity_rejects = 0
        # keep only the counters a late frame may still carry (at most MAX_LATE_FRAMES behind)
        self._missing = {m for m in self._missing if 0 < (counter - m) % COUNTER_MODULO <= MAX_LATE_FRAMES}

    # -- per period ------------------------------------------------------------------------
    def end_period(self) -> bool:
        """Close the current period; True when the input is now stale."""
        c = self.counts
        c.periods += 1
        if self._accepted_this_period:
            self._periods_without_valid = 0
        elif self._periods_without_valid is not None:
            self._periods_without_valid += 1
            if self._periods_without_valid >= self.stale_periods:
                c.stale_periods += 1
                if self._periods_without_valid == self.stale_periods:
                    c.stale_events += 1
        self._accepted_this_period = False
        self._period += 1
        return self.stale

    @property
    def stale(self) -> bool:
        """No accepted frame in the last ``stale_periods`` periods (or none yet)."""
        return self._periods_without_valid is None or self._periods_without_valid >= self.stale_periods

    @property
    def periods_without_valid(self) -> int | None:
        """Periods ended since the last accepted frame (None: none accepted yet)."""
        return self._periods_without_valid
