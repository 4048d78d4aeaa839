"""`cf-bench runtime`: the 10 Hz loop's timing on the virtual CAN bus, and replay throughput.

1. Real time: ``--seconds`` (60) of the loop at 10 Hz over python-can's virtual bus, with
   the vehicle simulator stepped in the same process and Rerun logging on (to a file),
   controller ``--controller`` (ddpg: the shipped ONNX model). Reports the period jitter
   |actual period - 100 ms| p50/p99/max, the step compute time (read + controller +
   supervisor + send) p50/p99/max, the controller call alone, and overruns.
2. As fast as possible: closed-loop replay of ``--replay-steps`` steps (NGSIM events, or
   the bundled scenarios without them), Rerun logging on: steps per second.

Targets: jitter p99 <= 1 ms, compute p99 <= 1 ms, 0 overruns. The figures
depend on the machine and its load; the JSON records the load average next to them.

``--stress N`` keeps N CPUs busy during the real-time part: N processes that spin at normal
priority (both cores of a 2-core machine busy, with and without ``--rt-priority``): a controller on
a vehicle shares its CPU, and its deadline must hold then too.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from runtime.common.atomic import write_json_atomic
from runtime.common.output_paths import check_outputs

TARGETS = {"period_jitter_p99_ms": 1.0, "compute_p99_ms": 1.0, "overruns": 0}


def _events() -> tuple[list, str]:
    from runtime.data.selection import choose_events

    choice = choose_events(None)
    return choice.events, choice.description


SPIN = ("import os\n"
        "if hasattr(os, 'sched_setscheduler'):\n"  # never inherit the benchmark's SCHED_FIFO: a spinning
        "    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"  # real-time task starves the machine
        "while True:\n"
        "    pass\n")
"""What each stress process runs: a busy loop at normal priority."""


@contextmanager
def stress(n: int) -> Iterator[None]:
    """``n`` processes spinning at normal priority for the duration of the block."""
    procs = [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(n)]
    try:
        yield
    finally:
        for proc in procs:
            proc.kill()
            proc.wait(5)


def bench_realtime(seconds: float, controller_name: str, rrd: Path, events: list) -> dict[str, Any]:
    from interfaces.can.source import CanSource
    from interfaces.can.vehicle_sim import VehicleSim
    from runtime.controllers import make_controller
    from runtime.loop import Loop
    from runtime.rerun_log import RerunLog, RerunOptions

    controller = make_controller(controller_name)
    log = RerunLog(RerunOptions(rrd_path=rrd))
    loop = Loop(controller, realtime=True, log=log)
    channel = f"cf_bench_{os.getpid()}"
    steps = int(round(seconds / loop.dt_s))
    sim = VehicleSim(channel, "virtual", events, None, period_s=loop.dt_s)
    try:
        with CanSource(channel, "virtual", period_s=loop.dt_s) as src:
            loop.run(src, max_steps=steps, peers=[sim], stop=lambda: sim.finished)
            can_counts = src.summary()
    finally:
        sim.close()
        log.close()
    s = loop.summary()
    s["can"] = can_counts
    return s


def bench_replay(max_steps: int, controller_name: str, rrd: Path, events: list) -> dict[str, Any]:
    from interfaces.replay import ReplaySource
    from runtime.controllers import make_controller
    from runtime.loop import Loop
    from runtime.rerun_log import RerunLog, RerunOptions

    log = RerunLog(RerunOptions(rrd_path=rrd))
    loop = Loop(make_controller(controller_name), log=log)
    t0 = time.perf_counter()
    for ev in events:
        if loop.steps >= max_steps:
            break
        with ReplaySource(ev) as src:
            loop.run(src, max_steps=max_steps - loop.steps)
    log.close()  # the batches still buffered are part of the cost
    wall = time.perf_counter() - t0
    s = loop.summary()
    s["replay_wall_s"] = round(wall, 3)
    s["replay_steps_per_s"] = round(loop.steps / wall, 1)
    return s


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench runtime", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0,
                   help="real-time part: seconds of 10 Hz loop on the virtual bus (default 60)")
    p.add_argument("--replay-steps", type=int, default=20000,
                   help="as-fast-as-possible part: replay steps to time (default 20000)")
    p.add_argument("--controller", default="ddpg", help="controller to run (default ddpg, the shipped ONNX model)")
    p.add_argument("--rt-priority", type=int, metavar="P",
                   help="run the real-time part under SCHED_FIFO priority P (needs CAP_SYS_NICE; default: normal)")
    p.add_argument("--stress", type=int, default=0, metavar="N",
                   help="keep N CPUs busy during the real-time part (N spinning processes; default 0)")
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON here (atomically)")
    p.add_argument("--rrd-dir", metavar="DIR",
                   help="keep the two Rerun recordings here (default: a temporary folder, deleted)")
    args = p.parse_args(argv)
    if not args.seconds > 0 or args.replay_steps < 1 or args.stress < 0:
        print("cf-bench runtime: error: --seconds and --replay-steps must be positive, --stress >= 0",
              file=sys.stderr)
        return 2
    check_outputs({"--json": args.json}, folders={"--rrd-dir": args.rrd_dir})
    events, what = _events()
    if args.rt_priority is not None:
        from runtime.ratekeeper import set_realtime_priority

        try:
            set_realtime_priority(args.rt_priority)
        except (ValueError, OSError) as exc:
            print(f"cf-bench runtime: error: --rt-priority: {exc}", file=sys.stderr)
            return 2
    with tempfile.TemporaryDirectory(prefix="cf_bench_runtime_") as tmp:
        out_dir = Path(args.rrd_dir) if args.rrd_dir else Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        load_before = os.getloadavg()
        print(f"real time: {args.seconds:g} s at 10 Hz on the virtual CAN bus, vehicle sim in-process, "
              f"Rerun on, controller {args.controller}, events {what}, {args.stress} CPUs kept busy ...",
              file=sys.stderr)
        with stress(args.stress):
            load_stressed = os.getloadavg()
            rt = bench_realtime(args.seconds, args.controller, out_dir / "realtime.rrd", events)
            load_stressed = max(load_stressed[0], os.getloadavg()[0])
        if args.rt_priority is not None:  # the CPU-bound replay part must not hog a core under SCHED_FIFO
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        print(f"as fast as possible: {args.replay_steps} replay steps, Rerun on ...", file=sys.stderr)
        rp = bench_replay(args.replay_steps, args.controller, out_dir / "replay.rrd", events)
        load_after = os.getloadavg()
    result: dict[str, Any] = {
        "period_jitter_p50_ms": rt["period_jitter_p50_ms"],
        "period_jitter_p99_ms": rt["period_jitter_p99_ms"],
        "period_jitter_max_ms": rt["period_jitter_max_ms"],
        "wake_lag_p99_ms": rt["wake_lag_p99_ms"],
        "compute_p50_ms": rt["compute_p50_ms"],
        "compute_p99_ms": rt["compute_p99_ms"],
        "compute_max_ms": rt["compute_max_ms"],
        "controller_p50_ms": rt["controller_p50_ms"],
        "controller_p99_ms": rt["controller_p99_ms"],
        "overruns": rt["overruns"],
        "realtime_steps": rt["steps"],
        "realtime_interventions": rt["interventions"],
        "replay_steps_per_s": rp["replay_steps_per_s"],
        "replay_steps": rp["steps"],
        "replay_compute_p99_ms": rp["compute_p99_ms"],
        "controller": args.controller,
        "rt_priority": args.rt_priority,
        "stress_processes": args.stress,
        "loadavg_1m_during_realtime": round(load_stressed, 2),
        "events": what,
        "loadavg_1m_before_after": [round(load_before[0], 2), round(load_after[0], 2)],
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "machine": platform.machine(),
    }
    print(f"\nperiod jitter p50/p99/max : {result['period_jitter_p50_ms']} / {result['period_jitter_p99_ms']} / "
          f"{result['period_jitter_max_ms']} ms   (target p99 <= {TARGETS['period_jitter_p99_ms']} ms: "
          f"{result['period_jitter_p99_ms'] / TARGETS['period_jitter_p99_ms']:.2f}x of budget)")
    print(f"step compute p50/p99/max  : {result['compute_p50_ms']} / {result['compute_p99_ms']} / "
          f"{result['compute_max_ms']} ms   (target p99 <= {TARGETS['compute_p99_ms']} ms: "
          f"{result['compute_p99_ms'] / TARGETS['compute_p99_ms']:.2f}x of budget)")
    print(f"controller call p50/p99   : {result['controller_p50_ms']} / {result['controller_p99_ms']} ms")
    print(f"overruns                  : {result['overruns']} of {result['realtime_steps']} steps (target 0)")
    print(f"replay, as fast as possible: {result['replay_steps_per_s']} steps/s "
          f"({result['replay_steps_per_s'] / 10:.0f}x real time)")
    print(f"load average (1 min) before/after: {result['loadavg_1m_before_after']} on {result['cpu_count']} CPUs")
    if args.json:
        write_json_atomic(Path(args.json), result, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
