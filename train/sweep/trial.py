"""The one place where ``cf-sweep`` meets the trainer: one trial = one training run.

Everything else of the sweep (``train.sweep.config``, ``train.sweep.tune``,
``train.sweep.results``, ``train.sweep.cli``) knows only what this module offers: the
sweepable keys and their kinds, the data a trial gets, ``run_trial`` (build the config from a
trial's parameters, train, report validation metrics after each evaluation, return the final
row), ``partial_row`` and ``history`` (what a trial folder holds so far) and
``export_inputs`` (the checkpoint and run folder ``cf-export`` reads).

Built on the population trainer, ``train.rl.training_loop.train``, as a population of one agent: it
trains on the split's train part, selects on its validation part (the agent's
``select_metric``) and scores the selected model on the test part once, at the end, with the
same rollout and metric code as ``cf-train``. Every personality of ``runtime.scoring.reward`` can
be swept (its reward and quality bar).

A trial's folder (``DIR/trials/<trial_id>``): ``attempts.jsonl`` (one line per start, resume
and end: the audit of "each trial runs to the end once"), ``params.json`` (the trial's
parameters), ``trainer/`` (the trainer's run
folder of one agent: config.json, split.json, run.json, metrics.csv, best.pt, what cf-export
reads) and, once the trial has finished, ``final.json`` (its results row). A trial restarted
by Tune after the driver was killed continues from ``trainer/state.pt`` (the last finished
episode), and one whose ``final.json`` exists returns it without training again.
"""

from __future__ import annotations

import json
import math
import os
import time
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from runtime.common.atomic import write_json_atomic

DEFAULT_PRESET = "default"
DEFAULT_PERSONALITY = "paper"
NOT_SWEEPABLE = {"select_on": "a sweep always selects on the validation split"}
FIELD_CHOICES = {"select_metric": ("reward", "quality", "margin"), "action": ("accel", "delta")}
MIN_EVENTS = 5
"""Fewest events a sweep can split into train, validation and test."""
METRICS = ("mean_step_reward", "min_ttc_below_5s_share", "headway_1_2s_share", "jerk_abs_p99_mps3")
"""The quality metrics of the results table, per split (``val_*``, ``test_*``)."""
FINAL_FILE, ATTEMPTS_FILE, TRAINER_DIR, PARAMS_FILE = "final.json", "attempts.jsonl", "trainer", "params.json"
STATUS_FINISHED = "finished"


# --- what may be swept ------------------------------------------------------------------------
def presets() -> tuple[str, ...]:
    from train.rl.config import PRESETS

    return tuple(sorted(PRESETS))


def personalities() -> tuple[str, ...]:
    from runtime.scoring.reward import PERSONALITIES

    return tuple(PERSONALITIES)


def field_kinds() -> dict[str, str]:
    """Sweepable training-config fields and their kinds: bool, int, float, str or vectorN."""
    from train.rl.config import TrainConfig

    kinds = {}
    for name, hint in typing.get_type_hints(TrainConfig).items():
        if name in NOT_SWEEPABLE:
            continue
        if hint in (bool, int, float, str):
            kinds[name] = hint.__name__
        elif typing.get_origin(hint) is tuple:
            kinds[name] = f"vector{len(typing.get_args(hint))}"
    return kinds


def build_config(params: dict[str, Any]):
    """The trainer's config of a trial: its preset with the trial's fields replaced."""
    from train.rl.config import preset

    fields = {k: (tuple(v) if isinstance(v, list) else v) for k, v in params.items()
              if k not in ("preset", "personality")}
    return preset(params.get("preset", DEFAULT_PRESET), **fields, select_on="validation",
                  personality=params.get("personality", DEFAULT_PERSONALITY))


def total_evaluations(params: dict[str, Any]) -> int:
    """Evaluations a trial reports when it runs to the end (ASHA's horizon)."""
    cfg = build_config(params)
    return cfg.episodes * cfg.evals_per_episode


# --- the data every trial gets ------------------------------------------------------------------
@dataclass(frozen=True)
class TrialData:
    """The sweep's events, split once by the driver and shipped to every trial by Ray."""

    train: tuple
    validation: tuple
    test: tuple
    split: Any
    """A ``runtime.data.split.Split`` of exactly these events, for the trial's split.json."""
    event_file: str
    """The events, written once (tidy Parquet) for cf-export and for reproduction."""

    def describe(self) -> str:
        return f"{len(self.train)} train / {len(self.validation)} validation / {len(self.test)} test events"


