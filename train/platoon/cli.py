"""`cf-platoon`: string stability of a controller, measured in a platoon of N followers.

    cf-platoon --controller ddpg --vehicles 8 --json runs/platoon.json
    cf-platoon --controller ddpg --personality aggressive --markdown platoon.md --figures runs/platoon
    cf-platoon --controller acc --actuator-delay-s 0.1 --actuator-lag-s 0.2 --disturbances dip,sine,ngsim

Every follower has its own controller state, its own simulated car (by default a 0.2 s actuator
delay and a 0.3 s first-order lag) and the shipped safety envelope, its response time covering
the car's delay and lag; all followers of all platoons step as one batch
(``runtime.platoon.simulator``). The disturbances (``runtime.platoon.disturbances``):

* dip: the leader, at 25 m/s, slows by 6 mph (2.7 m/s) at 1 m/s^2, holds 5 s and recovers
  (Gunter et al. 2020);
* sine: stepped sines at equilibria of 5-35 m/s, 0.05-3 rad/s: the car-to-car frequency
  response |Gamma_i(j w)| and its peak over vehicles, frequencies and equilibria;
* ngsim: recorded NGSIM leaders replayed at the head (needs the event files).

The measures and their sources: docs/string-stability.md. --json writes at least
collisions, dip_ratio_tail_over_head, l2_ratio_head_to_tail, max_vehicle_gain and the
per-vehicle dips; --markdown a table; --figures a space-time plot of the speeds in the dip
(space_time.png) and the gain per frequency (gain.png). Bad input prints one line and exits 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from runtime.common.atomic import write_json_atomic, write_text_atomic
from runtime.common.command_main import UsageError, run_command
from runtime.common.output_paths import check_outputs
from runtime.controllers.onnx_policy import personality_model_path
from runtime.data.events import LEADER_SPEED, EventDataError, load_events
from runtime.data.ngsim import default_event_files
from runtime.plant import PlantConfig, add_plant_arguments, plant_from_args
from runtime.platoon import disturbances as D
from runtime.platoon import experiments as X
from runtime.platoon.simulator import envelope_for_plant
from runtime.safety.envelope import add_envelope_arguments, envelope_from_args, envelope_summary
from runtime.scoring.reward import PERSONALITY_TARGET_GAP_S, personality_gaps_text
from train.evaluation.evaluate import make

PARAMS_CONTROLLERS: tuple[str, ...] = ("acc", "idm", "mpc")
"""The controllers whose parameters ``--params`` reads (``runtime.controllers.params``)."""

PROG = "cf-platoon"
PLATOON_PLANT = PlantConfig(actuator_delay_s=0.2, actuator_lag_s=0.3)
"""The simulated car of every follower: the delay and lag of the string-stability test bench."""
MAX_VEHICLES = 100
DISTURBANCES = ("dip", "sine", "ngsim")
DEFAULT_NGSIM_EVENTS = 20


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--controller", default="ddpg", metavar="NAME",
                   help="a registered controller (ddpg, acc, idm, idm-calibrated, mpc, ...; default ddpg)")
    p.add_argument("--personality", choices=PERSONALITY_TARGET_GAP_S,
                   help=f"with --controller ddpg: the shipped model of a driving personality (target gaps: "
                        f"{personality_gaps_text()})")
    p.add_argument("--model", type=Path, metavar="FILE.onnx", help="with --controller ddpg: this ONNX model")
    p.add_argument("--params", type=Path, metavar="FILE.json",
                   help="with --controller acc, idm or mpc: their parameters from this JSON file (the layout "
                        "cf-calibrate writes, or a flat object of fields, e.g. the ACC's closing_brake_gain_per_s)")
    p.add_argument("--vehicles", type=int, default=8, metavar="N",
                   help=f"followers behind the leader, 1 to {MAX_VEHICLES} (default 8)")
    p.add_argument("--disturbances", default="dip,sine", metavar="LIST",
                   help=f"comma-separated, of {','.join(DISTURBANCES)} (default dip,sine: what the certificate "
                        "needs; ngsim needs the event files)")
    p.add_argument("--dip-speed-mps", type=float, default=D.GUNTER_SPEED_MPS, metavar="X",
                   help=f"the leader's cruise speed before the dip (default {D.GUNTER_SPEED_MPS:g})")
    p.add_argument("--dip-mps", type=float, default=D.GUNTER_DIP_MPS, metavar="X",
                   help=f"how far the leader slows (default {D.GUNTER_DIP_MPS:.4g}: 6 mph)")
    p.add_argument("--dip-accel-mps2", type=float, default=D.DIP_ACCEL_MPS2, metavar="X",
                   help=f"the leader's braking into and acceleration out of the dip (default {D.DIP_ACCEL_MPS2:g})")
    p.add_argument("--dip-hold-s", type=float, default=D.DIP_HOLD_S, metavar="X",
                   help=f"how long the leader stays at the bottom of the dip (default {D.DIP_HOLD_S:g})")
    p.add_argument("--equilibria", default=",".join(f"{v:g}" for v in D.SWEEP_EQUILIBRIA_MPS), metavar="LIST",
                   help="comma-separated equilibrium speeds of the sine sweep in m/s (default: %(default)s)")
    p.add_argument("--events", nargs="+", type=Path, metavar="FILE",
                   help="event files whose leaders the ngsim disturbance replays (default: the NGSIM files in "
                        "./data/ngsim or $CF_DATA_DIR)")
    p.add_argument("--ngsim-events", type=int, default=DEFAULT_NGSIM_EVENTS, metavar="N",
                   help=f"replay the first N events' leaders (default {DEFAULT_NGSIM_EVENTS})")
    add_plant_arguments(p, PLATOON_PLANT)
    add_envelope_arguments(p)
    p.add_argument("--json", type=Path, metavar="OUT", help="write the measures as JSON here")
    p.add_argument("--markdown", type=Path, metavar="OUT", help="write the table as markdown here")
    p.add_argument("--figures", type=Path, metavar="DIR", help="write space_time.png and gain.png into this folder")
    return p


def _with_params(name: str, path: Path):
    """acc, idm or mpc with the parameters of a JSON file; a file that is not one is a usage error."""
    from runtime.controllers import make_controller

    try:
        return make_controller(name, model_path=str(path))
    except ValueError as exc:
        raise UsageError(f"--params: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    command = f"{PROG} " + " ".join(argv if argv is not None else sys.argv[1:])
    return run_command(PROG, lambda: _main(args, command), errors=(EventDataError, ValueError))


def _floats(text: str, option: str) -> tuple[float, ...]:
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"{option}: not a comma-separated list of numbers: {text!r}") from None
    if not values or not all(np.isfinite(v) and v > 0 for v in values):
        raise UsageError(f"{option}: need one or more numbers > 0, got {text!r}")
    return values


def _check(args) -> tuple[list[str], tuple[float, ...]]:
    if not 1 <= args.vehicles <= MAX_VEHICLES:
        raise UsageError(f"--vehicles: must be 1 to {MAX_VEHICLES}, got {args.vehicles}")
    chosen = [d.strip() for d in args.disturbances.split(",") if d.strip()]
    unknown = [d for d in chosen if d not in DISTURBANCES]
    if unknown or not chosen:
        raise UsageError(f"--disturbances: unknown {','.join(unknown) or '(none given)'}; choose from "
                         f"{','.join(DISTURBANCES)}")
    if (args.personality or args.model) and args.controller != "ddpg":
        raise UsageError("--personality and --model choose the ddpg controller's model: use them with "
                         "--controller ddpg")
    if args.personality and args.model:
        raise UsageError("--personality and --model both choose the model: give one")
    if args.params is not None and args.controller not in PARAMS_CONTROLLERS:
        raise UsageError(f"--params: only with --controller {', '.join(PARAMS_CONTROLLERS)}")
    for option, path in (("--model", args.model), ("--params", args.params)):
        if path is not None and not path.is_file():
            raise UsageError(f"{option}: {path}: no such file")
    if args.ngsim_events < 1:
        raise UsageError(f"--ngsim-events: must be >= 1, got {args.ngsim_events}")
    check_outputs({"--json": args.json, "--markdown": args.markdown}, folders={"--figures": args.figures})
    return chosen, _floats(args.equilibria, "--equilibria")


def _leaders(args) -> list[np.ndarray]:
    files = args.events or default_event_files()
    if not files:
        raise UsageError("--disturbances ngsim: no event files (pass --events FILE or put the NGSIM files in "
                         "./data/ngsim; cf-data fetches them)")
    events = list(load_events(files))[: args.ngsim_events]
    return [e.matrix[:, LEADER_SPEED] for e in events]


def _main(args, command: str) -> int:
    from runtime.controllers import available_controllers

    chosen, equilibria = _check(args)
    if args.controller not in available_controllers():
        raise UsageError(f"--controller: unknown {args.controller!r}; choose from {', '.join(available_controllers())}")
    try:
        plant, envelope = plant_from_args(args), envelope_from_args(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    envelope = envelope_for_plant(envelope, plant) if envelope.enabled else None
    model = personality_model_path(args.personality) if args.personality else args.model
    controller = make(args.controller, model) if args.params is None else _with_params(args.controller, args.params)
    results: dict[str, X.Experiment] = {}
    if "dip" in chosen:
        results["dip"] = X.dip(controller, args.vehicles, plant, envelope, args.dip_speed_mps, args.dip_mps,
                               args.dip_accel_mps2, args.dip_hold_s)
    if "sine" in chosen:
        results["sine"] = X.sweep(controller, args.vehicles, plant, envelope, equilibria)
    if "ngsim" in chosen:
        results["ngsim"] = X.replay(controller, args.vehicles, plant, envelope, _leaders(args))
    summary = _summary(args, command, plant, envelope, results)
    table = markdown(summary)
    print(table, end="")
    if args.json:
        write_json_atomic(args.json, summary, indent=1)
    if args.markdown:
        write_text_atomic(args.markdown, table)
    if args.figures:
        from train.platoon.figures import gain_figure, space_time_figure

        args.figures.mkdir(parents=True, exist_ok=True)
        if "dip" in results:
            space_time_figure(results["dip"].run, args.figures / "space_time.png", _label(args))
        if "sine" in results:
            gain_figure(results["sine"].extra, args.figures / "gain.png", _label(args))
    return 0


def _label(args) -> str:
    name = args.controller + (f" ({args.personality})" if args.personality else "")
    return name + (f" {args.model.name}" if args.model else "")


def _summary(args, command: str, plant: PlantConfig, envelope, results: dict[str, X.Experiment]) -> dict[str, Any]:
    """The JSON: the certificate's keys at the top, each experiment's measures under its name."""
    out: dict[str, Any] = {"controller": _label(args), "vehicles": args.vehicles,
                           "collisions": int(sum(r.summary["collisions"] for r in results.values()))}
    if "dip" in results:
        dip = results["dip"].summary
        out |= {k: dip[k] for k in ("dip_ratio_tail_over_head", "l2_ratio_head_to_tail", "dips_mps")}
    if "sine" in results:
        out["max_vehicle_gain"] = results["sine"].summary["max_vehicle_gain"]
    out |= {name: r.summary for name, r in results.items()}
    out["plant"] = {"actuator_delay_s": plant.actuator_delay_s, "actuator_lag_s": plant.actuator_lag_s,
                    "sensor_delay_s": plant.sensor_delay_s, "gap_noise_m": plant.gap_noise_m,
                    "relative_speed_noise_mps": plant.relative_speed_noise_mps}
    out["envelope"] = envelope_summary(envelope) if envelope is not None else {"enabled": False}
    out["command"] = command
    return out


def _fmt(x: Any) -> str:
    return "n/a" if x is None else f"{x:.3g}" if isinstance(x, float) else str(x)


def markdown(summary: dict[str, Any]) -> str:
    """The measures as a markdown table (one row for this controller), then the per-vehicle dips."""
    keys = ("collisions", "dip_ratio_tail_over_head", "l2_ratio_head_to_tail", "max_vehicle_gain")
    dip = summary.get("dip", {})
    row = [summary["controller"], *(_fmt(summary.get(k)) for k in keys), _fmt(dip.get("dip_max_growth"))]
    lines = ["| controller | collisions | dip tail/head | L2 tail/head | max vehicle gain | largest dip growth |",
             "|---|---|---|---|---|---|", "| " + " | ".join(row) + " |", ""]
    if dip:
        lines.append("speed dips down the platoon, m/s (leader first): "
                     + ", ".join(f"{d:.2f}" for d in dip["dips_mps"]))
    sine = summary.get("sine")
    if sine:
        lines.append("peak gain per equilibrium: " + ", ".join(
            f"{v:g} m/s {_fmt(g)}" for v, g in zip(sine["equilibria_mps"], sine["peak_gain_per_equilibrium"]))
            + (f" (no equilibrium at {', '.join(f'{v:g}' for v in sine['no_equilibrium_at_mps'])} m/s)"
               if sine["no_equilibrium_at_mps"] else ""))
    ngsim = summary.get("ngsim")
    if ngsim:
        lines.append(f"NGSIM leaders ({ngsim['events']} events): L2 tail/head median "
                     f"{_fmt(ngsim['l2_ratio_head_to_tail_median'])}, max {_fmt(ngsim['l2_ratio_head_to_tail_max'])}")
    return "\n".join(lines) + "\n"
