"""`cf-sweep`: a training sweep (seeds, presets, personalities, hyperparameters) on Ray Tune.

    cf-sweep --config examples/sweep-tiny.yaml --out runs/sweep-tiny
    cf-sweep --config my-sweep.yaml --out /nfs/sweeps/a --address auto     # on a Ray cluster

Each trial is one training run (train.sweep.trial) that reports its validation metrics to Tune
after each evaluation. By default a local Ray is started on this machine: no cluster, nothing
else to start. The sweep file's keys are explained in train/sweep/config.py and docs/sweeps.md.

DIR gets trials.csv and trials.parquet (one row per trial), best/<personality>/ (the trial
chosen on validation, exported by cf-export with its model card), sweep.png, trials/ (one
folder per trial) and tune/ (Tune's experiment). Killing the driver and running the same
command again resumes the sweep (Tune's restore): finished trials do not run again.
A bad sweep file is one line naming the key, exit status 2, before Ray starts.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from runtime.common.atomic import write_json_atomic, write_text_atomic

EXIT_BAD_INPUT, EXIT_TRIAL_ERRORS, EXIT_INTERRUPTED = 2, 1, 130
SWEEP_FILE, EVENTS_FILE, COLUMNS_FILE = "sweep.json", "events.parquet", "trials.columns.json"
DEFAULT_OBJECT_STORE_MB = 200


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="cf-sweep", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", required=True, type=Path, metavar="FILE.yaml",
                   help="the sweep file: search space (seeds, presets, personalities, hyperparameter lists or "
                        "ranges), search algorithm (grid, random, optuna), scheduler (fifo, asha), fixed fields, "
                        "resources, max_concurrent")
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="sweep folder to create, or to resume when it holds this sweep already. On a cluster it "
                        "must be a path every node sees (e.g. NFS)")
    p.add_argument("--address", default=None,
                   help="Ray cluster to run on: 'auto' (the cluster this machine is part of, see `ray start`), "
                        "HOST:6379, or ray://HOST:10001 (Ray Client). Default: start a local Ray on this machine")
    p.add_argument("--max-concurrent", type=int, default=None, metavar="N",
                   help="most trials running at once (default: the sweep file's max_concurrent, else as many as "
                        "the resources allow). A resumed sweep keeps the value it was started with")
    p.add_argument("--cpus-per-trial", type=float, default=None, metavar="X",
                   help="CPUs Ray reserves for each trial (default: the sweep file's resources.cpus_per_trial, 1)")
    p.add_argument("--gpus-per-trial", type=float, default=None, metavar="X",
                   help="GPUs Ray reserves for each trial, a fraction such as 0.25 to share one GPU (default: the "
                        "sweep file's resources.gpus_per_trial, 0). Today's trainer computes on the CPU")
    p.add_argument("--num-cpus", type=int, default=None, metavar="N",
                   help="CPUs of the local Ray (default: every core of this machine); not with --address")
    p.add_argument("--object-store-mb", type=int, default=None, metavar="MB",
                   help=f"object store of the local Ray in MiB (default {DEFAULT_OBJECT_STORE_MB}; the events "
                        "travel to the trials through it); not with --address")
    p.add_argument("--verbose", action="store_true", help="show Ray's and the trials' own log lines")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _error(msg: str) -> int:
    print(f"cf-sweep: error: {msg}", file=sys.stderr)
    return EXIT_BAD_INPUT


def _with_overrides(cfg, args):
    """The sweep config with the command line's resources and concurrency."""
    import dataclasses

    from train.sweep.config import SweepConfigError, check_resources

    if args.max_concurrent is not None and args.max_concurrent < 1:
        raise SweepConfigError("--max-concurrent", f"must be >= 1, got {args.max_concurrent}")
    cpus = cfg.cpus_per_trial if args.cpus_per_trial is None else args.cpus_per_trial
    gpus = cfg.gpus_per_trial if args.gpus_per_trial is None else args.gpus_per_trial
    check_resources(cpus, gpus, "--cpus-per-trial", "--gpus-per-trial")
    if args.address is not None:
        for flag, value in (("--num-cpus", args.num_cpus), ("--object-store-mb", args.object_store_mb)):
            if value is not None:
                raise SweepConfigError(flag, "sizes the local Ray; a cluster (--address) has its own")
        if not args.address.strip():
            raise SweepConfigError("--address", "is empty")
    if args.num_cpus is not None and args.num_cpus < 1:
        raise SweepConfigError("--num-cpus", f"must be >= 1, got {args.num_cpus}")
    if args.object_store_mb is not None and args.object_store_mb < 75:
        raise SweepConfigError("--object-store-mb", f"Ray needs at least 75, got {args.object_store_mb}")
    concurrent = cfg.max_concurrent if args.max_concurrent is None else args.max_concurrent
    return dataclasses.replace(cfg, cpus_per_trial=cpus, gpus_per_trial=gpus, max_concurrent=concurrent)


