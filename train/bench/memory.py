"""`cf-bench memory`: peak memory of cf-calibrate and cf-eval with one very long event added.

    cf-bench memory [--steps 100000] [--controllers idm,human] [--events FILE ...] [--json FILE]

Memory must grow with the data (the number of steps), not with
events x longest event. The benchmark writes one synthetic event of ``--steps`` steps
(a leader whose speed swings around 15 m/s, a follower that replays it 1.5 s later) as a
numeric .npy, and runs each command twice as its own OS process: on the shared NGSIM
events (or the ``--events`` files) alone, and on them plus the long event. Each process's peak resident set size
comes from the kernel (``os.wait4`` rusage ``ru_maxrss``), so the figures include the
interpreter, numpy, scipy and onnxruntime: compare the two rows of a command, and the
absolute figure against the 1 GiB goal.

The default controllers leave out the MPC (its batched QP over 1e5 steps takes hours,
a matter of time, not memory), ddpg and acc (they add time, not memory: every controller
is rolled out and scored one after the other); pass --controllers to add them. Figures
(--figures) are not drawn: they are a separate, optional step of cf-eval.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from runtime.common.atomic import write_json_atomic
from runtime.common.output_paths import check_outputs
from runtime.constants import DT_S

GOAL_BYTES = 1 << 30
"""The 557 events plus one 1e5-step event stay under 1 GiB: memory follows the steps, not events x longest event."""


def long_event(steps: int) -> np.ndarray:
    """A valid (steps, 4) event: the leader swings 15 +- 3 m/s over 60 s, the follower drives
    the leader's speed 1.5 s later, and the spacing follows the trapezoid rule from 30 m."""
    t_s = np.arange(steps + 15) * DT_S
    speed = 15.0 + 3.0 * np.sin(2 * np.pi * t_s / 60.0)
    leader, follower = speed[15:], speed[:-15]
    rel = leader - follower
    spacing = 30.0 + np.concatenate([[0.0], np.cumsum(0.5 * DT_S * (rel[:-1] + rel[1:]))])
    return np.column_stack([spacing, follower, rel, leader])


def peak_rss_bytes(cmd: list[str]) -> tuple[int, int]:
    """(exit status, peak RSS in bytes) of ``cmd`` run as its own process."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    err = proc.stderr.read().decode(errors="replace").strip() if proc.stderr else ""
    if proc.returncode != 0:
        print(f"  {' '.join(cmd[:1])}: exit {proc.returncode}: {err.splitlines()[-1] if err else ''}", file=sys.stderr)
    return proc.returncode, usage.ru_maxrss * 1024  # Linux reports KiB


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cf-bench memory", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=100_000, help="steps of the long event (default 100000)")
    p.add_argument("--controllers", default="idm,human", help="cf-eval --controllers (default idm,human)")
    p.add_argument("--events", nargs="+", type=Path, metavar="FILE",
                   help="the base events instead of the NGSIM files (any format cf-eval reads; a smoke test "
                        "passes a few bundled scenarios with --steps 300)")
    p.add_argument("--json", type=Path, metavar="FILE", help="also write the figures as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.steps < 2:
        print("cf-bench memory: --steps must be >= 2", file=sys.stderr)
        return 2
    missing = [str(f) for f in args.events or () if not f.is_file()]
    if missing:
        print(f"cf-bench memory: --events: no such file: {missing[0]}", file=sys.stderr)
        return 2
    check_outputs({"--json": args.json})
    from runtime.data.ngsim import require_event_files

    try:
        files = [str(f) for f in (args.events or require_event_files())]
    except FileNotFoundError as exc:
        print(f"cf-bench memory: {exc}", file=sys.stderr)
        return 2
    base = "NGSIM" if args.events is None else "--events"
    bin_dir = Path(sys.executable).parent
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        long_path = Path(tmp) / "long_event.npy"
        np.save(long_path, long_event(args.steps)[None], allow_pickle=False)
        commands = {
            "cf-calibrate": [str(bin_dir / "cf-calibrate"), "--events"],
            "cf-eval": [str(bin_dir / "cf-eval"), "--controllers", args.controllers, "--no-progress",
                        "--json", str(Path(tmp) / "eval.json"), "--events"],
        }
        for name, cmd in commands.items():
            for label, extra in ((base, []), (f"{base} + {args.steps}-step event", [str(long_path)])):
                print(f"running {name} on {label} ...", file=sys.stderr, flush=True)
                rc, peak = peak_rss_bytes([*cmd, *files, *extra])
                rows.append({"command": name, "events": label, "exit": rc, "peak_rss_bytes": peak})
    print(f"{'command':<13} {'events':<32} {'peak RSS':>10}  exit")
    for r in rows:
        print(f"{r['command']:<13} {r['events']:<32} {r['peak_rss_bytes'] / 2**20:>6.0f} MiB  {r['exit']}")
    for name in commands:
        base, big = (r["peak_rss_bytes"] for r in rows if r["command"] == name)
        verdict = "under" if big < GOAL_BYTES else "OVER"
        print(f"{name}: the long event adds {(big - base) / 2**20:.0f} MiB (x{big / base:.2f}); "
              f"{big / 2**20:.0f} MiB is {verdict} the 1 GiB goal")
    if args.json:
        write_json_atomic(args.json, {"steps": args.steps, "controllers": args.controllers, "rows": rows}, indent=1)
    return 0 if all(r["exit"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
