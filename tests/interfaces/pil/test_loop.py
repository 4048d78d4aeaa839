"""Processor in the loop: the firmware (the generated controller on QEMU's mps2-an386,
Cortex-M4F) against the Python runtime's ddpg-c behind the Python supervisor, on the same
CF_SENSOR bytes. Without qemu-system-arm / arm-none-eabi-gcc / picolibc these tests skip,
and fail under CI=true."""

from __future__ import annotations

import json
import math
import struct

import pytest

from interfaces.can.codec import SENSOR_MESSAGE, default_codec
from interfaces.pil import link
from interfaces.pil.cli import main as pil_main
from interfaces.pil.device import QemuDevice, TwinDevice, command_of
from interfaces.pil.firmware import PICOLIBC_SPECS, build_firmware, has_picolibc
from interfaces.pil.loop import run_pil, sensor_frame
from runtime.contracts import ControllerState, SensorReading
from runtime.scenarios import scenario_events

TOOLS = ("arm-none-eabi-gcc", "arm-none-eabi-size", "qemu-system-arm")
MAX_INSTRUCTIONS_PER_STEP = 5000


@pytest.fixture(scope="module")
def firmware(need_tools):
    need_tools(*TOOLS)
    if not has_picolibc():
        need_tools("picolibc (" + PICOLIBC_SPECS + ")")  # reports it missing: skip, or fail under CI
    return build_firmware()


@pytest.fixture(scope="module")
def device(firmware):
    with QemuDevice(firmware.elf) as d:
        yield d


def test_link_frames_round_trip_and_skip_noise():
    r = link.FrameReader()
    r.feed(b"\x00\x13" + link.encode_frame(0x200, bytes(range(8)))[:5])
    assert r.next() is None
    r.feed(link.encode_frame(0x200, bytes(range(8)))[5:] + link.encode_frame(0x7E8, b"\x01\x00"))
    assert r.next() == (0x200, bytes(range(8)))
    assert r.next() == (0x7E8, b"\x01\x00")
    assert r.next() is None
    r.feed(bytes((link.SYNC, 0, 2, 9)))
    with pytest.raises(link.LinkError):
        r.next()
    with pytest.raises(ValueError):
        link.encode_frame(0x200, bytes(9))


def test_frames_header_has_the_dbc_layout():
    h = link.frames_header()
    codec = default_codec()
    assert f"#define CF_SENSOR_ID 0x{codec.frame_id(SENSOR_MESSAGE):X}u" in h
    assert "#define CF_SENSOR_GAP_M_SCALE 0.01" in h
    assert "#define CF_SENSOR_REL_SPEED_MPS_SIGNED 1u" in h
    assert "#define CF_ACCEL_CMD_ACCEL_CMD_MPS2_RAW_MIN (-10000)" in h
    assert "#define CF_SENSOR_CRC_START 56u" in h


def test_firmware_sizes_and_no_heap(firmware):
    s = firmware.sections
    assert 0 < firmware.flash_bytes < 64 * 1024
    assert s.get(".data", 0) == 0 and 0 < s[".bss"] < 1024
    assert 4096 <= firmware.stack_reserved_bytes < 4104  # STACK_BYTES of the linker script, 8-byte aligned
    assert not any(name.startswith(".heap") for name in s)


def test_boot_calibration(device):
    cal = device.calibration
    assert cal.ticks_per_instruction == pytest.approx(25e6 * 2 ** 7 * 1e-9, rel=1e-3)  # 25 MHz, 128 ns / insn
    assert cal.stack_reserved_bytes == 4096


def test_pil_closed_loop_is_bit_identical(device):
    twin = TwinDevice()
    events = scenario_events()[:3]
    res = run_pil(events, device, twin)
    ref = run_pil(events, None, TwinDevice())
    assert res.device_error is None and res.mismatches == 0, res.first_mismatch
    assert res.steps == ref.steps == sum(len(e.matrix) - 1 for e in events)
    assert res.device_sha.hexdigest() == res.twin_sha.hexdigest() == ref.twin_sha.hexdigest()
    insns = [device.calibration.instructions(t) for t in res.ticks]
    assert 500 < min(insns) and max(insns) <= MAX_INSTRUCTIONS_PER_STEP
    assert 0 < res.stack_bytes_max <= 512


def _frame(counter: int, gap=20.0, speed=10.0, rel=-1.0, lead=True) -> bytes:
    return sensor_frame(SensorReading(gap, speed, rel, lead_valid=lead), counter)