def prepare_data(files: Sequence[Path] | None, max_events: int | None, events_out: Path) -> TrialData:
    """Load the events (the NGSIM files by default), keep the first ``max_events``, split them
    60/15/25 (the shipped split where it covers them, as cf-train does) and write them to
    ``events_out``. ``EventDataError`` / ``FileNotFoundError`` / ``ValueError`` name what is wrong."""
    from runtime.data import EventSet, load_events
    from runtime.data.events import write_tidy
    from runtime.data.ngsim import require_event_files
    from runtime.data.split import split_for

    events = load_events(list(files) if files else require_event_files())
    if max_events is not None:
        events = EventSet(list(events)[:max_events], events.per_file, events.duplicates_removed)
    if len(events) < MIN_EVENTS:
        raise ValueError(f"{len(events)} events: a sweep needs at least {MIN_EVENTS} (train, validation, test)")
    split = split_for(events).restricted_to(events)
    train, validation, test = (tuple(split.part(events, name)) for name in ("train", "validation", "test"))
    if not train or not validation or not test:
        raise ValueError(f"the split of these {len(events)} events leaves a part empty")
    write_tidy(list(events), events_out)
    return TrialData(train, validation, test, split, str(Path(events_out).resolve()))


# --- one trial ----------------------------------------------------------------------------------
def _val(row: dict) -> dict[str, float]:
    """Validation metrics of a trainer metrics row (every ``val_*`` figure: the personality bars
    read the target-gap keys too)."""
    return {k: float(v) for k, v in row.items() if k.startswith("val_")}


def selection_score(val: dict[str, Any], personality: str = DEFAULT_PERSONALITY) -> float:
    """Higher is better: the score of a row's validation metrics by the trainer's "quality" rule
    (models meeting the quality bar first, then by reward). Tune optimises it, and the best
    trial per personality is chosen by it; within a trial the trainer selects by its preset's
    ``select_metric``."""
    from runtime.scoring.quality import bar_for
    from runtime.scoring.quality import selection_score as score
    from train.rl.run_folder import SCORED

    m = {k: float(val[f"val_{k}"]) for k in SCORED if f"val_{k}" in val}
    return score(m, "quality", bar_for(personality)) if all(math.isfinite(v) for v in m.values()) else -math.inf


