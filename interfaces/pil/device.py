"""The firmware's two sides of the link: ``QemuDevice`` (the firmware in ``qemu-system-arm``,
its UART on a TCP socket on 127.0.0.1) and ``TwinDevice`` (the same frames through the Python
runtime: the CF_SENSOR receiver's checks, ``runtime.safety.supervisor.Supervisor`` and the
``ddpg-c`` policy), each answering one period with a ``PeriodAnswer``.

The emulator runs with ``-icount``: the core clock advances a fixed 2^ICOUNT_SHIFT ns per
instruction executed, so SysTick ticks count instructions. The firmware measures the ticks
per instruction at boot (two loops of known length) and the ticks of an empty measurement.
"""

from __future__ import annotations

import math
import socket
import struct
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from interfaces.can.codec import COMMAND_MESSAGE, FAULT_OF_STATUS, REPEATED, SENSOR_MESSAGE, FrameError, default_codec
from interfaces.pil import link
from runtime.contracts import ControllerState, SensorReading
from runtime.controllers.c_policy import CPolicy
from runtime.safety.supervisor import Supervisor

QEMU = "qemu-system-arm"
MACHINE = "mps2-an386"
"""The Arm MPS2 board with the AN386 image: a Cortex-M4 with its FPU (QEMU's cortex-m4 model has fpv4-sp-d16)."""
ICOUNT_SHIFT = 7
"""-icount shift: 128 ns of virtual time per instruction; at the board's 25 MHz core clock that is
3.2 SysTick ticks per instruction, fine enough for a count within one instruction."""
BOOT_TIMEOUT_S = 30.0
DEFAULT_PERIOD_TIMEOUT_S = 10.0
"""Wall-clock seconds the host waits for the firmware's answer to one period: the emulator's wall time, not the
target's (a period takes 3-20 ms on a loaded 2-core machine; 2 s was once exceeded under a load of 15)."""


class DeviceError(RuntimeError):
    """The firmware did not answer (timeout), the emulator died, or it answered nonsense."""


@dataclass(frozen=True)
class PeriodAnswer:
    command: bytes
    """CF_ACCEL_CMD's data bytes."""
    decision: link.DecisionFrame
    ticks: int | None = None
    """SysTick ticks of cf_controller_step (None: the twin, which has no cost)."""
    stack_bytes: int | None = None


@dataclass(frozen=True)
class Calibration:
    ticks_short: int
    ticks_long: int
    ticks_empty: int
    stack_reserved_bytes: int

    @property
    def ticks_per_instruction(self) -> float:
        return (self.ticks_long - self.ticks_short) / (2.0 * (link.CALIBRATION_LONG - link.CALIBRATION_SHORT))

    def instructions(self, ticks: int) -> float:
        """Instructions between the firmware's two timer reads around the step, less those of an empty measurement."""
        return (ticks - self.ticks_empty) / self.ticks_per_instruction