def test_receiver_checks_match_the_twin(device):
    """Bad CRC, wrong length, a repeated counter, SNA and out-of-range values, no-frame periods
    and no leader: the firmware's receiver and supervisor decide as the Python twin does."""
    twin = TwinDevice()
    device.reset()
    good = [_frame(i, gap=30.0 - i, rel=-2.0) for i in range(40)]
    bad_crc = bytearray(good[5])
    bad_crc[-1] ^= 0xFF
    sequence = ([good[0], good[1], bytes(bad_crc), good[2], good[2], good[3][:7], None, None, None, None,
                 _frame(4, gap=math.nan), _frame(5, speed=math.inf), _frame(6, lead=False), good[7]]
                + [good[i] for i in range(8, 40)])
    faults = set()
    modes = set()
    for data in sequence:
        got = device.period(data)
        reading, ref = twin.decide(data)
        assert got.decision == ref.decision and command_of(got.command) == command_of(ref.command), (data, reading)
        faults.add(reading.fault)
        modes.add(ControllerState(got.decision.mode))
    assert {"crc", "dlc", "counter", "range"} <= faults
    assert {ControllerState.ACTIVE, ControllerState.FALLBACK} <= modes


def test_dead_emulator_gives_an_error_and_the_fallback(firmware):
    twin = TwinDevice()
    events = scenario_events()[:1]
    with QemuDevice(firmware.elf) as dev:
        real_period = dev.period
        calls = []

        def dying(frame):
            calls.append(1)
            if len(calls) == 20:
                dev.proc.kill()
                dev.proc.wait()
            return real_period(frame)

        dev.period = dying
        res = run_pil(events, dev, twin)
    assert res.device_error is not None and "step 19" in res.device_error
    assert res.fallback_steps == res.steps - 19 > 0
    assert res.mismatches == 0


def test_cli_json_and_timeout(firmware, tmp_path, capsys):
    out = tmp_path / "pil.json"
    events = tmp_path / "ev.csv"
    from runtime.data.events import write_tidy

    write_tidy([scenario_events()[0].matrix], events)
    assert pil_main(["--events", str(events), "--max-steps", "60", "--quiet", "--json", str(out)]) == 0
    s = json.loads(out.read_text())
    for key in ("steps", "max_abs_diff_vs_python_mps2", "instructions_per_step_p50", "instructions_per_step_max",
                "stack_bytes_max", "flash_bytes", "ram_bytes"):
        assert s[key] is not None, key
    assert s["steps"] == 60 and s["mismatches"] == 0 and s["max_abs_diff_vs_python_mps2"] == 0.0
    assert s["command_sha256"] == s["python_command_sha256"]
    assert s["instructions_per_step_max"] <= MAX_INSTRUCTIONS_PER_STEP
    capsys.readouterr()
    assert pil_main(["--events", str(events), "--max-steps", "30", "--quiet", "--timeout-s", "1e-9"]) == 1
    err = capsys.readouterr().err
    assert "did not answer" in err and "fallback" in err
    assert pil_main(["--timeout-s", "0"]) == 2


def test_decision_frame_bits():
    d = link.decode_decision(struct.pack("<fBBBB", -2.5, 1, 17, 0, 1))
    assert d.accel_mps2 == -2.5 and d.mode == 1 and d.reason == 17 and d.fresh and not d.policy_ran


def test_cycles_estimate_traces_the_same_instructions(firmware, device, need_tools):
    need_tools("arm-none-eabi-objdump")
    from interfaces.pil.cost import charge, estimate_cycles

    frames = [_frame(i, gap=25.0 - 0.1 * i) for i in range(5)]
    est = estimate_cycles(firmware.elf, set(firmware.controller_functions), frames)
    device.reset()
    counted = [device.calibration.instructions(device.period(f).ticks) for f in frames]
    # the trace counts the controller's own instructions; SysTick also the call's few
    assert est.instructions_per_period == pytest.approx(sum(counted) / len(counted), abs=20)
    assert 1.0 < est.cycles_per_instruction < 2.0
    assert est.by_class["vdiv"] > 0 and est.by_class["branch taken"] > 0
    assert charge("vdiv.f32", "s0, s1, s2", False) == ("vdiv", 14)
    assert charge("push", "{r4, r5, r6, lr}", False) == ("load/store multiple", 5)
    assert charge("vpush", "{d8-d10}", False) == ("load/store multiple", 4)
    assert charge("bne.n", "80 <x>", True) == ("branch taken", 3)


def test_control_frames(device):
    """Options and resets over the link are the C API's answers."""
    assert device.control(link.OP_SET_OPTION, 1, 0) == 0  # CF_OPTION_ENVELOPE off
    assert device.control(link.OP_SET_OPTION, 9, 1) == 2  # an unknown option: CF_ERROR_OPTION
    assert device.control(link.OP_SET_OPTION, 1, 1) == 0
    assert device.control(link.OP_RESET) == 0
    assert device.control(0x55) == 2
