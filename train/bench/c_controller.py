"""`cf-bench c`: the generated C controller's step time, beside onnxruntime, and its Cortex-M4 sizes.

    cf-bench c [--c-dir runtime/assets/c] [--calls 1000000] [--json FILE]

Timing: the one-state step (``cf_controller_step``: supervisor and policy), timed inside C
by a harness (``HARNESS_C``) built with the system compiler: ``--calls`` calls in batches of
``--batch``, each batch timed with ``clock_gettime(CLOCK_MONOTONIC)``, p50 and p99 of the
per-call time over the batches. The step with the safety envelope off
(``CF_OPTION_ENVELOPE`` 0) and the policy alone (``cf_policy_accel_mps2``) are timed the
same way, and so is onnxruntime's ``OnnxPolicy.act_one`` (``time.perf_counter_ns`` around
each batch), in the same run, in alternating rounds (medians of the rounds), so the ratio
compares like with like.

Sizes: ``arm-none-eabi-gcc`` with ``M4_FLAGS``: flash = .text + .rodata + .data, RAM =
.data + .bss + the worst stack depth of any call chain (``-fstack-usage`` and
``-fcallgraph-info``), plus ``sizeof(cf_state)``, which the caller owns. Skipped with a
one-line reason without the toolchain.

On the target: the firmware of ``cf-pil`` (the same C on QEMU's mps2-an386, Cortex-M4F)
drives the bundled scenarios closed loop, in lockstep with the Python runtime: instructions
per step (SysTick under ``-icount``), the painted stack's high-water mark, the firmware's
flash and RAM, and a cycles estimate (``interfaces.pil.cost``: the executed instructions of
``PIL_TRACE_PERIODS`` periods, each charged its Cortex-M4 cycles). ``cf-pil`` gives the same
figures over every NGSIM event. Skipped with a one-line reason without qemu-system-arm.

The helpers (``build_m4``, ``m4_report``, ``call_graph``) are what the tests use too.
"""

from __future__ import annotations

import argparse
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from interfaces.pil.firmware import section_sizes
from runtime.common.atomic import write_json_atomic
from runtime.common.output_paths import check_outputs

STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffp-contract=off")
M4_CC = "arm-none-eabi-gcc"
M4_FLAGS = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-O2")
TARGET_STEP_P99_US = 1.0
TARGET_FLASH_BYTES = 16 * 1024
TARGET_RAM_BYTES = 2 * 1024
TARGET_INSTRUCTIONS_MAX = 5000
GOAL_INSTRUCTIONS_P50 = 1500
PIL_TRACE_PERIODS = 40
CORE_CLOCKS_MHZ = {"AN386 (QEMU's mps2-an386)": 25.0, "STM32F405 (netduinoplus2)": 168.0}

HARNESS_C = Path(__file__).resolve().parent / "templates" / "c_step_harness.c"
"""The harness timing the C step (a C file beside this module, shipped as package data)."""


class ToolchainMissing(RuntimeError):
    """A compiler or emulator this check needs is not installed; the message says which."""


def require(tool: str) -> str:
    path = shutil.which(tool)
    if not path:
        raise ToolchainMissing(f"{tool} not found (apt-get install -y gcc-arm-linux-gnueabihf gcc-arm-none-eabi "
                               "qemu-user)")
    return path


def run(cmd: list[str], **kw: Any) -> subprocess.CompletedProcess:
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=kw.pop("timeout", 300), **kw)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:2])}... failed ({out.returncode}): {out.stderr.strip()[:2000]}")
    return out


# --- call graph and stack (-fstack-usage -fcallgraph-info=su) --------------------------------------
@dataclass(frozen=True)
class CallGraph:
    stack_bytes: dict[str, int]
    """function -> its own frame, bytes."""
    qualifiers: dict[str, str]
    """function -> 'static' (fixed frame), 'dynamic' (alloca / VLA), 'dynamic,bounded'."""
    calls: dict[str, set[str]]

    def worst_stack_bytes(self, root: str) -> int:
        """The deepest stack of any call chain from ``root``; raises on recursion."""
        def depth(fn: str, path: tuple[str, ...]) -> int:
            if fn in path:
                raise ValueError(f"recursion: {' -> '.join(path + (fn,))}")
            below = [depth(c, path + (fn,)) for c in self.calls.get(fn, ()) if c in self.stack_bytes]
            return self.stack_bytes[fn] + max(below, default=0)
        return depth(root, ())

    @property
    def external_calls(self) -> set[str]:
        """Functions called but not defined here (libc, compiler helpers)."""
        return {c for cs in self.calls.values() for c in cs} - set(self.stack_bytes)


