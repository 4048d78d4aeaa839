"""The reward curve of a run, like the paper's figure of average step reward per episode."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: training runs headless
import matplotlib.pyplot as plt  # noqa: E402

from runtime.atomic import atomic_path  # noqa: E402


def plot_reward_curve(rows: list[dict], path: str | Path) -> Path:
    """Train and test mean step reward of the deterministic policy (and of the exploring
    policy during training) against training progress in episodes; written atomically."""
    path = Path(path)
    evals = max((int(r["eval"]) for r in rows), default=1)
    x = [r["episode"] - 1 + r["eval"] / evals for r in rows]
    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
    ax.plot(x, [r["explore_mean_step_reward"] for r in rows], color="0.6", lw=1,
            label="training, exploring (training reward)")
    ax.plot(x, [r["train_mean_step_reward"] for r in rows], marker=".", label="training events")
    ax.plot(x, [r["test_mean_step_reward"] for r in rows], marker=".", label="testing events")
    best = [(xi, r["test_mean_step_reward"]) for xi, r in zip(x, rows) if r.get("best")]
    if best:
        ax.plot(*best[-1], marker="*", ms=12, color="C3", ls="none", label="selected model")
    ax.set_xlabel("training episode")
    ax.set_ylabel("average step reward")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.tight_layout()
    try:
        with atomic_path(path) as tmp:  # the temp name ends in .tmp: name the format
            fig.savefig(tmp, format=path.suffix[1:] or "png")
    finally:
        plt.close(fig)
    return path
