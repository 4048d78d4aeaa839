"""The PIL link: how frames travel over the board's UART, and the PIL's own frames.

Every frame, in both directions, is ``SYNC, id (2 bytes, little-endian), DLC, DLC data
bytes``, the CAN frame's id, length and payload behind a sync byte (the UART is a byte
stream; QEMU's TCP socket to it is reliable, so the DBC's own CRC is the only check). The
DBC's frames (CF_SENSOR in, CF_ACCEL_CMD out) travel with their DBC ids and bytes; the
PIL's frames below use ids the DBC does not use, in the range of diagnostic frames.

Host to firmware:

* ``CF_SENSOR`` (the DBC's bytes): one control period; the firmware checks the frame, steps
  the controller once and answers;
* ``PIL_CONTROL`` (DLC 3): ``op, option, value``: ``OP_RESET`` (a new drive; answered by
  ``PIL_ACK``), ``OP_SET_OPTION`` (``cf_controller_set_option``; ``PIL_ACK``),
  ``OP_NO_FRAME`` (a period in which no sensor frame arrived: answered as a period).

Firmware to host, each period: ``CF_ACCEL_CMD`` (the DBC's bytes), then ``PIL_DECISION``
(the command's float32 bits, mode, reason, the reading's fault, flags), then ``PIL_COST``
(SysTick ticks of ``cf_controller_step``, the deepest stack of any step so far). At boot:
``PIL_HELLO`` (the ticks of two calibration loops) and ``PIL_HELLO2`` (the ticks of an empty
measurement, the stack's size). On a CPU exception: ``PIL_EXCEPTION`` (its number), then the
core halts.

``frames_header`` writes all of it, with the DBC's signal layout, as the firmware's
``cf_frames.h``: the firmware repeats no number of the DBC or of this module.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from interfaces.can.codec import (
    COMMAND_MESSAGE,
    CRC8H2F_INIT,
    CRC8H2F_POLY,
    CRC8H2F_XOROUT,
    SENSOR_MESSAGE,
    CanCodec,
    default_codec,
)

SYNC = 0xA5
MAX_DLC = 8
PIL_CONTROL_ID = 0x7E0
PIL_ACK_ID = 0x7E8
PIL_DECISION_ID = 0x7F0
PIL_COST_ID = 0x7F1
PIL_HELLO_ID = 0x7F2
PIL_HELLO2_ID = 0x7F3
PIL_EXCEPTION_ID = 0x7FF
OP_RESET = 1
OP_SET_OPTION = 2
OP_NO_FRAME = 3
CALIBRATION_SHORT = 1000
CALIBRATION_LONG = 11000
"""Iterations of the firmware's two calibration loops (2 n + 1 instructions each): their
difference in ticks over 2 x 10,000 instructions is the ticks per instruction."""

FLAG_FRESH = 1
FLAG_POLICY_RAN = 2

_DECISION = struct.Struct("<fBBBB")
_COST = struct.Struct("<II")


class LinkError(OSError):
    """The byte stream does not hold a frame where one must be."""


def encode_frame(frame_id: int, data: bytes) -> bytes:
    if len(data) > MAX_DLC:
        raise ValueError(f"frame 0x{frame_id:X}: {len(data)} data bytes, at most {MAX_DLC}")
    return bytes((SYNC, frame_id & 0xFF, frame_id >> 8, len(data))) + bytes(data)


class FrameReader:
    """Frames out of a byte stream fed in pieces (``feed``), as the firmware frames them."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> None:
        self._buf += data

    def next(self) -> tuple[int, bytes] | None:
        """The next whole frame (id, data), or None until more bytes come. Bytes before a sync byte are skipped."""
        buf = self._buf
        while buf and buf[0] != SYNC:
            del buf[0]
        if len(buf) < 4:
            return None
        dlc = buf[3]
        if dlc > MAX_DLC:
            raise LinkError(f"a frame with DLC {dlc} (at most {MAX_DLC}): the link is out of step")
        if len(buf) < 4 + dlc:
            return None
        frame_id, data = buf[1] | (buf[2] << 8), bytes(buf[4:4 + dlc])
        del buf[:4 + dlc]
        return frame_id, data


