"""``cf-pil``: processor in the loop. The generated controller, built as firmware for QEMU's
mps2-an386 (Cortex-M4F), computes every command of NGSIM replay (or given event files),
closed loop, in lockstep with the Python runtime, which checks every command against the
``ddpg-c`` controller behind the Python supervisor on the same CF_SENSOR bytes.

    cf-pil [--event all] [--max-steps N] [--json OUT]

Exit status 0 when every command is bit-identical and the device answered every period; 1
when a command differs or the device failed (one line says which); 2 for bad input.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from interfaces.pil.device import DEFAULT_PERIOD_TIMEOUT_S, ICOUNT_SHIFT, MACHINE, DeviceError, QemuDevice, TwinDevice
from interfaces.pil.firmware import CPU_FLAGS, FirmwareBuildError, build_firmware
from interfaces.pil.loop import percentile, run_pil
from runtime.common.atomic import write_json_atomic
from runtime.common.command_main import run_command
from runtime.common.output_paths import check_outputs
from runtime.controllers.c_policy import CBuildError
from runtime.data.events import EventDataError
from runtime.data.selection import choose_events, select_events

PROG = "cf-pil"


class _UsageError(ValueError):
    pass


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--events", nargs="+", metavar="FILE", default=None,
                   help="event files (.csv/.npy/.mat); default: the NGSIM files of the data folder, else the "
                        "bundled scenarios")
    p.add_argument("--event", default="all", metavar="INDEX|all", help="which event (default: all)")
    p.add_argument("--max-steps", type=int, default=None, metavar="N",
                   help="stop after N periods in all (default: every period of every event)")
    p.add_argument("--device", choices=("qemu", "python"), default="qemu",
                   help="qemu: the firmware in qemu-system-arm (default); python: the Python twin alone, the "
                        "reference run (its command sha256 is the one the firmware must give)")
    p.add_argument("--c-dir", default=None, metavar="DIR",
                   help="the generated C (cf_controller.h/.c) to build into the firmware (default: the shipped "
                        "model's, runtime/assets/c)")
    p.add_argument("--timeout-s", type=float, default=DEFAULT_PERIOD_TIMEOUT_S, metavar="S",
                   help=f"wall-clock seconds to wait for the firmware's answer to one period (default "
                        f"{DEFAULT_PERIOD_TIMEOUT_S:g}); past it, or when the emulator dies, the supervisor's "
                        f"fallback decides to the end and the status is 1")
    p.add_argument("--json", default=None, metavar="OUT", help="write the summary as JSON")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: _main(args),
                       errors=(_UsageError, EventDataError, FirmwareBuildError, CBuildError, DeviceError))


def _main(args: argparse.Namespace) -> int:
    if not args.timeout_s > 0:
        raise _UsageError(f"--timeout-s must be > 0, got {args.timeout_s}")
    if args.max_steps is not None and args.max_steps < 1:
        raise _UsageError(f"--max-steps must be >= 1, got {args.max_steps}")
    check_outputs({"--json": args.json}, inputs={"--events": args.events or []})
    choice = choose_events(args.events)
    if choice.note:
        print(f"{PROG}: {choice.note}", file=sys.stderr)
    try:
        idx = select_events(choice.events, args.event)
    except ValueError as exc:
        raise _UsageError(f"--event: {exc}") from None
    events = [choice.events[i] for i in idx]
    twin = TwinDevice(args.c_dir)
    firmware = build_firmware(args.c_dir) if args.device == "qemu" else None
    t0 = time.perf_counter()

    def progress(runs: int) -> None:
        if not args.quiet:
            print(f"\r{PROG}: {runs}/{len(events)} events", end="", file=sys.stderr, flush=True)

    device = QemuDevice(firmware.elf, timeout_s=args.timeout_s) if firmware is not None else None
    try:
        res = run_pil(events, device, twin, max_steps=args.max_steps, on_run=progress)
    finally:
        if device is not None:
            device.close()
    if not args.quiet:
        print(file=sys.stderr)
    summary: dict[str, Any] = {
        "device": args.device, "events": choice.description, "runs": res.runs, "steps": res.steps,
        "collisions": res.collisions, "command_sha256": res.device_sha.hexdigest(),
        "python_command_sha256": res.twin_sha.hexdigest(), "mismatches": res.mismatches,
        "max_abs_diff_vs_python_mps2": res.max_abs_diff_mps2, "first_mismatch": res.first_mismatch,
        "device_error": res.device_error, "fallback_steps": res.fallback_steps,
        "wall_s": round(time.perf_counter() - t0, 3), "model_sha256": twin.policy.model_sha256,
    }
    if device is not None and firmware is not None:
        cal = device.calibration
        insns = [cal.instructions(t) for t in res.ticks]
        summary.update({
            "machine": MACHINE, "cpu_flags": " ".join(CPU_FLAGS), "icount_shift": ICOUNT_SHIFT,
            "ticks_per_instruction": cal.ticks_per_instruction, "ticks_empty_measurement": cal.ticks_empty,
            "instructions_per_step_p50": _round(percentile(insns, 50)),
            "instructions_per_step_p99": _round(percentile(insns, 99)),
            "instructions_per_step_max": _round(max(insns) if insns else None),
            "instructions_per_step_min": _round(min(insns) if insns else None),
            "stack_bytes_max": res.stack_bytes_max, "stack_reserved_bytes": firmware.stack_reserved_bytes,
            "flash_bytes": firmware.flash_bytes, "ram_bytes": firmware.ram_bytes,
            "ram_static_bytes": firmware.ram_bytes - firmware.stack_reserved_bytes,
            "elf_sections": {k: v for k, v in firmware.sections.items() if not k.startswith((".debug", ".comment"))},
            "elf": str(firmware.elf),
        })
    for key in ("steps", "mismatches", "max_abs_diff_vs_python_mps2", "command_sha256", "python_command_sha256",
                "instructions_per_step_p50", "instructions_per_step_max", "stack_bytes_max", "flash_bytes",
                "ram_bytes", "device_error"):
        if key in summary:
            print(f"{key}: {summary[key]}")
    if args.json is not None:
        write_json_atomic(args.json, summary, indent=2)
    if res.device_error is not None:
        return 1
    if res.mismatches:
        print(f"{PROG}: {res.mismatches} commands differ from the Python runtime's; first: {res.first_mismatch}",
              file=sys.stderr)
        return 1
    return 0


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 1)


if __name__ == "__main__":
    sys.exit(main())
