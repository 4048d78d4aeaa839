"""The learner's figure: mean step reward per training episode (the paper's Fig. train), a line per
agent of a population, from a run's metrics.csv or from the trainer's rows while it runs (PNG,
matplotlib Agg, written atomically). ``cf-eval --run-dir`` draws it too."""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from train.plotting import save_figure  # first: matplotlib's Agg backend
import matplotlib.pyplot as plt  # noqa: E402

from runtime import constants as C  # noqa: E402


def read_metrics_csv(run_dir: Path) -> list[dict[str, float]]:
    """Rows of a training run's metrics.csv (numbers parsed, the agent name kept; empty cells dropped)."""
    path = Path(run_dir) / "metrics.csv"
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            raw = list(csv.DictReader(fh))
    except OSError as exc:
        raise ValueError(f"{path}: cannot read the run's metrics ({exc.strerror or exc})") from None
    rows = []
    for r in raw:
        row = {}
        for k, v in r.items():
            try:
                row[k] = float(v)
            except (TypeError, ValueError):
                if v in ("True", "False"):  # the trainer's "best" flag
                    row[k] = float(v == "True")
                elif k == "agent":  # a population's agent name
                    row[k] = v
        rows.append(row)
    if not rows or "episode" not in rows[0] or not any(k.endswith("mean_step_reward") for k in rows[0]):
        raise ValueError(f"{path}: needs an 'episode' column and at least one '*mean_step_reward' column")
    return rows


def plot_reward_curve(run_dir: Path, path: Path) -> Path:
    """The reward curve of a finished run, from its metrics.csv."""
    return plot_reward_curve_rows(read_metrics_csv(run_dir), path)


def plot_reward_curve_rows(rows: Sequence[Mapping[str, float]], path: Path) -> Path:
    """Mean step reward against training episode, from metrics rows (read back from
    metrics.csv, or the trainer's own while it runs): a line per agent of a population
    (validation reward), with the exploring policy's reward for a single agent; runs of the
    first version (train and test columns) keep their two lines."""
    agents = list(dict.fromkeys(str(r.get("agent", "")) for r in rows))
    evals = max((r.get("eval", 1.0) for r in rows), default=1.0) or 1.0
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    series = (("explore_mean_step_reward", "training (with noise)", {"color": "0.6", "lw": 1}),
              ("train_mean_step_reward", "training events", {"marker": "."}),
              ("val_mean_step_reward", "validation events", {"marker": "."}),
              ("test_mean_step_reward", "testing events", {"marker": "."}))
    for i, agent in enumerate(agents):
        own = [r for r in rows if str(r.get("agent", "")) == agent]
        x = np.array([r["episode"] - 1 + r.get("eval", evals) / evals for r in own])
        for key, label, style in series if len(agents) == 1 else series[2:3]:
            y = np.array([r.get(key, np.nan) for r in own], dtype=float)
            if np.isfinite(y).sum() > 1:
                style = style if len(agents) == 1 else {"color": f"C{i % 10}", "lw": 1}
                ax.plot(x, y, label=label if len(agents) == 1 else (agent if len(agents) <= 12 else None), **style)
        key = "val_mean_step_reward" if any("val_mean_step_reward" in r for r in own) else "test_mean_step_reward"
        best = [(xi, r[key]) for xi, r in zip(x, own) if r.get("best") and key in r]
        if best:
            ax.plot(*best[-1], marker="*", ms=10, color="C3", ls="none",
                    label="selected model" if i == 0 else None)
    ax.axhline(C.PAPER_DDPG_STEP_REWARD, color="C3", ls="--", lw=1,
               label=f"paper, converged (~{C.PAPER_DDPG_STEP_REWARD:g})")
    ax.set_xlabel("training episode")
    ax.set_ylabel("average step reward")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=7, ncol=2 if len(agents) > 6 else 1)
    fig.tight_layout()
    return save_figure(fig, path)