def qemu_command(elf: Path, port: int) -> list[str]:
    return [QEMU, "-M", MACHINE, "-display", "none", "-monitor", "none", "-nodefaults",
            "-icount", f"shift={ICOUNT_SHIFT},align=off,sleep=off",
            # nodelay: the UART sends a byte at a time; Nagle's algorithm would hold each answer for an ACK
            "-chardev", f"socket,id=uart0,host=127.0.0.1,port={port},server=on,wait=on,nodelay=on",
            "-serial", "chardev:uart0", "-kernel", str(elf)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class QemuDevice:
    """The firmware in qemu-system-arm, one period per ``period(frame)``; a context manager."""

    name = "qemu"

    def __init__(self, elf: Path, timeout_s: float = DEFAULT_PERIOD_TIMEOUT_S, extra_args: tuple[str, ...] | list[str] = ()
                 ) -> None:
        import shutil

        if not shutil.which(QEMU):
            raise DeviceError(f"{QEMU} not found: install qemu-system-arm (Debian/Ubuntu: apt-get install "
                              f"qemu-system-arm)")
        self.timeout_s = float(timeout_s)
        self.port = _free_port()
        self.command = qemu_command(elf, self.port) + list(extra_args)
        self.proc = subprocess.Popen(self.command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT)
        self.reader = link.FrameReader()
        self.sock: socket.socket | None = None
        deadline = time.monotonic() + BOOT_TIMEOUT_S
        while self.sock is None:
            self._check_alive()
            try:
                self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=1.0)
            except OSError:
                if time.monotonic() > deadline:
                    self.close()
                    raise DeviceError(f"{QEMU} did not open its UART socket within {BOOT_TIMEOUT_S:g} s") from None
                time.sleep(0.05)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        hello = self._expect(link.PIL_HELLO_ID, BOOT_TIMEOUT_S)
        hello2 = self._expect(link.PIL_HELLO2_ID, BOOT_TIMEOUT_S)
        short, long_ = struct.unpack("<II", hello)
        empty, stack = struct.unpack("<II", hello2)
        self.calibration = Calibration(short, long_, empty, stack)

    def _check_alive(self) -> None:
        code = self.proc.poll()
        if code is not None:
            out = self.proc.stdout.read().decode(errors="replace").strip() if self.proc.stdout else ""
            last = out.splitlines()[-1] if out else "no output"
            raise DeviceError(f"the emulator exited with status {code} ({last})")

    def _frame(self, deadline: float) -> tuple[int, bytes]:
        assert self.sock is not None
        while True:
            f = self.reader.next()
            if f is not None:
                if f[0] == link.PIL_EXCEPTION_ID:
                    raise DeviceError(f"the firmware took CPU exception {struct.unpack('<I', f[1])[0]} and halted")
                return f
            left = deadline - time.monotonic()
            if left <= 0:
                self._check_alive()
                raise DeviceError(f"the firmware did not answer within {self.timeout_s:g} s")
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(4096)
            except socket.timeout:
                continue
            except OSError as exc:
                raise DeviceError(f"the emulator's UART socket failed: {exc}") from None
            if not data:
                self._check_alive()
                raise DeviceError("the emulator closed its UART socket")
            self.reader.feed(data)

    def _expect(self, frame_id: int, timeout_s: float) -> bytes:
        deadline = time.monotonic() + timeout_s
        while True:
            fid, data = self._frame(deadline)
            if fid == frame_id:
                return data

    def _send(self, data: bytes) -> None:
        assert self.sock is not None
        try:
            self.sock.sendall(data)
        except OSError as exc:
            raise DeviceError(f"the emulator's UART socket failed: {exc}") from None

    def control(self, op: int, option: int = 0, value: int = 0) -> int:
        """A PIL_CONTROL frame; the firmware's status (0: CF_OK)."""
        self._send(link.control_frame(op, option, value))
        return self._expect(link.PIL_ACK_ID, self.timeout_s)[1]

    def reset(self) -> None:
        self.control(link.OP_RESET)

    def period(self, sensor_frame: bytes | None) -> PeriodAnswer:
        """One period: the CF_SENSOR data bytes (None: no frame arrived) in, the answer out."""
        codec = default_codec()
        if sensor_frame is None:
            self._send(link.control_frame(link.OP_NO_FRAME))
        else:
            self._send(link.encode_frame(codec.frame_id(SENSOR_MESSAGE), sensor_frame))
        deadline = time.monotonic() + self.timeout_s
        command = decision = None
        while True:
            fid, data = self._frame(deadline)
            if fid == codec.frame_id(COMMAND_MESSAGE):
                command = data
            elif fid == link.PIL_DECISION_ID:
                decision = link.decode_decision(data)
            elif fid == link.PIL_COST_ID:
                if command is None or decision is None:
                    raise DeviceError("the firmware's answer lacks its CF_ACCEL_CMD or PIL_DECISION frame")
                ticks, stack = link.decode_cost(data)
                return PeriodAnswer(command, decision, ticks, stack)

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.proc.stdout:
            self.proc.stdout.close()

    def __enter__(self) -> QemuDevice:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class TwinDevice:
    """The firmware's behaviour in the Python runtime, on the same frames: the receiver's checks
    (length, CRC, repeated counter, range: the faults ``dlc``, ``crc``, ``counter``, ``range``),
    the Python supervisor and the ``ddpg-c`` policy (the generated C's policy through ctypes).
    ``decide(sensor_frame, deadline_missed)`` gives the decision; a missed deadline gives the
    supervisor's fallback, as in ``runtime.loop.Loop``."""

    name = "python"

    def __init__(self, c_dir: str | Path | None = None, supervisor: Supervisor | None = None) -> None:
        self.policy = CPolicy(c_dir)
        self.supervisor = supervisor or Supervisor(dt_s=self.policy.dt_s)
        self.codec = default_codec()
        self._sensor_id = self.codec.frame_id(SENSOR_MESSAGE)
        self._reasons = self.policy.lib.reasons
        self._faults = self.policy.lib.faults
        self.tx_counter = 0
        """CF_ACCEL_CMD's counter: +1 per frame sent, across drives (as the firmware's)."""
        self.reset()

    def reset(self) -> None:
        self.supervisor.reset()
        self.last = SensorReading(math.nan, math.nan, math.nan, lead_valid=False, fresh=False)
        self.last_counter: int | None = None

    def receive(self, data: bytes | None) -> SensorReading:
        """The period's reading, as the firmware's receiver makes it."""
        last = self.last
        stale = SensorReading(last.spacing_m, last.follower_speed_mps, last.relative_speed_mps,
                              lead_valid=last.lead_valid, fresh=False)
        if data is None:
            return stale
        try:
            raw = self.codec.decode_raw(self._sensor_id, data)
            counter = raw["COUNTER"]
            if counter == self.last_counter:
                raise FrameError(REPEATED, "repeated counter")
            f = self.codec.frame_from_raw(self._sensor_id, raw)
        except FrameError as exc:
            return SensorReading(stale.spacing_m, stale.follower_speed_mps, stale.relative_speed_mps,
                                 lead_valid=stale.lead_valid, fresh=False, fault=FAULT_OF_STATUS[exc.reason])
        self.last = SensorReading(f.gap_m, f.ego_speed_mps, f.rel_speed_mps, lead_valid=f.lead_valid, fresh=True)
        self.last_counter = counter
        return self.last

    def decide(self, data: bytes | None, deadline_missed: bool = False) -> tuple[SensorReading, PeriodAnswer]:
        reading = self.receive(data)
        verdict = self.supervisor.check_input(reading)
        raw = None
        if verdict.observation is not None and not deadline_missed:
            raw = self.policy.act_one(*verdict.observation)
        d = self.supervisor.decide(raw, verdict, deadline_missed=deadline_missed)
        command = self.codec.encode(COMMAND_MESSAGE, self.tx_counter, accel_cmd_mps2=d.accel_mps2,
                                    controller_state=int(d.state))
        self.tx_counter += 1
        bits = struct.unpack("<I", struct.pack("<f", d.accel_mps2))[0]
        fault = self._faults.index(reading.fault) if reading.fault in self._faults else 0
        reason = self._reasons.index(d.reason) if d.reason in self._reasons else 0
        decision = link.DecisionFrame(bits, int(d.state), reason, fault, bool(reading.fresh), raw is not None)
        return reading, PeriodAnswer(command, decision)


def command_of(codec_frame: bytes) -> tuple[float, ControllerState]:
    """The acceleration (m/s^2) and state a CF_ACCEL_CMD's bytes carry, as the vehicle decodes them."""
    f = default_codec().decode(default_codec().frame_id(COMMAND_MESSAGE), codec_frame)
    return float(f.accel_cmd_mps2), ControllerState(int(f.controller_state))
