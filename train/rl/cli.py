"""`cf-train`: train DDPG velocity controllers on the NGSIM events, as a population.

    cf-train --preset default --out runs/default                       # one agent, seed 1
    cf-train --preset default --out runs/pop --seed 1 2 3 4 5 --personality paper relaxed standard aggressive
    cf-train --preset paper --out runs/paper --select-on test          # Table I, the paper's selection
    cf-train --out runs/pop --resume                                   # after Ctrl-C: from the last finished episode

Every field of the training config (train/rl/config.py) is an option below, its help the
field's docstring. A field given several values trains one agent per combination, all in
one population, in lockstep (seed, personality, learning rates, reward weights, noise ...);
the fields that fix tensor shapes or the shared schedule take one value.

The model is selected on the validation split; the test split is scored once, at the end.
The run folder (train/rl/run_folder.py) gets population.json, run.json, split.json,
metrics.csv (one row per agent per evaluation), timing.csv, state.pt (for --resume),
summary.json and reward_curve.png (a line per agent), and per agent (RUN itself for one
agent, else RUN/agents/NAME) config.json, split.json, metrics.csv, best.pt and last.pt,
which `cf-export --checkpoint AGENT/best.pt` reads.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import typing
from pathlib import Path
from typing import Any

from runtime.common.atomic import write_text_atomic
from runtime.common.output_paths import check_outputs
from train.rl.config import PRESETS, STRUCTURAL, TrainConfig, dumps, field_docs, preset

EXIT_BAD_INPUT = 2


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _parse_bool(text: str) -> bool:
    value = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}.get(text.lower())
    if value is None:
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return value


def _field_type(f: dataclasses.Field) -> tuple[Any, int | str]:
    """(argparse type, nargs) of a TrainConfig field."""
    hint = typing.get_type_hints(TrainConfig)[f.name]
    if typing.get_origin(hint) is tuple:
        return float, len(typing.get_args(hint))
    kind = {bool: _parse_bool, int: int, float: float, str: str}[hint]
    return kind, 1 if f.name in STRUCTURAL else "+"


def field_help(name: str) -> str:
    """A field's help: its docstring, whether it may vary per agent, and the presets' values."""
    paper = getattr(PRESETS["paper"], name)
    others = [f"{p} {_show(getattr(c, name))}" for p, c in PRESETS.items() if getattr(c, name) != paper]
    shared = "one value for all agents" if name in STRUCTURAL else "one or more values (one agent per combination)"
    values = f"paper {_show(paper)}" + (f"; {', '.join(others)}" if others else "; the same in every preset")
    return f"{field_docs()[name]} [{shared}; {values}]".replace("%", "%%")


def _show(value: Any) -> str:
    return " ".join(map(str, value)) if isinstance(value, tuple) else str(value)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cf-train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    run = p.add_argument_group("the run")
    run.add_argument("--preset", choices=list(PRESETS), nargs="+", default=["paper"],
                     help="the config every agent starts from (train/rl/config.py): 'paper' is Table I exactly; the "
                          "others list their deviations there. Several presets: the agents of each, in one "
                          "population (they must agree on the fields that take one value). Default: paper")
    run.add_argument("--out", required=True, type=Path, help="run folder to create (or to continue with --resume)")
    run.add_argument("--events", nargs="+", type=Path, default=None, metavar="FILE",
                     help="event files (.mat/.npy/.csv/.parquet); default: the NGSIM files in data/ngsim or "
                          "$CF_DATA_DIR")
    run.add_argument("--split", type=Path, default=None, metavar="FILE",
                     help="train/validation/test split JSON (event hashes); default: the shipped NGSIM split when it "
                          "covers the events, else a new seeded 60/15/25 split")
    run.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                     help="where the networks and replay memories live (default cpu)")
    run.add_argument("--resume", action="store_true",
                     help="continue the run in --out from its last finished episode (its population.json is used; "
                          "only --episodes may be given, as the new total)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    cfg = p.add_argument_group("training config (train/rl/config.py TrainConfig; default: the preset's value)")
    for f in dataclasses.fields(TrainConfig):
        kind, nargs = _field_type(f)
        cfg.add_argument(_flag(f.name), type=kind, nargs=None if nargs == 1 else nargs, default=None,
                         metavar=f.name.upper(), help=field_help(f.name))
    return p


def _error(msg: str) -> int:
    print(f"cf-train: error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _overrides(args: argparse.Namespace) -> dict[str, list]:
    """Config fields given on the command line, each as a list of values."""
    out = {}
    for f in dataclasses.fields(TrainConfig):
        value = getattr(args, f.name)
        if value is not None:
            out[f.name] = [tuple(value)] if isinstance(value, list) and f.type.startswith("tuple") else \
                (value if isinstance(value, list) else [value])
    return out


def main(argv: list[str] | None = None) -> int:
    """Errors (bad input, a corrupt checkpoint or state.pt, an output that cannot be written) are
    one line and status 2; SIGTERM and SIGHUP stop the run like Ctrl-C (``runtime.common.command_main``)."""
    args = build_parser().parse_args(argv)
    from runtime.common.command_main import run_command
    from runtime.data import EventDataError
    from train.rl.checkpoint import CheckpointError

    return run_command("cf-train", lambda: _main(args, argv), errors=(CheckpointError, EventDataError))


def _main(args: argparse.Namespace, argv: list[str] | None) -> int:
    # Import the heavy parts after --help has been answered.
    import torch

    from runtime.data import EventDataError, load_events
    from runtime.data.ngsim import require_event_files
    from runtime.data.split import load_split, split_for
    from train.rl import training_loop as loop
    from train.rl.population import Population
    from train.rl.run_folder import POPULATION_FILE, RUN_FILE, SPLIT_FILE, STATE_FILE, RunFolder

    # Two cores: one thread avoids oversubscription; the nets are far too small to gain from more.
    torch.set_num_threads(1)
    if args.device == "cuda" and not torch.cuda.is_available():
        return _error("--device cuda: no CUDA device is available to torch here")
    out: Path = args.out
    overrides = _overrides(args)
    check_outputs(folders={"--out": out})
    try:
        if args.resume:
            if not (out / POPULATION_FILE).is_file() or not (out / STATE_FILE).is_file():
                return _error(f"{out}: nothing to resume (needs {POPULATION_FILE} and {STATE_FILE})")
            if set(overrides) - {"episodes"}:
                return _error("--resume keeps the run's config; only --episodes may be given")
            population = RunFolder.read_population(out)
            if "episodes" in overrides:
                population = Population(tuple(dataclasses.replace(c, episodes=overrides["episodes"][0])
                                              for c in population.configs), population.names, population.presets)
            split = load_split(out / SPLIT_FILE)
            run_info = json.loads((out / RUN_FILE).read_text(encoding="utf-8"))
            files = args.events or [Path(f) for f in run_info["event_files"]]
        else:
            if (out / STATE_FILE).exists():
                return _error(f"{out}: already holds a run; use --resume to continue it or choose another --out")
            if "test" in overrides.get("select_on", []) and args.preset != ["paper"]:
                return _error("--select-on test is the paper's protocol: it is offered with --preset paper only")
            population = Population.grid({name: preset(name) for name in dict.fromkeys(args.preset)}, overrides)
            split = None
            files = args.events or require_event_files()
        for f in files:
            if not Path(f).is_file():
                return _error(f"{f}: no such event file")
        events = load_events(files)
        if split is None:
            split = (load_split(args.split) if args.split else split_for(events)).restricted_to(events)
        parts = loop.SplitEvents(*(list(split.part(events, name)) for name in ("train", "validation", "test")))
        if any(len(getattr(split, name)) != len(getattr(parts, name)) for name in loop.SplitEvents._fields):
            return _error(f"{out / SPLIT_FILE}: the event files lack some of the run's events; pass them with --events")
    except (EventDataError, FileNotFoundError, ValueError, KeyError, TypeError) as exc:
        return _error(str(exc).strip("'\""))
    if not parts.train or not parts.test:
        return _error("the split leaves no training or no test events for these files")
    if not parts.validation and population.configs[0].select_on == "validation":
        return _error("the split has no validation events to select on (too few events, or a 70/30 split file)")

    run = RunFolder(out, population)
    run_info = {"preset": " ".join(args.preset), "event_files": [str(Path(f).resolve()) for f in files],
                "argv": list(sys.argv[1:] if argv is None else argv)}
    if args.resume and "episodes" in overrides:
        write_text_atomic(out / POPULATION_FILE, json.dumps(population.to_json(), indent=1) + "\n")
        for k, d in enumerate(run.agent_dirs()):
            write_text_atomic(d / "config.json", dumps(population.configs[k]))
    cfg = population.configs[0]
    print(f"cf-train: {population.k} agent(s) ({', '.join(population.names[:6])}{' ...' if population.k > 6 else ''}), "
          f"{len(parts.train)} training / {len(parts.validation)} validation / {len(parts.test)} test events, "
          f"preset {'(resumed)' if args.resume else ' '.join(args.preset)}, {cfg.episodes} episodes, {args.device} "
          f"-> {out}",
          file=sys.stderr)
    res = loop.train(population, parts, out, device=args.device, resume=args.resume, progress=not args.no_progress,
                     split=split, run_info=run_info)
    if res.interrupted:
        print(f"cf-train: interrupted; {res.episodes_done} episode(s) finished and saved. "
              f"Continue with: cf-train --out {out} --resume", file=sys.stderr)
        return 130
    print_summary(out, population, res, len(parts.test))
    return 0


SUMMARY_COLUMNS = (
    ("collisions", "coll", "{:.0f}"), ("min_ttc_below_5s_share", "minTTC<5s", "{:.3f}"),
    ("headway_1_2s_share", "hw[1,2]s", "{:.3f}"), ("jerk_abs_p99_mps3", "|jerk|p99", "{:.2f}"),
    ("mean_step_reward", "reward", "{:.4f}"), ("headway_median_s", "hw median", "{:.2f}"),
    ("target_gap_s", "target", "{:.2f}"), ("headway_within_0_5s_of_target_share", "+-0.5s", "{:.3f}"),
)


def print_summary(out: Path, population, res, n_test: int) -> None:
    """Each agent's selected model on the test split against its bar (runtime.scoring.quality)."""
    from runtime.scoring.quality import DEFAULT_BAR, PERSONALITY_BAR, bar_for

    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    width = max(len(n) for n in (*population.names, "humans"))
    head = f"  {'agent':<{width}}  {'selected':>9}" + "".join(f"{label:>11}" for _, label, _ in SUMMARY_COLUMNS)
    lines = [f"cf-train: test split ({n_test} events), each agent's model selected on validation "
             "(deterministic policy; bars in runtime/scoring/quality.py):", head + "  bar"]
    for name, cfg, row, m in zip(population.names, population.configs, res.selected, res.test):
        bar = bar_for(cfg.personality)
        where = f"{row['episode']}.{row['eval']}" if row else "-"
        cells = "".join(f"{fmt.format(m[key]) if key in m else '':>11}" for key, _, fmt in SUMMARY_COLUMNS)
        lines.append(f"  {name:<{width}}  {where:>9}{cells}  {bar.name} {'met' if bar.passes(m) else 'NOT met'}")
    human = summary["human_test"]
    cells = "".join(f"{fmt.format(human[key]) if key in human else '':>11}" for key, _, fmt in SUMMARY_COLUMNS)
    lines.append(f"  {'humans':<{width}}  {'':>9}{cells}")
    for bar in (DEFAULT_BAR, PERSONALITY_BAR):
        if any(bar_for(c.personality) is bar for c in population.configs):
            lines.append(f"  {bar.name} bar: " + ", ".join(f"{b.label} {b.text()}" for b in bar.bounds))
    passed = sum(bar_for(c.personality).passes(m) for c, m in zip(population.configs, res.test))
    lines.append(f"  {passed}/{population.k} agent(s) meet their bar; learning loop {summary['loop_wall_s']:.0f} s, "
                 f"evaluations {summary['eval_wall_s']:.0f} s")
    print("\n".join(lines), file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