def call_graph(ci_text: str) -> CallGraph:
    """Parse GCC's ``-fcallgraph-info=su`` output (VCG)."""
    stack: dict[str, int] = {}
    qual: dict[str, str] = {}
    calls: dict[str, set[str]] = {}
    for m in re.finditer(r'node: \{ title: "([^"]+)" label: "[^"]*?\\n[^"]*?\\n(\d+) bytes \(([^)]+)\)"', ci_text):
        stack[m.group(1)] = int(m.group(2))
        qual[m.group(1)] = m.group(3)
    for m in re.finditer(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"', ci_text):
        calls.setdefault(m.group(1), set()).add(m.group(2))
    return CallGraph(stack, qual, calls)


# --- the Cortex-M4F build -----------------------------------------------------------------------------
@dataclass(frozen=True)
class M4Build:
    obj: Path
    graph: CallGraph
    sections: dict[str, int]
    symbols: list[tuple[str, str]]
    """(type letter, name) from nm, undefined ones included (type U)."""
    state_bytes: int

    @property
    def flash_bytes(self) -> int:
        return sum(v for k, v in self.sections.items() if k.startswith((".text", ".rodata", ".data")))

    @property
    def static_ram_bytes(self) -> int:
        return sum(v for k, v in self.sections.items() if k.startswith((".data", ".bss")))

    @property
    def worst_stack_bytes(self) -> int:
        return max(self.graph.worst_stack_bytes(fn) for fn in self.graph.stack_bytes)

    @property
    def ram_bytes(self) -> int:
        return self.static_ram_bytes + self.worst_stack_bytes

    @property
    def undefined(self) -> list[str]:
        return sorted(name for kind, name in self.symbols if kind == "U")


def build_m4(c_dir: Path, out_dir: Path) -> M4Build:
    """Compile cf_controller.c for the Cortex-M4F; sizes, symbols, stack and call graph."""
    cc = require(M4_CC)
    nm, size = require("arm-none-eabi-nm"), require("arm-none-eabi-size")
    obj = out_dir / "cf_controller_m4.o"
    run([cc, *M4_FLAGS, *STRICT_FLAGS, "-fstack-usage", "-fcallgraph-info=su", "-I", str(c_dir), "-c",
         str(c_dir / "cf_controller.c"), "-o", str(obj)], cwd=out_dir)
    ci = obj.with_suffix(".ci")
    sections = section_sizes(obj, size)
    symbols = [(p[-2], p[-1]) for p in (line.split() for line in run([nm, str(obj)]).stdout.splitlines()) if len(p) >= 2]
    probe = out_dir / "state_probe.c"
    probe.write_text('#include "cf_controller.h"\nconst char cf_state_probe[sizeof(cf_state)] = {0};\n')
    probe_obj = out_dir / "state_probe.o"
    run([cc, *M4_FLAGS, "-std=c99", "-I", str(c_dir), "-c", str(probe), "-o", str(probe_obj)])
    state = [int(p[1], 16) for p in (line.split() for line in run([nm, "-S", str(probe_obj)]).stdout.splitlines())
             if len(p) == 4 and p[3] == "cf_state_probe"]
    return M4Build(obj, call_graph(ci.read_text()), sections, symbols, state[0])


def m4_report(b: M4Build) -> dict[str, Any]:
    return {"m4_flash_bytes": b.flash_bytes, "m4_static_ram_bytes": b.static_ram_bytes,
            "m4_worst_stack_bytes": b.worst_stack_bytes, "m4_ram_bytes": b.ram_bytes,
            "cf_state_bytes": b.state_bytes, "m4_sections": b.sections,
            "m4_double_helpers": sorted(n for n in b.undefined if n.startswith("__aeabi_d")),
            "m4_undefined_symbols": b.undefined}


# --- timing -------------------------------------------------------------------------------------------
def _percentiles(per_call_ns: list[float]) -> tuple[float, float]:
    a = np.asarray(per_call_ns) / 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def time_c(exe: Path, readings: Path, calls: int, batch: int, what: str) -> tuple[float, float]:
    out = run([str(exe), str(readings), str(calls), str(batch), what], timeout=600).stdout
    return _percentiles([float(x) for x in out.split()])


def time_onnx_act_one(policy, states: np.ndarray, calls: int, batch: int) -> tuple[float, float]:
    act, n, k, per = policy.act_one, len(states), 0, []
    rows = [tuple(map(float, s)) for s in states]
    clock = time.perf_counter_ns
    for _ in range(calls // batch):
        t0 = clock()
        for _ in range(batch):
            act(*rows[k])
            k = (k + 1) % n
        per.append((clock() - t0) / batch)
    return _percentiles(per)


def run_benchmark(c_dir: Path, calls: int, batch: int, onnx_calls: int, rounds: int) -> dict[str, Any]:
    from runtime.controllers.c_policy import compiler, source_files
    from runtime.controllers.onnx_policy import OnnxPolicy
    from runtime.scenarios import scenario_events

    header, source = source_files(c_dir)
    policy = OnnxPolicy()
    states = np.concatenate([e.matrix[:, :3] for e in scenario_events()]).astype(np.float32)[:4096]
    out: dict[str, Any] = {"c_dir": str(header.parent), "calls": calls, "batch": batch, "onnx_calls": onnx_calls,
                           "rounds": rounds, "model_sha256": policy.model_sha256}
    with tempfile.TemporaryDirectory() as tmp:
        t = Path(tmp)
        readings = t / "states.txt"
        readings.write_text("".join(f"{a!r} {b!r} {c!r}\n" for a, b, c in states.astype(np.float64).tolist()))
        shutil.copyfile(HARNESS_C, t / "harness.c")
        exe = t / "harness"
        run([compiler(), "-O2", *STRICT_FLAGS, "-I", str(header.parent), str(t / "harness.c"), str(source),
             "-o", str(exe)])
        res: dict[str, list[tuple[float, float]]] = {"c_step": [], "c_step_no_envelope": [], "c_policy": [],
                                                     "onnx": []}
        for _ in range(rounds):  # alternating, so load from other work falls on all of them alike
            res["c_step"].append(time_c(exe, readings, calls, batch, "step"))
            res["c_step_no_envelope"].append(time_c(exe, readings, calls, batch, "off"))
            res["c_policy"].append(time_c(exe, readings, calls, batch, "policy"))
            res["onnx"].append(time_onnx_act_one(policy, states, onnx_calls, max(1, batch // 10)))
        for key, vals in res.items():
            out[f"{key}_p50_us"] = statistics.median(v[0] for v in vals)
            out[f"{key}_p99_us"] = statistics.median(v[1] for v in vals)
        try:
            out.update(m4_report(build_m4(header.parent, t)))
        except ToolchainMissing as exc:
            out["m4_skipped"] = str(exc)
    try:
        out.update(pil_report(header.parent))
    except (ToolchainMissing, RuntimeError, OSError) as exc:
        out["pil_skipped"] = str(exc)
    out["onnx_over_c_step_p50"] = out["onnx_p50_us"] / out["c_step_p50_us"]
    out["onnx_over_c_step_p99"] = out["onnx_p99_us"] / out["c_step_p99_us"]
    return out


def pil_report(c_dir: Path) -> dict[str, Any]:
    """The firmware on the emulated Cortex-M4F: the bundled scenarios closed loop (PIL) and a cycles estimate."""
    from interfaces.pil.cost import estimate_cycles
    from interfaces.pil.device import QemuDevice, TwinDevice
    from interfaces.pil.firmware import build_firmware
    from interfaces.pil.loop import percentile, run_pil, sensor_frame
    from interfaces.replay import ReplaySource
    from runtime.scenarios import scenario_events

    fw = build_firmware(c_dir)
    events = scenario_events()
    with QemuDevice(fw.elf) as dev:
        res = run_pil(events, dev, TwinDevice(c_dir))
        cal = dev.calibration
    if res.device_error is not None:
        raise RuntimeError(f"PIL: {res.device_error}")
    insns = [cal.instructions(t) for t in res.ticks]
    source = ReplaySource(events[0])
    frames = [sensor_frame(source.read(), i) for i in range(PIL_TRACE_PERIODS)]  # the leader's row, held: steady
    est = estimate_cycles(fw.elf, set(fw.controller_functions), frames)
    return {"pil_steps": res.steps, "pil_mismatches": res.mismatches, "pil_max_abs_diff_mps2": res.max_abs_diff_mps2,
            "pil_instructions_per_step_p50": percentile(insns, 50), "pil_instructions_per_step_max": max(insns),
            "pil_stack_bytes_max": res.stack_bytes_max, "pil_flash_bytes": fw.flash_bytes,
            "pil_ram_bytes": fw.ram_bytes, "pil_stack_reserved_bytes": fw.stack_reserved_bytes,
            "pil_trace_periods": est.periods, "pil_trace_instructions_per_step": est.instructions_per_period,
            "pil_cycles_per_step_estimate": est.cycles_per_period, "pil_cycles_per_instruction": est.cycles_per_instruction,
            "pil_instruction_classes": est.by_class,
            "pil_step_us_estimate": {k: est.cycles_per_period / mhz for k, mhz in CORE_CLOCKS_MHZ.items()}}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench c", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--c-dir", type=Path, default=None,
                   help="folder with cf_controller.h/.c (default: the shipped model's, runtime/assets/c)")
    p.add_argument("--calls", type=int, default=1_000_000, help="C step calls per round (default 1000000)")
    p.add_argument("--batch", type=int, default=1000, help="calls per timed batch (default 1000)")
    p.add_argument("--onnx-calls", type=int, default=100_000,
                   help="onnxruntime act_one calls per round, in batches of --batch / 10 (default 100000)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds; medians reported (default 3)")
    p.add_argument("--json", type=Path, default=None, help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.calls < args.batch or args.batch < 10 or args.rounds < 1 or args.onnx_calls < args.batch // 10:
        print("cf-bench c: error: need --calls >= --batch >= 10, --rounds >= 1, --onnx-calls >= --batch / 10",
              file=sys.stderr)
        return 2
    check_outputs({"--json": args.json})
    from runtime.controllers.c_policy import CBuildError

    try:
        r = run_benchmark(args.c_dir, args.calls, args.batch, args.onnx_calls, args.rounds)
    except (CBuildError, RuntimeError) as exc:
        print(f"cf-bench c: error: {exc}", file=sys.stderr)
        return 2
    print(f"C controller {r['c_dir']} (model sha256 {r['model_sha256'][:16]}...), {r['calls']} calls per round in "
          f"batches of {r['batch']}, {r['rounds']} rounds (medians)")
    print(f"{'one-state call':<52}{'p50 us':>9}{'p99 us':>9}")
    for key, label in (("c_step", "C cf_controller_step (supervisor + policy)"),
                       ("c_step_no_envelope", "  the same, safety envelope off"),
                       ("c_policy", "C cf_policy_accel_mps2 (policy alone)"),
                       ("onnx", "onnxruntime OnnxPolicy.act_one (policy alone)")):
        print(f"{label:<52}{r[key + '_p50_us']:>9.3f}{r[key + '_p99_us']:>9.3f}")
    print(f"onnxruntime act_one / C step: p50 {r['onnx_over_c_step_p50']:.0f}x, p99 {r['onnx_over_c_step_p99']:.0f}x; "
          f"target C step p99 <= {TARGET_STEP_P99_US} us: {'met' if r['c_step_p99_us'] <= TARGET_STEP_P99_US else 'NOT met'}")
    if "m4_skipped" in r:
        print(f"Cortex-M4 sizes skipped: {r['m4_skipped']}")
    else:
        print(f"Cortex-M4F ({' '.join(M4_FLAGS)}): flash {r['m4_flash_bytes']} B (target <= {TARGET_FLASH_BYTES}), "
              f"RAM {r['m4_ram_bytes']} B = static {r['m4_static_ram_bytes']} + worst stack {r['m4_worst_stack_bytes']} "
              f"(target <= {TARGET_RAM_BYTES}); the caller's cf_state {r['cf_state_bytes']} B; "
              f"double-precision helpers: {r['m4_double_helpers'] or 'none'}")
    if "pil_skipped" in r:
        print(f"Cortex-M4F in the loop skipped: {r['pil_skipped']}")
    else:
        at = ", ".join(f"{us:.1f} us at {k}" for k, us in r["pil_step_us_estimate"].items())
        print(f"Cortex-M4F in the loop (cf-pil's firmware on QEMU mps2-an386, {r['pil_steps']} steps of the bundled "
              f"scenarios, {r['pil_mismatches']} commands differing from Python): instructions per step p50 "
              f"{r['pil_instructions_per_step_p50']:.0f}, max {r['pil_instructions_per_step_max']:.0f} (target max <= "
              f"{TARGET_INSTRUCTIONS_MAX}: {'met' if r['pil_instructions_per_step_max'] <= TARGET_INSTRUCTIONS_MAX else 'NOT met'}; "
              f"goal p50 <= {GOAL_INSTRUCTIONS_P50}: {'met' if r['pil_instructions_per_step_p50'] <= GOAL_INSTRUCTIONS_P50 else 'not met'}); "
              f"stack high-water {r['pil_stack_bytes_max']} B; firmware flash {r['pil_flash_bytes']} B, RAM "
              f"{r['pil_ram_bytes']} B (stack reserved {r['pil_stack_reserved_bytes']})")
        print(f"cycles estimate: {r['pil_cycles_per_step_estimate']:.0f} per step ({r['pil_cycles_per_instruction']:.2f} "
              f"per instruction; {r['pil_trace_periods']} traced periods, Cortex-M4 TRM timings, zero wait states): {at}")
    if args.json:
        write_json_atomic(args.json, r, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