def _audit(run_dir: Path, event: str, **extra: Any) -> None:
    line = json.dumps({"event": event, "time": time.time(), "pid": os.getpid(), **extra})
    with open(run_dir / ATTEMPTS_FILE, "a", encoding="utf-8") as fh:
        fh.write(line + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def attempts(run_dir: Path) -> list[dict]:
    """The trial's audit lines: {"event": "start" | "end" | "already-finished", ...}."""
    path = Path(run_dir) / ATTEMPTS_FILE
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def _identity(params: dict[str, Any], cfg) -> dict[str, Any]:
    return {"seed": cfg.seed, "preset": params.get("preset", DEFAULT_PRESET),
            "personality": params.get("personality", DEFAULT_PERSONALITY)}


def _set_aside_if_other(run_dir: Path, params: dict[str, Any]) -> None:
    """A folder left by a trial of the same name but other parameters (a search algorithm that
    suggested anew after a restore) is renamed ``<name>.discarded-N``, never resumed."""
    params_file = run_dir / PARAMS_FILE
    if not params_file.is_file():
        return
    recorded = json.loads(params_file.read_text(encoding="utf-8"))
    if recorded == json.loads(json.dumps(params)):
        return
    n = 1
    while run_dir.with_name(f"{run_dir.name}.discarded-{n}").exists():
        n += 1
    run_dir.rename(run_dir.with_name(f"{run_dir.name}.discarded-{n}"))


def run_trial(params: dict[str, Any], data: TrialData, run_dir: str | Path,
              report: Callable[[dict[str, Any]], None]) -> dict[str, Any]:
    """Train one trial in ``run_dir`` and return its results row; ``report`` gets the metrics
    of the model selected so far (on validation) after each evaluation."""
    import torch

    from train.rl import training_loop as loop
    from train.rl.population import Population
    from train.rl.run_folder import STATE_FILE, SUMMARY_FILE

    torch.set_num_threads(1)
    run_dir = Path(run_dir)
    _set_aside_if_other(run_dir, params)
    run_dir.mkdir(parents=True, exist_ok=True)
    final_path = run_dir / FINAL_FILE
    if final_path.is_file():  # finished before the driver was stopped: never train twice
        _audit(run_dir, "already-finished")
        return json.loads(final_path.read_text(encoding="utf-8"))
    cfg = build_config(params)
    trainer_dir = run_dir / TRAINER_DIR
    resume = (trainer_dir / STATE_FILE).is_file()
    _audit(run_dir, "start", resume=resume)
    write_json_atomic(run_dir / PARAMS_FILE, params, indent=1)

    identity = _identity(params, cfg)
    t0 = time.perf_counter()

    def on_eval(rows: list[dict], selected_rows: list[dict | None]) -> None:
        row, chosen = rows[0], selected_rows[0] or rows[0]
        selected = {**_val(chosen), "selected_episode": int(chosen["episode"]), "selected_eval": int(chosen["eval"])}
        evaluation = (int(row["episode"]) - 1) * cfg.evals_per_episode + int(row["eval"])
        report({"evaluation": evaluation, **identity, **selected,
                "val_score": selection_score(selected, identity["personality"]),
                "val_mean_step_reward_now": float(row["val_mean_step_reward"]),
                "attempt_wall_s": time.perf_counter() - t0})

    population = Population((cfg,), (run_dir.name,), (params.get("preset", DEFAULT_PRESET),))
    events = loop.SplitEvents(list(data.train), list(data.validation), list(data.test))
    result = loop.train(population, events, trainer_dir, resume=resume, progress=False, split=data.split,
                        run_info={"event_files": [data.event_file], "sweep_params": params,
                                  "train_command": f"cf-sweep trial {run_dir.name}"},
                        on_eval=on_eval)
    if result.interrupted:
        raise KeyboardInterrupt(f"{run_dir}: training interrupted")
    best, test = _val(result.selected[0]), result.test[0]
    summary = json.loads((trainer_dir / SUMMARY_FILE).read_text(encoding="utf-8"))
    final = {
        "trial_id": run_dir.name, **identity, **params,
        **best,
        **{f"test_{k}": float(test[k]) for k in METRICS},
        "collisions": int(test["collisions"]), "train_wall_s": float(summary["loop_wall_s"] + summary["eval_wall_s"]),
        "status": STATUS_FINISHED,
        "val_collisions": int(best["val_collisions"]), "val_score": selection_score(best, identity["personality"]),
        "passes_bar_on_test": bool(summary["agents"][run_dir.name]["passes_bar_on_test"]),
        "selected_episode": int(result.selected[0]["episode"]), "selected_eval": int(result.selected[0]["eval"]),
        "evaluations": len(result.rows), "train_events": len(data.train), "validation_events": len(data.validation),
        "test_events": int(test["events"]),
    }
    write_json_atomic(final_path, final, indent=1)
    _audit(run_dir, "end")
    return final


# --- what a trial folder holds --------------------------------------------------------------------
def final_row(run_dir: str | Path) -> dict[str, Any] | None:
    path = Path(run_dir) / FINAL_FILE
    return json.loads(path.read_text(encoding="utf-8")) if path.is_file() else None


def _metrics_rows(run_dir: Path) -> list[dict[str, float]]:
    from train.rl.reward_curve import read_metrics_csv
    from train.rl.run_folder import METRICS_FILE

    try:
        return read_metrics_csv(run_dir / TRAINER_DIR) if (run_dir / TRAINER_DIR / METRICS_FILE).is_file() else []
    except ValueError:
        return []


def partial_row(run_dir: str | Path) -> dict[str, Any] | None:
    """The validation metrics of the model selected so far by an unfinished trial (None before
    its first evaluation)."""
    rows = [r for r in _metrics_rows(Path(run_dir)) if r.get("best")]
    if not rows:
        return None
    r = rows[-1]
    return {**_val(r), "selected_episode": int(r["episode"]), "selected_eval": int(r["eval"])}


def history(run_dir: str | Path) -> list[tuple[float, float]]:
    """(training episodes done, validation mean step reward) after each evaluation."""
    rows = _metrics_rows(Path(run_dir))
    evals = max((r.get("eval", 1.0) for r in rows), default=1.0) or 1.0
    return [(r["episode"] - 1 + r.get("eval", evals) / evals, r["val_mean_step_reward"]) for r in rows]


def export_inputs(run_dir: str | Path) -> tuple[Path, Path]:
    """(checkpoint, run folder) of a finished trial, as ``cf-export --checkpoint --run-dir`` take them
    (the trainer's folder of one agent is a complete run folder)."""
    from train.rl.run_folder import BEST_FILE

    trainer = Path(run_dir) / TRAINER_DIR
    return trainer / BEST_FILE, trainer


def identity_of(params: dict[str, Any]) -> dict[str, Any]:
    """seed, preset and personality of a trial from its parameters (the preset's seed by default)."""
    return _identity(params, build_config(params))
