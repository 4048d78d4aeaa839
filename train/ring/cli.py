"""`cf-ring`: SUMO's ring road (Sugiyama 2008, Stern et al. 2018), all human and with our controller.

    cf-ring --controller ddpg --controlled 1 --json runs/ring.json --figure runs/ring.png
    cf-ring --controller acc --controlled 1 2 4 --sigma 1.0

Runs the all-human ring (22 cars on 260 m, SUMO's Krauss drivers with imperfection --sigma),
then the same ring, same seed, with each --controlled count of cars driven by the controller
(its actuator delay and lag as cf-platoon's, 0.2 s and 0.3 s by default, and the safety
envelope). Prints a table: the speed standard deviation of all cars, its change against the
all-human ring, the mean speed, the fuel of SUMO's emission model per car-km and collisions;
--json writes it, --figure draws every car's speed over time for each ring. Needs the sumo
extra (pip install -e '.[sumo]'). Bad input prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from runtime.common.atomic import write_json_atomic
from runtime.common.command_main import UsageError, run_command
from runtime.common.output_paths import check_outputs
from runtime.plant import PlantConfig
from runtime.platoon.simulator import envelope_for_plant
from runtime.safety.envelope import add_envelope_arguments, envelope_from_args
from train.evaluation.evaluate import make
from train.platoon.cli import PLATOON_PLANT

PROG = "cf-ring"


def build_parser() -> argparse.ArgumentParser:
    from interfaces import sumo_ring as R

    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default="ddpg", metavar="NAME", help="a registered controller (default ddpg)")
    p.add_argument("--model", type=Path, metavar="FILE.onnx", help="with --controller ddpg: this ONNX model")
    p.add_argument("--controlled", type=int, nargs="+", default=[1], metavar="K",
                   help="how many cars the controller drives, one ring per count (default 1)")
    p.add_argument("--vehicles", type=int, default=R.RING_VEHICLES, metavar="N", help="cars on the ring (default 22)")
    p.add_argument("--length-m", type=float, default=R.RING_LENGTH_M, metavar="X", help="ring length (default 260)")
    p.add_argument("--sigma", type=float, default=R.KRAUSS_SIGMA, metavar="X",
                   help=f"the human drivers' imperfection, Krauss sigma in [0, 1] (default {R.KRAUSS_SIGMA:g})")
    p.add_argument("--warmup-s", type=float, default=R.WARMUP_S, metavar="X",
                   help=f"all-human time before the controller takes over (default {R.WARMUP_S:g})")
    p.add_argument("--measure-s", type=float, default=R.MEASURE_S, metavar="X",
                   help=f"measurement time after it (default {R.MEASURE_S:g})")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="SUMO's random seed (default 0)")
    p.add_argument("--actuator-delay-s", type=float, default=PLATOON_PLANT.actuator_delay_s, metavar="X",
                   help=f"the controlled cars' actuator delay (default {PLATOON_PLANT.actuator_delay_s:g})")
    p.add_argument("--actuator-lag-s", type=float, default=PLATOON_PLANT.actuator_lag_s, metavar="X",
                   help=f"their first-order actuator lag (default {PLATOON_PLANT.actuator_lag_s:g})")
    add_envelope_arguments(p)
    p.add_argument("--json", type=Path, metavar="OUT", help="write the table as JSON here")
    p.add_argument("--figure", type=Path, metavar="OUT.png", help="draw every car's speed over time here")
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        import traci  # noqa: F401

        from interfaces import sumo_ring  # noqa: F401
    except ImportError:
        print(f"{PROG}: error: needs SUMO: pip install -e '.[sumo]' (eclipse-sumo and traci)", file=sys.stderr)
        return 2
    args = build_parser().parse_args(argv)
    return run_command(PROG, lambda: _main(args, f"{PROG} " + " ".join(argv if argv is not None else sys.argv[1:])),
                       errors=(ValueError,))


def _main(args, command: str) -> int:
    import dataclasses

    from interfaces.sumo_ring import RingConfig, run_ring

    check_outputs({"--json": args.json, "--figure": args.figure})
    if any(k < 1 for k in args.controlled):
        raise UsageError(f"--controlled: each count must be >= 1, got {args.controlled}")
    for flag, v in (("--actuator-delay-s", args.actuator_delay_s), ("--actuator-lag-s", args.actuator_lag_s)):
        if not (np.isfinite(v) and v >= 0):
            raise UsageError(f"{flag}: must be a number >= 0, got {v}")
    base = RingConfig(vehicles=args.vehicles, length_m=args.length_m, sigma=args.sigma, warmup_s=args.warmup_s,
                      measure_s=args.measure_s, seed=args.seed)
    if max(args.controlled) > base.vehicles:
        raise UsageError(f"--controlled: at most {base.vehicles} cars, got {max(args.controlled)}")
    plant = PlantConfig(actuator_delay_s=args.actuator_delay_s, actuator_lag_s=args.actuator_lag_s)
    envelope = envelope_from_args(args)
    envelope = envelope_for_plant(envelope, plant) if envelope.enabled else None
    controller = make(args.controller, args.model)
    runs = {"all human": run_ring(base)}
    for k in args.controlled:
        runs[f"{k} x {args.controller}"] = run_ring(dataclasses.replace(base, controlled=k), controller, plant,
                                                    envelope)
    human_std = runs["all human"].summary["speed_std_mps"]
    rows = []
    for name, r in runs.items():
        s = dict(r.summary, ring=name)
        s["speed_std_change"] = round(s["speed_std_mps"] / human_std - 1.0, 4) if human_std > 0 else None
        rows.append(s)
    lines = ["| ring | speed std (m/s) | change | mean speed (m/s) | fuel (g/km) | collisions (by ours) |",
             "|---|---|---|---|---|---|"]
    for s in rows:
        change = "" if s["speed_std_change"] is None or s["ring"] == "all human" else f"{100 * s['speed_std_change']:+.0f} %"
        lines.append(f"| {s['ring']} | {s['speed_std_mps']:.2f} | {change} | {s['mean_speed_mps']:.2f} | "
                     f"{s['fuel_g_per_km']} | {s['collisions']} ({s['collisions_by_controlled']}) |")
    print("\n".join(lines))
    if args.json:
        write_json_atomic(args.json, {"rings": rows, "command": command}, indent=1)
    if args.figure:
        from train.ring.figures import ring_figure

        ring_figure({name: r for name, r in runs.items()}, args.figure, base.dt_s)
    return 0