@dataclass(frozen=True)
class DecisionFrame:
    accel_bits: int
    """The command's float32 bits, as the firmware computed it."""
    mode: int
    reason: int
    fault: int
    fresh: bool
    policy_ran: bool

    @property
    def accel_mps2(self) -> float:
        return struct.unpack("<f", struct.pack("<I", self.accel_bits))[0]


def decode_decision(data: bytes) -> DecisionFrame:
    accel, mode, reason, fault, flags = _DECISION.unpack(data)
    return DecisionFrame(struct.unpack("<I", struct.pack("<f", accel))[0], mode, reason, fault,
                         bool(flags & FLAG_FRESH), bool(flags & FLAG_POLICY_RAN))


def decode_cost(data: bytes) -> tuple[int, int]:
    """(SysTick ticks of the step, deepest stack bytes of any step so far)."""
    return _COST.unpack(data)


def control_frame(op: int, option: int = 0, value: int = 0) -> bytes:
    return encode_frame(PIL_CONTROL_ID, bytes((op, option, value)))


# --- cf_frames.h ----------------------------------------------------------------------------------
def _c_double(x: float) -> str:
    return repr(float(x))


def frames_header(codec: CanCodec | None = None) -> str:
    """The firmware's cf_frames.h: the link's framing, the PIL ids and ops, the CRC, and every
    signal of CF_SENSOR and CF_ACCEL_CMD (start bit, length, signedness, scale, offset, valid raw
    range, SNA) as ``#define <MESSAGE>_<SIGNAL>_<FIELD>``."""
    codec = codec or default_codec()
    lines = ["/* cf_frames.h: generated by interfaces/pil/link.py from interfaces/can/car_following.dbc; do not edit. */",
             "#ifndef CF_FRAMES_H", "#define CF_FRAMES_H", ""]
    for name, value in (("CF_LINK_SYNC", SYNC), ("CF_LINK_MAX_DLC", MAX_DLC), ("CF_PIL_CONTROL_ID", PIL_CONTROL_ID),
                        ("CF_PIL_ACK_ID", PIL_ACK_ID), ("CF_PIL_DECISION_ID", PIL_DECISION_ID),
                        ("CF_PIL_COST_ID", PIL_COST_ID), ("CF_PIL_HELLO_ID", PIL_HELLO_ID),
                        ("CF_PIL_HELLO2_ID", PIL_HELLO2_ID), ("CF_PIL_EXCEPTION_ID", PIL_EXCEPTION_ID),
                        ("CF_PIL_OP_RESET", OP_RESET), ("CF_PIL_OP_SET_OPTION", OP_SET_OPTION),
                        ("CF_PIL_OP_NO_FRAME", OP_NO_FRAME), ("CF_PIL_CALIBRATION_SHORT", CALIBRATION_SHORT),
                        ("CF_PIL_CALIBRATION_LONG", CALIBRATION_LONG), ("CF_CRC8_POLY", CRC8H2F_POLY),
                        ("CF_CRC8_INIT", CRC8H2F_INIT), ("CF_CRC8_XOROUT", CRC8H2F_XOROUT)):
        lines.append(f"#define {name} 0x{value:X}u")
    for message in (SENSOR_MESSAGE, COMMAND_MESSAGE):
        spec = codec.message(message)
        msg = codec.db.get_message_by_name(message)
        lines += ["", f"/* {message}: {spec.comment} */", f"#define {message}_ID 0x{spec.frame_id:X}u",
                  f"#define {message}_DLC {spec.length}u",
                  f"#define {message}_COUNTER_MODULO {spec.counter_modulo}u"]
        for s in msg.signals:
            if s.byte_order != "little_endian":
                raise ValueError(f"{message}.{s.name}: the firmware reads little-endian (Intel) signals only")
            p = f"{message}_{s.name}"
            lines += [f"#define {p}_START {s.start}u", f"#define {p}_LENGTH {s.length}u",
                      f"#define {p}_SIGNED {int(bool(s.is_signed))}u"]
            if s.name in spec.by_name:
                sig = spec.by_name[s.name]
                lines += [f"#define {p}_SCALE {_c_double(sig.scale)}", f"#define {p}_OFFSET {_c_double(sig.offset)}",
                          f"#define {p}_RAW_MIN ({sig.raw_min})", f"#define {p}_RAW_MAX ({sig.raw_max})",
                          f"#define {p}_SNA ({sig.sna})"]
    lines += ["", "#endif /* CF_FRAMES_H */", ""]
    return "\n".join(lines)
