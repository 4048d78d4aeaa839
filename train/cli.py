"""`cf-train`: train the DDPG velocity controller on the NGSIM events.

    cf-train --preset fast --out runs/fast-seed1
    cf-train --preset paper --out runs/paper --episodes 60
    cf-train --out runs/paper --resume          # after Ctrl-C: continue from the last finished episode

The run folder gets config.json and split.json (what was trained on), metrics.csv (one
row per evaluation: train and test mean step reward and features, collisions, and the
quality-bar metrics of the deterministic policy on both splits), timing.csv (wall times),
best.pt / last.pt (state_dicts: {"actor", "critic", "config", "episode", "metrics"}),
state.pt (for --resume) and reward_curve.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from runtime.atomic import write_text_atomic
from train.config import PRESETS, dumps, from_dict, preset

EXIT_BAD_INPUT = 2


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cf-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper",
                   help="hyperparameter preset: 'paper' is Table I exactly; 'fast' adds the documented deviations "
                        "(input scaling, lower actor lr, gradient clipping, 4 evaluations per episode, "
                        "selection on the quality bar). Default: paper")
    p.add_argument("--out", required=True, type=Path, help="run folder to create (or to continue with --resume)")
    p.add_argument("--events", nargs="+", type=Path, default=None, metavar="FILE",
                   help="event files (.mat/.npy/.csv/.parquet); default: the NGSIM files in data/ngsim or $CF_DATA_DIR")
    p.add_argument("--split", type=Path, default=None, metavar="FILE",
                   help="train/test split JSON (event hashes); default: the shipped NGSIM split when it covers "
                        "the events, else a new seeded 70/30 split")
    p.add_argument("--seed", type=int, default=None, help="seed of initialisation, noise, sampling and event order "
                                                          "(default: the preset's, 1)")
    p.add_argument("--episodes", type=int, default=None,
                   help="episodes to train (one episode = every training event once); default: the preset's "
                        "(paper 60, fast 6). With --resume: the new total")
    p.add_argument("--n-envs", type=int, default=None, help="events driven in parallel (default: the preset's, 1)")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last finished episode (its config.json is used)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _error(msg: str) -> int:
    print(f"cf-train: error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # Import the heavy parts after --help has been answered.
    import torch

    from runtime.data import EventDataError, load_events
    from runtime.data.ngsim import require_event_files
    from runtime.data.split import Split, load_split, split_for
    from train import ddpg

    # Two cores: one thread avoids oversubscription; the nets are far too small to gain from more.
    torch.set_num_threads(1)
    out: Path = args.out
    overrides = {k: v for k, v in (("seed", args.seed), ("episodes", args.episodes), ("n_envs", args.n_envs))
                 if v is not None}
    for k, v in overrides.items():
        if v < (0 if k == "seed" else 1):
            return _error(f"--{k.replace('_', '-')} must be >= {0 if k == 'seed' else 1}, got {v}")
    try:
        if args.resume:
            cfg_path, run_path = out / "config.json", out / "run.json"
            if not cfg_path.is_file() or not (out / ddpg.STATE_FILE).is_file():
                return _error(f"{out}: nothing to resume (needs config.json and {ddpg.STATE_FILE})")
            if set(overrides) - {"episodes"}:
                return _error("--resume keeps the run's config; only --episodes may be given")
            body = json.loads(cfg_path.read_text(encoding="utf-8"))
            cfg = from_dict({**body, **overrides})
            split = load_split(out / "split.json")
            files = args.events or [Path(f) for f in json.loads(run_path.read_text(encoding="utf-8"))["event_files"]]
        else:
            if (out / ddpg.STATE_FILE).exists():
                return _error(f"{out}: already holds a run; use --resume to continue it or choose another --out")
            cfg = preset(args.preset, **overrides)
            split = None
            files = args.events or require_event_files()
        for f in files:
            if not Path(f).is_file():
                return _error(f"{f}: no such event file")
        events = load_events(files)
        if split is None:
            full = load_split(args.split) if args.split else split_for(events)
            train_set, test_set = full.apply(events)
            # The run's split.json lists exactly the events trained and tested on.
            split = Split(tuple(train_set.hashes), tuple(test_set.hashes), full.seed, full.train_fraction)
        else:
            train_set, test_set = events.select(split.train), events.select(split.test)
            if len(train_set) != len(split.train) or len(test_set) != len(split.test):
                return _error(f"{out / 'split.json'}: the event files lack some of the run's events; "
                              "pass the run's files with --events")
    except (EventDataError, FileNotFoundError, ValueError, KeyError) as exc:
        return _error(str(exc))
    if not len(train_set) or not len(test_set):
        return _error("the split leaves no training or no test events for these files")

    out.mkdir(parents=True, exist_ok=True)
    write_text_atomic(out / "config.json", dumps(cfg))
    if not args.resume:
        split.save(out / "split.json")
        write_text_atomic(out / "run.json", json.dumps({
            "preset": args.preset, "event_files": [str(Path(f).resolve()) for f in files],
            "argv": list(sys.argv[1:] if argv is None else argv)}, indent=1) + "\n")
    print(f"cf-train: {len(train_set)} training / {len(test_set)} test events, preset "
          f"{'(resumed)' if args.resume else args.preset}, seed {cfg.seed}, {cfg.episodes} episodes -> {out}",
          file=sys.stderr)
    res = ddpg.train(cfg, list(train_set), list(test_set), out, resume=args.resume, progress=not args.no_progress)
    if res.interrupted:
        print(f"cf-train: interrupted; {res.episodes_done} episode(s) finished and saved. "
              f"Continue with: cf-train --out {out} --resume", file=sys.stderr)
        return 130
    if res.best is not None:
        _print_summary(out, res.best)
    return 0


QUALITY_ROWS = (
    ("collisions", "collisions", "{:.0f}", "0"),
    ("min_ttc_below_5s_share", "min-TTC < 5 s share", "{:.3f}", "<= 0.10"),
    ("headway_1_2s_share", "headway in [1, 2] s share", "{:.3f}", ">= 0.90"),
    ("jerk_abs_p99_mps3", "|jerk| p99 (m/s^3)", "{:.2f}", "<= 5"),
    ("mean_step_reward", "mean step reward", "{:.4f}", ">= 0.60"),
)


def _print_summary(out: Path, best: dict) -> None:
    """The selected model on the test split beside the human drivers of the same events."""
    from train import ddpg

    summary = json.loads((out / ddpg.SUMMARY_FILE).read_text(encoding="utf-8"))
    human = summary["human_test"]
    lines = [f"cf-train: selected {out / ddpg.BEST_FILE}: episode {best['episode']}, evaluation {best['eval']}; "
             f"test split ({best['test_events']} events), deterministic policy:",
             f"  {'metric':<28}{'DDPG':>10}{'humans':>10}  bar"]
    for key, label, fmt, bar in QUALITY_ROWS:
        lines.append(f"  {label:<28}{fmt.format(best['test_' + key]):>10}{fmt.format(human[key]):>10}  {bar}")
    lines.append(f"  quality bar {'met' if best['test_passes_quality_bar'] else 'NOT met'}; "
                 f"training wall time {summary['train_wall_s']:.0f} s")
    print("\n".join(lines), file=sys.stderr)


if __name__ == "__main__":
    sys.exit(main())
