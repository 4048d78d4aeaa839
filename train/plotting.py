"""What every figure of the project shares: matplotlib's Agg backend (files only: the commands run
headless), one colour per controller, and the atomic save (a temporary file, then a rename, so a
figure is either whole or absent)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from runtime.common.atomic import atomic_path  # noqa: E402

HUMAN = "human"
"""The human drivers' trajectories, drawn beside the controllers."""

COLORS = {HUMAN: "black", "ddpg": "C0", "idm": "C1", "acc": "C2", "mpc": "C3", "idm-calibrated": "C4"}
"""One colour per controller in every figure."""


def save_figure(fig, path: Path) -> Path:
    """Write ``fig`` to ``path`` as PNG, atomically, and close it (also when the write fails)."""
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
    return path
