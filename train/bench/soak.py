"""`cf-bench soak`: simulated driving over the CAN path for hours, as fast as possible.

The runtime loop (controller ``--controller``, the shipped ONNX policy by default, and the
supervisor) drives the vehicle simulator over python-can's virtual bus, both in this
process, like ``cf-runtime --source CH --can-interface virtual --with-vehicle-sim --fast``:
every frame goes through the codec, the CRC, the counters and the receiver's checks. The
events (``runtime.data.selection``: NGSIM, else the bundled scenarios) are driven one after
the other, over again, until ``--steps`` (default 864,000 = 24 h at 10 Hz).

It reports, and exits 1 unless both hold:

* **missed steps**: periods without a fresh sensor frame, frames lost, frames rejected,
  commands the vehicle did not accept (the last command of the run is sent after the
  vehicle's last step and is not counted) -- the goal is 0;
* **memory**: the process's resident memory (``/proc/self/statm``) after ``--warmup`` steps
  and its largest growth beyond that, sampled every ``--sample-every`` steps -- the goal is
  at most 1 MiB.

``make soak`` runs one hour of it (36,000 steps).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from runtime.common.atomic import write_json_atomic

DAY_STEPS = 864_000
"""24 h at 10 Hz."""
GOAL_GROWTH_BYTES = 1 << 20


def rss_bytes() -> int:
    """Resident memory of this process."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def soak(steps: int, controller_name: str, warmup: int, sample_every: int, rrd: Path | None,
         progress: bool = True) -> dict[str, Any]:
    from tqdm import tqdm

    from interfaces.can.source import CanSource
    from interfaces.can.vehicle_sim import VehicleSim
    from runtime.controllers import make_controller
    from runtime.data.selection import choose_events
    from runtime.loop import Loop

    choice = choose_events(None)
    events = choice.events
    rows = sum(e.steps for e in events)
    laps = steps // rows + 1
    log = None
    if rrd is not None:
        from runtime.rerun_log import RerunLog, RerunOptions

        log = RerunLog(RerunOptions(rrd_path=rrd))
    loop = Loop(make_controller(controller_name), log=log)
    channel = f"cf_soak_{os.getpid()}"
    sim = VehicleSim(channel, "virtual", events * laps, None, period_s=loop.dt_s)
    src = CanSource(channel, "virtual", period_s=loop.dt_s)
    samples: list[tuple[int, int]] = []
    bar = tqdm(total=steps, unit="step", desc="soak", disable=not progress, mininterval=1.0)

    def on_step(n: int) -> None:
        if n % sample_every == 0 or n == warmup:
            samples.append((n, rss_bytes()))
        if n % 1000 == 0:
            bar.update(1000)

    t0 = time.perf_counter()
    try:
        loop.run(src, max_steps=steps, peers=[sim], on_step=on_step)
    finally:
        wall = time.perf_counter() - t0
        bar.close()
        src.close()
        sim.close()
        if log is not None:
            log.close()
    s = loop.summary()
    base = next((rss for n, rss in samples if n == warmup), None)
    after = [rss for n, rss in samples if n >= warmup]
    rx = src.counts
    events_started = sim.event_number + 1
    return {
        "steps": s["steps"],
        "sim_time_h": round(s["steps"] * loop.dt_s / 3600, 3),
        "wall_s": round(wall, 1),
        "steps_per_s": round(s["steps"] / wall, 1),
        "events": choice.description,
        "events_driven": events_started,
        "not_fresh_steps": s["not_fresh_steps"],
        "rx_frames_lost": rx.frames_lost,
        "rx_rejected": rx.rejected,
        "rx_max_accepted_age_ms": round(src.max_accepted_age_s * 1e3, 3),
        "commands_not_accepted": sim.steps - 1 - sim.command_counts.accepted,
        "vehicle_command_rejects": {k: v for k, v in sim.command_counts.as_dict().items()
                                    if v and k not in ("frames", "accepted", "periods")},
        "interventions": s["interventions"],
        "source_errors": s["source_errors"],
        "collisions": s["collisions"],
        "rss_at_warmup_mib": None if base is None else round(base / 2**20, 3),
        "rss_growth_after_warmup_bytes": None if base is None else max(after) - base,
        "rss_samples": samples,
        "compute_p99_ms": s["compute_p99_ms"],
        "controller": controller_name,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=DAY_STEPS,
                   help=f"steps to drive (default {DAY_STEPS}: 24 h of simulated driving at 10 Hz)")
    p.add_argument("--warmup", type=int, default=20_000,
                   help="steps before memory is measured (caches, the first events; default 20000)")
    p.add_argument("--sample-every", type=int, default=10_000, help="memory sample interval in steps (default 10000)")
    p.add_argument("--controller", default="ddpg", help="controller (default ddpg, the shipped ONNX model)")
    p.add_argument("--rrd", metavar="FILE", help="also log to Rerun into FILE (large: about 1 GB per day)")
    p.add_argument("--json", metavar="FILE", help="write the figures as JSON here (atomically)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    if args.steps < 1 or not 0 < args.warmup < args.steps or args.sample_every < 1:
        print("cf-bench soak: error: need --steps > --warmup > 0 and --sample-every > 0", file=sys.stderr)
        return 2
    r = soak(args.steps, args.controller, args.warmup, args.sample_every, Path(args.rrd) if args.rrd else None,
             progress=not args.no_progress)
    r.update(python=platform.python_version(), cpu_count=os.cpu_count(),
             loadavg_1m_after=round(os.getloadavg()[0], 2))
    missed = r["not_fresh_steps"] + r["rx_frames_lost"] + r["rx_rejected"] + r["commands_not_accepted"]
    growth = r["rss_growth_after_warmup_bytes"]
    print(f"steps {r['steps']} ({r['sim_time_h']} h simulated) in {r['wall_s']} s, {r['steps_per_s']} steps/s, "
          f"{r['events_driven']} events ({r['events']})")
    print(f"missed steps: {missed} (not fresh {r['not_fresh_steps']}, lost {r['rx_frames_lost']}, rejected "
          f"{r['rx_rejected']}, commands not accepted {r['commands_not_accepted']}); oldest frame accepted "
          f"{r['rx_max_accepted_age_ms']} ms; collisions {r['collisions']}")
    print(f"resident memory {r['rss_at_warmup_mib']} MiB after {args.warmup} steps, growth after that "
          f"{growth} bytes (goal <= {GOAL_GROWTH_BYTES})")
    if args.json:
        write_json_atomic(Path(args.json), r, indent=2)
    return 0 if missed == 0 and growth is not None and growth <= GOAL_GROWTH_BYTES else 1


if __name__ == "__main__":
    sys.exit(main())
