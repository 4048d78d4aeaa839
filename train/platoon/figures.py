"""The figures of ``cf-platoon`` (PNG, matplotlib Agg, written atomically).

* ``space_time.png``: every vehicle's position against time, coloured by its speed: the
  classic trajectory picture in which a growing dip shows as a band that darkens down the platoon.
* ``gain.png``: the car-to-car gain |Gamma(j w)| (the largest over the followers) per frequency,
  one line per equilibrium speed, with the string-stability bound 1.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402

from runtime.platoon.simulator import PlatoonRun  # noqa: E402
from train.plotting import save_figure  # noqa: E402


def space_time_figure(run: PlatoonRun, path: Path, label: str) -> Path:
    """Positions over time of the first platoon of ``run``, each segment coloured by the speed."""
    pos = run.position_m()[0]
    speed = run.speed_mps[0]
    t = np.arange(pos.shape[1]) * run.dt_s
    fig, ax = plt.subplots(figsize=(9, 5))
    norm = plt.Normalize(speed.min(), speed.max())
    for x, v in zip(pos, speed):
        pts = np.stack([t, x], axis=1)
        lines = LineCollection(np.stack([pts[:-1], pts[1:]], axis=1), cmap="RdYlGn", norm=norm, linewidths=1.5)
        lines.set_array(v[:-1])
        ax.add_collection(lines)
    ax.set_xlim(t[0], t[-1])
    ax.set_ylim(pos.min(), pos.max())
    fig.colorbar(lines, ax=ax, label="speed (m/s)")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("position (m)")
    ax.set_title(f"{label}: {run.n_vehicles} followers behind a leader's dip")
    return save_figure(fig, path)


def gain_figure(sweep: dict[str, Any], path: Path, label: str) -> Path:
    """Largest car-to-car gain over the followers against frequency, a line per equilibrium."""
    gains, eqs, freqs = sweep["gains"], sweep["equilibria_mps"], np.asarray(sweep["frequencies_radps"])
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for k, v in enumerate(eqs):
        with np.errstate(all="ignore"):
            peak = np.nanmax(np.where(np.isfinite(gains[k]), gains[k], -np.inf), axis=1)
        ax.semilogx(freqs, np.where(np.isfinite(peak), peak, np.nan), marker="o", ms=3, label=f"{v:g} m/s")
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xlabel("frequency w (rad/s)")
    ax.set_ylabel("max_i |Gamma_i(jw)|")
    ax.set_title(f"{label}: speed gain car to car")
    ax.legend(fontsize=8, title="equilibrium")
    return save_figure(fig, path)
