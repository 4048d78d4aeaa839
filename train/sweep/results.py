"""What ``cf-sweep`` leaves in DIR: the results table, the best model per personality, the figure.

* ``trials.csv`` and ``trials.parquet``: one row per trial, columns ``COLUMNS`` (see
  ``column_meanings``); rows in trial order.
* ``best/<personality>/``: the trial chosen on validation (``sweep_trial.selection_score``)
  exported by cf-export's pipeline (``train.export.pipeline``: ``ddpg.onnx``, ``MODEL_CARD.md``), with ``trial.json``.
* ``sweep.png`` (``train.sweep.figure``).

Finished trials' rows come from their ``final.json`` (written once by the trial), so a resumed
sweep's table equals an uninterrupted one's, wall times aside.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from runtime.common.atomic import atomic_path, write_json_atomic
from train.sweep import trial as sweep_trial
from train.sweep.config import SweepConfig

VAL = tuple(f"val_{k}" for k in sweep_trial.METRICS)
TEST = tuple(f"test_{k}" for k in sweep_trial.METRICS)
TAIL = ("collisions", "train_wall_s", "status")
TABLE_FILE, PARQUET_FILE, BEST_FOLDER = "trials.csv", "trials.parquet", "best"
MODEL_FILE, CARD_FILE = "ddpg.onnx", "MODEL_CARD.md"

STATUS = {
    "finished": "ran to the end; its selected model scored once on test",
    "stopped": "stopped early by the scheduler (ASHA); val_* of the model selected so far, no test score",
    "error": "raised an error (Tune's error file in DIR/tune); val_* so far, if any",
    "unfinished": "not done when the sweep was interrupted; run the same command again to resume",
}


def columns(cfg: SweepConfig) -> tuple[str, ...]:
    return ("trial_id", *cfg.columns, *VAL, *TEST, *TAIL)


def column_meanings() -> dict[str, str]:
    """What each fixed column holds (the swept hyperparameters are the trial's values)."""
    return {
        "trial_id": "trial_NNNN, the order in which the search algorithm created the trial",
        "seed": "training seed (initialisation, noise, sampling, event order)",
        "preset": "train.rl.config preset the trial's config starts from",
        "personality": "driving personality of the training reward (today only 'paper', the paper's reward)",
        **{f"val_{k}": f"{k} of the trial's selected model on the validation split (carved from the "
                       "training split by the sweep until the trainer has one of its own)" for k in sweep_trial.METRICS},
        **{f"test_{k}": f"{k} of the selected model on the test split, scored once at the trial's end"
           for k in sweep_trial.METRICS},
        "collisions": "collisions of the selected model on the test split",
        "train_wall_s": "the trial's training wall time, s (differs between runs)",
        "status": "; ".join(f"{k}: {v}" for k, v in STATUS.items()),
    }


def collect(cfg: SweepConfig, results, statuses: dict[str, str], trials_dir: Path) -> list[dict[str, Any]]:
    """One row per trial (``columns(cfg)`` plus the trial's extra keys), in trial order."""
    rows = []
    for result in results:
        name = Path(result.path).name
        run_dir = Path(trials_dir) / name
        final = sweep_trial.final_row(run_dir)
        if final is not None:
            rows.append(final)
            continue
        params = dict(result.config)
        if result.error is not None:
            status = "error"
        elif statuses.get(name) == "TERMINATED":
            status = "stopped"
        else:
            status = "unfinished"
        so_far = sweep_trial.partial_row(run_dir) or {}
        wall = (result.metrics or {}).get("attempt_wall_s", math.nan)
        rows.append({"trial_id": name, **params, **sweep_trial.identity_of(params),
                     **{k: so_far.get(k, math.nan) for k in VAL}, **{k: math.nan for k in TEST},
                     "collisions": None, "train_wall_s": wall, "status": status, **so_far})
    return sorted(rows, key=lambda r: r["trial_id"])


def write_table(rows: Sequence[dict[str, Any]], cols: Sequence[str], out: Path) -> tuple[Path, Path]:
    """trials.csv and trials.parquet with exactly ``cols``, atomically."""
    import pandas as pd

    frame = pd.DataFrame([{c: r.get(c) for c in cols} for r in rows], columns=list(cols))
    frame["collisions"] = frame["collisions"].astype("Int64")  # integers, empty where not scored
    csv_path, parquet_path = Path(out) / TABLE_FILE, Path(out) / PARQUET_FILE
    with atomic_path(csv_path) as tmp:
        frame.to_csv(tmp, index=False)
    with atomic_path(parquet_path) as tmp:
        frame.to_parquet(tmp, index=False)
    return csv_path, parquet_path


def best_per_personality(rows: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """personality -> the finished trial with the highest validation selection score (the first on ties)."""
    best: dict[str, dict[str, Any]] = {}
    for r in rows:
        if r["status"] != sweep_trial.STATUS_FINISHED:
            continue
        p = r["personality"]
        if p not in best or sweep_trial.selection_score(r, p) > sweep_trial.selection_score(best[p], p):
            best[p] = r
    return best


def export_best(best: dict[str, dict[str, Any]], trials_dir: Path, out: Path, event_file: str,
                sweep_command: str) -> dict[str, Path]:
    """Export each personality's best trial through cf-export's pipeline; personality -> ONNX file.
    Raises ``RuntimeError`` when the exporter refuses one (its reason in the message)."""
    from train.export.pipeline import ExportError, ExportRequest, check_before_work, export

    written = {}
    for personality, row in sorted(best.items()):
        folder = Path(out) / BEST_FOLDER / personality
        folder.mkdir(parents=True, exist_ok=True)
        checkpoint, run_dir = sweep_trial.export_inputs(Path(trials_dir) / row["trial_id"])
        request = ExportRequest(checkpoint=checkpoint, run_dir=run_dir, out=folder / MODEL_FILE,
                                model_card=folder / CARD_FILE, events=[Path(event_file)],
                                train_command=f"{sweep_command}  # {row['trial_id']}")
        try:
            check_before_work(request)
            export(request)
        except ExportError as exc:
            raise RuntimeError(f"cf-export refused {checkpoint}: {exc}") from None
        write_json_atomic(folder / "trial.json", row, indent=1)
        written[personality] = folder / MODEL_FILE
    return written


def summary_lines(rows: Sequence[dict[str, Any]], best: dict[str, dict[str, Any]], total: int) -> list[str]:
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    lines = [f"{len(rows)} of {total} trial(s) created: " + ", ".join(f"{n} {s}" for s, n in sorted(counts.items()))]
    for p, r in sorted(best.items()):
        lines.append(f"best {p}: {r['trial_id']} (seed {r['seed']}, preset {r['preset']}): validation reward "
                     f"{r['val_mean_step_reward']:.4f}, |jerk| p99 {r['val_jerk_abs_p99_mps3']:.2f}; "
                     f"test reward {r['test_mean_step_reward']:.4f}, test collisions {r['collisions']}")
    return lines


def dumps_meanings() -> str:
    """trials.columns.json: what each column of the table holds."""
    return json.dumps(column_meanings(), indent=1) + "\n"
