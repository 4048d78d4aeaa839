"""`cf-eval`: score the learned controller, the classical ones and the human drivers alike.

    cf-eval --json runs/eval.json --figures runs/eval --report runs/eval/report.md
    cf-eval --events my_events.csv --model my.onnx --controllers ddpg,mpc,human --json out.json

Every controller drives every event closed loop through ``runtime.simulation.rollout``
(the training kinematics, all events at once, deterministic), under the runtime's safety
envelope (``--envelope on``, the default; ``--envelope off`` scores the controllers alone),
and is scored by ``runtime.scoring.metrics.score``, the module that also scores the humans (their
recorded trajectories, ``Trajectories.human``). The JSON holds exactly
``{"events": N, "envelope": {...}, "plant": {...}, "controllers": {name: {METRIC: value}}}``
with the keys of ``EVAL_KEYS``; the report adds the paper's numbers beside ours, says where the learned
controller beats the classical ones and where it does not, and the MPC's solve times.

Errors (unreadable events, a model that does not load or fit, a bad option, an output
that cannot be written: checked before the rollouts) print one line on stderr and exit
with status 2; SIGTERM and SIGHUP stop it like Ctrl-C (``runtime.common.command_main``).
"""


from __future__ import annotations

import argparse
import sys
from pathlib import Path

from runtime.common.atomic import write_json_atomic
from runtime.common.command_main import UsageError, run_command
from runtime.common.output_paths import check_outputs
from runtime.controllers.onnx_policy import personality_model_path
from runtime.data.events import EventDataError, EventSet, load_events
from runtime.data.ngsim import DATA_DIR_ENV, default_event_files, require_event_files
from runtime.data.split import load_split, split_for
from runtime.plant import add_plant_arguments, plant_from_args
from runtime.safety.envelope import add_envelope_arguments, envelope_from_args
from runtime.scoring.reward import PERSONALITY_TARGET_GAP_S, personality_gaps_text
from train.evaluation.evaluate import DEFAULT_CONTROLLERS, HUMAN, evaluate, mpc_single_event_times_s