def _check_out(out: Path, cfg) -> dict | None:
    """The recorded sweep when ``out`` holds this sweep already (resume), None when it is new.
    Raises ValueError when ``out`` holds something else."""
    record = out / SWEEP_FILE
    if record.is_file():
        try:
            body = json.loads(record.read_text(encoding="utf-8"))
        except ValueError:
            raise ValueError(f"{record}: not readable; choose another --out") from None
        old = body.get("config", {})
        if old != cfg.canonical:
            differ = sorted(k for k in set(old) | set(cfg.canonical) if old.get(k) != cfg.canonical.get(k))
            raise ValueError(f"--out {out} holds another sweep (its config differs in: {', '.join(differ)}); "
                             "choose another --out, or run that sweep's own file to resume it")
        return body
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ValueError(f"--out {out} exists and is not a sweep folder (no {SWEEP_FILE}); choose another --out")
    return None


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    from train.sweep.config import SweepConfigError, load

    try:
        cfg = _with_overrides(load(args.config), args)
    except SweepConfigError as exc:
        where = "" if exc.key.startswith("--") or exc.key == str(args.config) else f"{args.config}: "
        return _error(f"{where}{exc}")
    try:
        import ray  # noqa: F401  the sweep extra
    except ImportError:
        return _error("Ray Tune is not installed: pip install -e '.[sweep]'")
    out: Path = args.out.resolve()
    try:
        recorded = _check_out(out, cfg)
    except ValueError as exc:
        return _error(str(exc))

    from runtime.data import EventDataError
    from train.sweep import figure as sweep_figure
    from train.sweep import results as sweep_results
    from train.sweep import trial as sweep_trial
    from train.sweep import tune as sweep_tune

    try:
        out.mkdir(parents=True, exist_ok=True)
        data = sweep_trial.prepare_data(cfg.events, cfg.max_events, out / EVENTS_FILE)
    except (EventDataError, FileNotFoundError, ValueError) as exc:
        return _error(str(exc))
    if recorded is not None and recorded.get("split_sha256") != data.split.sha256:
        return _error(f"--out {out}: the events differ from the ones this sweep started with "
                      f"(split {recorded.get('split_sha256', '?')[:12]}, now {data.split.sha256[:12]})")
    command = shlex.join(["cf-sweep", *argv])
    if recorded is None:
        write_json_atomic(out / SWEEP_FILE, {"config": cfg.canonical, "split_sha256": data.split.sha256,
                                             "command": command}, indent=1)
    total = sweep_tune.expected_trials(cfg)
    print(f"cf-sweep: {'resuming' if recorded else 'starting'} {cfg.name}: {total} trial(s) "
          f"({cfg.algorithm}, {cfg.scheduler}), {data.describe()}, {cfg.cpus_per_trial:g} CPU"
          f"{f' + {cfg.gpus_per_trial:g} GPU' if cfg.gpus_per_trial else ''} per trial, "
          f"{'Ray at ' + args.address if args.address else 'local Ray'} -> {out}", file=sys.stderr)

    import ray

    if not args.address:  # a local Ray ends with this process, even one killed with SIGKILL
        from train.sweep import reaper

        reaper.start()
    sweep_tune.start_ray(args.address, args.num_cpus, args.object_store_mb or DEFAULT_OBJECT_STORE_MB, args.verbose)
    try:
        results, statuses = sweep_tune.fit(cfg, data, out, progress=not args.no_progress)
    finally:
        ray.shutdown()

    trials_dir = out / sweep_tune.TRIALS_FOLDER
    rows = sweep_results.collect(cfg, results, statuses, trials_dir)
    csv_path, _ = sweep_results.write_table(rows, sweep_results.columns(cfg), out)
    write_text_atomic(out / COLUMNS_FILE, sweep_results.dumps_meanings())
    sweep_figure.plot_sweep(cfg, rows, lambda t: sweep_trial.history(trials_dir / t), out / sweep_figure.FIGURE_FILE)
    best = sweep_results.best_per_personality(rows)
    try:
        sweep_results.export_best(best, trials_dir, out, data.event_file, command)
    except RuntimeError as exc:
        print(f"cf-sweep: error: {exc}", file=sys.stderr)
        return EXIT_TRIAL_ERRORS
    for line in sweep_results.summary_lines(rows, best, total):
        print(f"cf-sweep: {line}", file=sys.stderr)
    print(f"cf-sweep: wrote {csv_path}, {out / sweep_results.PARQUET_FILE}, {out / sweep_figure.FIGURE_FILE}"
          f"{', ' + str(out / sweep_results.BEST_FOLDER) if best else ''}", file=sys.stderr)
    statuses_seen = {r["status"] for r in rows}
    if "unfinished" in statuses_seen or len(rows) < total:
        print(f"cf-sweep: interrupted; resume with: {command}", file=sys.stderr)
        return EXIT_INTERRUPTED
    return EXIT_TRIAL_ERRORS if "error" in statuses_seen else 0


if __name__ == "__main__":
    sys.exit(main())
