"""The PIL loop: replay events closed loop, every command computed by the firmware.

Each period: the replay source's reading becomes a CF_SENSOR frame (the DBC's bytes, a
counter +1 per frame, the CRC), the firmware answers with CF_ACCEL_CMD, and the vehicle
(the replay's follower) gets the command those bytes carry, as a car on the bus would. In
lockstep, the Python twin (``device.TwinDevice``: the receiver's checks, the Python
supervisor, the ``ddpg-c`` policy) decides the same period from the same bytes; the two
commands' float32 bits, modes, reasons and CF_ACCEL_CMD bytes are compared every period.

A device that does not answer within the period timeout, or that dies, gives one error
line, and from that period on the twin's supervisor decides with the deadline missed (its
fallback ramp, as ``runtime.loop.Loop`` does for a controller past its budget), to the end
of the run; the summary says so (``device_error``) and the command exits with status 1.
"""

from __future__ import annotations

import hashlib
import struct
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from interfaces.can.codec import SENSOR_MESSAGE, default_codec
from interfaces.pil.device import DeviceError, PeriodAnswer, QemuDevice, TwinDevice, command_of
from interfaces.replay import ReplaySource
from runtime.contracts import Command, SensorReading
from runtime.data.events import Event
from runtime.plant import PlantConfig


def sensor_frame(reading: SensorReading, counter: int) -> bytes:
    """The CF_SENSOR bytes the vehicle sends for ``reading`` (saturating; non-finite: SNA)."""
    return default_codec().encode(SENSOR_MESSAGE, counter, gap_m=reading.spacing_m,
                                  ego_speed_mps=reading.follower_speed_mps,
                                  rel_speed_mps=reading.relative_speed_mps, lead_valid=reading.lead_valid)


@dataclass
class PilResult:
    steps: int = 0
    runs: int = 0
    collisions: int = 0
    mismatches: int = 0
    """Periods whose firmware command (bits, mode, reason or bytes) differs from the twin's."""
    max_abs_diff_mps2: float = 0.0
    ticks: list[int] = field(default_factory=list)
    stack_bytes_max: int = 0
    device_error: str | None = None
    fallback_steps: int = 0
    """Periods decided by the twin's fallback after the device failed."""
    device_sha: Any = field(default_factory=hashlib.sha256)
    twin_sha: Any = field(default_factory=hashlib.sha256)
    first_mismatch: str | None = None


def _bits(x: float) -> bytes:
    return struct.pack("<f", x)


def run_pil(events: Sequence[Event], device: QemuDevice | None, twin: TwinDevice, *,
            plant: PlantConfig = PlantConfig(), max_steps: int | None = None,
            on_run: Callable[[int], None] | None = None) -> PilResult:
    """Drive every event closed loop through ``device`` (None: the twin alone, the reference run)."""
    res = PilResult()
    for event in events:
        source = ReplaySource(event, plant=plant)
        twin.reset()
        if device is not None and res.device_error is None:
            try:
                device.reset()
            except DeviceError as exc:
                _fail(res, device, exc)
        counter = 0
        res.runs += 1
        while not source.finished and (max_steps is None or res.steps < max_steps):
            frame = sensor_frame(source.read(), counter)
            counter += 1
            answer: PeriodAnswer | None = None
            if device is not None and res.device_error is None:
                try:
                    answer = device.period(frame)
                except DeviceError as exc:
                    _fail(res, device, exc)
            missed = device is not None and answer is None
            _, ref = twin.decide(frame, deadline_missed=missed)
            if answer is None:
                answer = ref
                if missed:
                    res.fallback_steps += 1
            else:
                _compare(res, answer, ref)
                res.ticks.append(int(answer.ticks or 0))
                res.stack_bytes_max = max(res.stack_bytes_max, int(answer.stack_bytes or 0))
            res.device_sha.update(_bits(answer.decision.accel_mps2))
            res.twin_sha.update(_bits(ref.decision.accel_mps2))
            accel, state = command_of(answer.command)
            source.send(Command(accel, state))
            res.steps += 1
        res.collisions += int(source.collided)
        if on_run is not None:
            on_run(res.runs)
        if max_steps is not None and res.steps >= max_steps:
            break
    return res


def _fail(res: PilResult, device: QemuDevice, exc: DeviceError) -> None:
    res.device_error = f"step {res.steps}: {exc}"
    print(f"cf-pil: error: {res.device_error}; the supervisor's fallback decides from here on", file=sys.stderr)
    device.close()


def _compare(res: PilResult, got: PeriodAnswer, ref: PeriodAnswer) -> None:
    a, b = got.decision, ref.decision
    res.max_abs_diff_mps2 = max(res.max_abs_diff_mps2, abs(a.accel_mps2 - b.accel_mps2))
    same = (a.accel_bits == b.accel_bits and a.mode == b.mode and a.reason == b.reason
            and got.command == ref.command)
    if not same:
        res.mismatches += 1
        if res.first_mismatch is None:
            res.first_mismatch = (f"step {res.steps}: firmware {a.accel_mps2!r} mode {a.mode} reason {a.reason} "
                                  f"bytes {got.command.hex()}, Python {b.accel_mps2!r} mode {b.mode} reason {b.reason} "
                                  f"bytes {ref.command.hex()}")


def percentile(values: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else None
