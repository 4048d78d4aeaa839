"""The sweep's figure (``DIR/sweep.png``, matplotlib Agg, written atomically).

Top row: the validation mean step reward of each trial against each swept key (a log axis for
a log-uniform range; categories as positions). Bottom: one line per trial, its validation
reward after each evaluation over training (the trainer's own record, ``sweep_trial.history``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from runtime import constants as C  # noqa: E402
from train.plotting import save_figure  # noqa: E402
from train.sweep.config import SweepConfig  # noqa: E402

FIGURE_FILE = "sweep.png"


def _numeric(values: Sequence[Any]) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)


def _log_axis(kind: str, values: Sequence[Any]) -> bool:
    """A log axis for a log-uniform range, and for positive real values spanning 3x or more."""
    if kind == "loguniform":
        return True
    reals = [float(v) for v in values if isinstance(v, float)]
    return bool(reals) and min(reals) > 0 and max(reals) >= 3 * min(reals)


def plot_sweep(cfg: SweepConfig, rows: Sequence[dict[str, Any]], history: Callable[[str], list[tuple[float, float]]],
               path: Path) -> Path:
    """Validation reward against each swept key (that took two values or more), and a line per
    trial over training."""
    swept = [p for p in cfg.space if len({repr(r.get(p.name)) for r in rows}) > 1]
    n = max(len(swept), 1)
    fig = plt.figure(figsize=(max(6.4, 3.2 * n), 7.0), dpi=110)
    grid = fig.add_gridspec(2, n, height_ratios=(1.0, 1.2))
    personalities = sorted({r["personality"] for r in rows})
    colour = {p: f"C{i}" for i, p in enumerate(personalities)}
    for i, param in enumerate(swept):
        ax = fig.add_subplot(grid[0, i])
        xs = [r.get(param.name) for r in rows]
        labels = None if _numeric(xs) else sorted({str(x) for x in xs})
        positions = xs if labels is None else [labels.index(str(x)) for x in xs]
        for p in personalities:
            pts = [(x, r["val_mean_step_reward"]) for x, r in zip(positions, rows) if r["personality"] == p]
            ax.scatter([x for x, _ in pts], [y for _, y in pts], color=colour[p], s=18, label=p)
        if labels is None and _log_axis(param.kind, xs):
            ax.set_xscale("log")
        if labels is not None:
            ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=7)
        elif param.kind in ("list", "grid", "choice"):  # the values tried, as ticks
            ax.set_xticks(sorted(set(xs)), [f"{v:g}" for v in sorted(set(xs))], fontsize=7)
            ax.minorticks_off()
        ax.set_xlabel(param.name)
        if i == 0:
            ax.set_ylabel("validation mean step reward")
            ax.legend(fontsize=7, title="personality", title_fontsize=7)
        ax.grid(alpha=0.3)
    ax = fig.add_subplot(grid[1, :])
    for k, r in enumerate(rows):
        pts = history(r["trial_id"])
        if pts:
            ax.plot([x for x, _ in pts], [y for _, y in pts], color=f"C{k % 10}", lw=1, alpha=0.85,
                    marker="." if len(pts) < 30 else None, label=f"{r['trial_id']} ({r['personality']})")
    ax.axhline(C.PAPER_DDPG_STEP_REWARD, color="black", ls="--", lw=1,
               label=f"paper, converged (~{C.PAPER_DDPG_STEP_REWARD:g})")
    ax.set_xlabel("training episode")
    ax.set_ylabel("validation mean step reward")
    ax.set_title(f"{len(rows)} trials, one line each", fontsize=9)
    if len(rows) <= 12:
        ax.legend(fontsize=7, loc="best", ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return save_figure(fig, path)