PROG = "cf-eval"
from train.evaluation.report import best_classical, num, pct, write_report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Score the DDPG controller, the classical baselines (IDM, calibrated IDM, linear ACC, MPC ACC) "
        "and the human drivers on the same events, closed loop with the training kinematics, and reproduce the "
        "paper's figures (Zhu et al. 2020).",
    )
    p.add_argument("--events", nargs="+", type=Path, metavar="FILE",
                   help=f"event files (.mat, .npy, .csv, .parquet). Default: the NGSIM files in the data folder "
                   f"(${DATA_DIR_ENV}, else ./data/ngsim)")
    p.add_argument("--model", type=Path, metavar="FILE.onnx",
                   help="the ONNX model run as 'ddpg' (default: the shipped runtime/assets/ddpg_default.onnx, or "
                        "with --personality that personality's shipped model)")
    p.add_argument("--personality", choices=PERSONALITY_TARGET_GAP_S,
                   help=f"a driving personality (target gaps: {personality_gaps_text()}): "
                        "'ddpg' runs its shipped model, and every controller is scored with its reward (the "
                        "headway mode at the target gap) and gains target_gap_s and "
                        "headway_within_0_5s_of_target_share in the JSON")
    p.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS), metavar="LIST",
                   help=f"comma-separated names, in table order (default {','.join(DEFAULT_CONTROLLERS)}); "
                   "'human' is the recorded drivers")
    p.add_argument("--split", choices=("test", "all"),
                   help="score the test split only, or all events (default: all with --events, else test)")
    p.add_argument("--split-file", type=Path, metavar="FILE",
                   help="train/test split JSON (default: the shipped split, or a seeded one for other events)")
    p.add_argument("--json", type=Path, required=True, metavar="OUT.json",
                   help='write {"events": N, "controllers": {name: {metric: value}}} here')
    p.add_argument("--figures", type=Path, metavar="DIR", help="write the paper's figures (PNG) into DIR")
    p.add_argument("--report", type=Path, metavar="FILE.md",
                   help="write a markdown report: table, paper's numbers beside ours, verdict, figures")
    p.add_argument("--run-dir", type=Path, metavar="runs/NAME",
                   help="a training run folder; its metrics.csv gives the reward-curve figure (needs --figures)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_envelope_arguments(p.add_argument_group("safety envelope (runtime.safety.envelope; the supervisor's rule)"))
    add_plant_arguments(p.add_argument_group("simulated car (runtime.plant; the defaults are the paper's ideal plant)"))
    return p


def _load(args) -> tuple[EventSet, str]:
    files = args.events or require_event_files()
    for f in files:
        if not Path(f).is_file():
            raise UsageError(f"--events: {f}: no such file")
    events = load_events(files)
    split = args.split or ("all" if args.events else "test")
    if split == "all":
        return events, "all events"
    s = split_for(events, args.split_file)
    if args.split_file is None and s.sha256 != load_split().sha256:
        print(f"{PROG}: note: the shipped split does not cover these events; using a new seeded 60/15/25 split "
              f"(seed 0) of them", file=sys.stderr)
    _, test = s.apply(events)
    if len(test) == 0:
        raise UsageError("--split test: no test events in these files")
    return test, f"test split {s.sha256[:12]}"


def _check_outputs(args, controllers: list[str]) -> None:
    """--json, --report and the figures in --figures: writable, and none of them an input."""
    from runtime.controllers.onnx_policy import default_model_path
    from train.evaluation.figures import FIGURE_FILES

    files = {"--json": args.json, "--report": args.report}
    if args.figures is not None:
        files.update({f"--figures ({name})": args.figures / name for name in FIGURE_FILES.values()})
    model = args.model or (default_model_path() if "ddpg" in controllers else None)
    metrics = args.run_dir / "metrics.csv" if args.run_dir is not None else None
    check_outputs(files, folders={"--figures": args.figures},
                  inputs={"--events": args.events or default_event_files(), "--model": model,
                          "--split-file": args.split_file, "--run-dir": metrics})


def parse_controllers(text: str) -> list[str]:
    from runtime.controllers import available_controllers

    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise UsageError("--controllers: give at least one name")
    known = set(available_controllers()) | {HUMAN}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(f"--controllers: unknown {', '.join(unknown)}; available: {', '.join(sorted(known))}")
    if len(set(names)) != len(names):
        raise UsageError("--controllers: a name is given twice")
    return names


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = "cf-eval " + " ".join(argv if argv is not None else sys.argv[1:])
    # ValueError: e.g. a run folder without a usable metrics.csv
    return run_command(PROG, lambda: _main(args, command), errors=(EventDataError, ValueError))


def _main(args, command: str) -> int:
    controllers = parse_controllers(args.controllers)
    if args.model is not None:
        if "ddpg" not in controllers:
            raise UsageError("--model is the 'ddpg' controller's model, but ddpg is not in --controllers")
        if not args.model.is_file():
            raise UsageError(f"--model: {args.model}: no such file")
    if args.run_dir is not None and args.figures is None:
        raise UsageError("--run-dir draws the reward curve, which needs --figures DIR")
    try:
        envelope, plant = envelope_from_args(args), plant_from_args(args)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    _check_outputs(args, controllers)
    events, split_desc = _load(args)
    model = args.model
    if args.personality and model is None and "ddpg" in controllers:
        model = personality_model_path(args.personality)
    ev = evaluate(events, controllers, model, progress=not args.no_progress, envelope=envelope, plant=plant,
                  personality=args.personality)
    figures: dict[str, Path] = {}
    if args.figures is not None:
        from train.evaluation.figures import write_figures

        names = [f"{Path(e.source).name} #{e.index}" for e in ev.events]
        figures = write_figures(ev.trajectories, args.figures, best_classical(ev.metrics), args.run_dir, names)
    body = ev.as_json()
    write_json_atomic(args.json, body, indent=1, allow_nan=False)
    if args.report is not None:
        single = mpc_single_event_times_s(ev.events[0]) if ev.mpc_solve_s else None
        write_report(args.report, ev, command, split_desc, figures, single, model)
    width = max(len(k) for k in body["controllers"])
    print(f"safety envelope {args.envelope}")
    print(f"{'controller':<{width}}  collisions  minTTC<5s  hw1-2s  |jerk|p99  reward  spacingRMSE  envelope")
    for name, x in body["controllers"].items():
        share = x["envelope_intervention_share"]
        print(f"{name:<{width}}  {x['collisions']:>10}  {pct(x['min_ttc_below_5s_share']):>9}  "
              f"{pct(x['headway_1_2s_share']):>6}  {num(x['jerk_abs_p99_mps3'], 2):>9}  "
              f"{num(x['mean_step_reward']):>6}  {num(x['spacing_rmse_m'], 2):>11}  "
              f"{'-' if share is None else pct(share, 2):>8}")
    print(f"wrote {args.json}" + (f", {args.report}" if args.report else "")
          + (f", {len(figures)} figures in {args.figures}" if figures else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
