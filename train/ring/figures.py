"""The figure of ``cf-ring`` (PNG, matplotlib Agg, written atomically): every car's speed over
time, one panel per ring, the controlled cars in black."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from train.plotting import save_figure  # noqa: E402


def ring_figure(runs: dict[str, Any], path: Path, dt_s: float) -> Path:
    """Every car's speed over time, one panel per ring (``interfaces.sumo_ring.RingResult``), the
    controlled cars in black."""
    fig, axes = plt.subplots(len(runs), 1, figsize=(9, 2.6 * len(runs)), sharex=True, squeeze=False)
    for ax, (name, r) in zip(axes[:, 0], runs.items()):
        t = np.arange(r.speed_mps.shape[0]) * dt_s
        for k in range(r.speed_mps.shape[1]):
            controlled = k in r.controlled
            ax.plot(t, r.speed_mps[:, k], lw=1.4 if controlled else 0.5, color="k" if controlled else None,
                    alpha=1.0 if controlled else 0.6)
        ax.set_ylabel("speed (m/s)")
        ax.set_title(f"{name}: speed std {r.summary['speed_std_mps']:.2f} m/s", fontsize=9)
    axes[-1, 0].set_xlabel("time (s)")
    return save_figure(fig, path)
