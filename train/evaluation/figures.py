"""The paper's result figures, for every controller and the human drivers (PNG, matplotlib Agg).

* ``min_ttc_cdf.png``: CDF of each event's minimum TTC, with the 5 s line (paper, Fig. ttcres).
* ``headway_hist.png``: histograms of the time headway at every step (Fig. hdwres).
* ``jerk_hist.png``: histograms of the jerk at every step (Fig. jerkres).
* ``example_events.png``: two events, speed, spacing, acceleration and jerk against time for
  the human, DDPG and the best classical controller (Fig. jerkdemo).
* ``reward_curve.png``: mean step reward per training episode, from a run's metrics.csv
  (a line per agent of a population) (Fig. train): the learner's own figure
  (``train.rl.reward_curve``), which the trainer draws into its run folder after every episode.

Every quantity comes from the same trajectories the metrics are computed from
(``runtime.scoring.metrics``): headway S / v, a = dv/dt and jerk = da/dt of the realised speed.
Files are written atomically (temp file, then rename).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from train.plotting import COLORS, HUMAN, save_figure  # first: matplotlib's Agg backend
import matplotlib.pyplot as plt  # noqa: E402

from runtime import constants as C  # noqa: E402
from runtime.scoring.metrics import min_ttc_per_event_s  # noqa: E402
from runtime.scoring.reward import time_headway_s  # noqa: E402
from runtime.simulation import Trajectories  # noqa: E402
from train.rl.reward_curve import plot_reward_curve  # noqa: E402

TTC_AXIS_MAX_S = 30.0
HEADWAY_BINS_S = np.linspace(0.0, 6.0, 61)
JERK_BINS_MPS3 = np.linspace(-15.0, 15.0, 61)


def _style(name: str, order: Sequence[str]) -> dict:
    if name in COLORS:
        return {"color": COLORS[name], "lw": 2.0 if name == HUMAN else 1.5}
    others = [k for k in order if k not in COLORS]
    return {"color": f"C{(5 + others.index(name)) % 10}", "lw": 1.5}


def step_headways_s(traj: Trajectories) -> np.ndarray:
    """Finite headways S / v of every valid step."""
    valid = np.arange(traj.spacing_m.shape[1])[None, :] < traj.lengths[:, None]
    h = time_headway_s(traj.spacing_m, traj.follower_speed_mps)[valid]
    return h[np.isfinite(h)]


def accel_jerk(traj: Trajectories, dt_s: float = C.DT_S) -> tuple[np.ndarray, np.ndarray]:
    """a = dv/dt (N, T-1) and jerk = da/dt (N, T-2) of the realised speed, NaN beyond each event."""
    v = traj.follower_speed_mps
    a = np.diff(v, axis=1) / dt_s
    j = np.diff(a, axis=1) / dt_s
    cols = np.arange(v.shape[1])[None, :]
    a = np.where(cols[:, :-1] < traj.lengths[:, None] - 1, a, np.nan)
    j = np.where(cols[:, :-2] < traj.lengths[:, None] - 2, j, np.nan)
    return a, j


def step_jerks_mps3(traj: Trajectories) -> np.ndarray:
    j = accel_jerk(traj)[1]
    return j[np.isfinite(j)]


def plot_min_ttc_cdf(trajs: Mapping[str, Trajectories], path: Path) -> Path:
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    order = list(trajs)
    for name, traj in trajs.items():
        ttc = np.sort(min_ttc_per_event_s(traj))
        share = np.arange(1, len(ttc) + 1) / len(ttc)
        below = (ttc < C.MIN_TTC_DANGER_S).mean()
        # events that never close in (TTC = inf) sit beyond the axis: the curve ends below 1
        ax.step(np.minimum(ttc, TTC_AXIS_MAX_S * 2), share, where="post",
                label=f"{name} ({100 * below:.0f} % < {C.MIN_TTC_DANGER_S:g} s)", **_style(name, order))
    ax.axvline(C.MIN_TTC_DANGER_S, color="C3", ls="--", lw=1)
    ax.set_xlim(0, TTC_AXIS_MAX_S)
    ax.set_ylim(0, 1)
    ax.set_xlabel("minimum TTC of the event (s)")
    ax.set_ylabel("cumulative share of events")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return save_figure(fig, path)


def _hist_grid(values: Mapping[str, np.ndarray], bins: np.ndarray, xlabel: str, band: tuple[float, float] | None,
               path: Path) -> Path:
    n = len(values)
    cols = min(n, 3)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 2.6 * rows), dpi=120, squeeze=False, sharex=True)
    order = list(values)
    for ax, (name, x) in zip(axes.ravel(), values.items()):
        ax.hist(np.clip(x, bins[0], bins[-1]), bins=bins, density=True, color=_style(name, order)["color"], alpha=0.8)
        if band:
            ax.axvspan(*band, color="C2", alpha=0.12)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.set_ylabel("density", fontsize=8)
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    fig.tight_layout()
    return save_figure(fig, path)


def plot_headway_hist(trajs: Mapping[str, Trajectories], path: Path) -> Path:
    return _hist_grid({k: step_headways_s(t) for k, t in trajs.items()}, HEADWAY_BINS_S, "time headway (s)",
                      C.HEADWAY_BAND_S, path)


def plot_jerk_hist(trajs: Mapping[str, Trajectories], path: Path) -> Path:
    return _hist_grid({k: step_jerks_mps3(t) for k, t in trajs.items()}, JERK_BINS_MPS3, "jerk (m/s$^3$)", None, path)


def example_event_indices(human: Trajectories) -> list[int]:
    """Two events, chosen by rule: the one whose human driver comes closest to a collision
    (lowest minimum TTC), and the one with the median human |jerk| (a typical event)."""
    ttc = min_ttc_per_event_s(human)
    j = np.abs(accel_jerk(human)[1])
    with np.errstate(invalid="ignore"):
        mean_j = np.nanmean(np.where(np.isfinite(j), j, np.nan), axis=1)
    mean_j = np.where(np.isfinite(mean_j), mean_j, 0.0)
    first = int(np.argmin(ttc))
    order = np.argsort(mean_j)
    typical = [int(i) for i in order[len(order) // 2:]] + [int(i) for i in order[: len(order) // 2][::-1]]
    second = next((i for i in typical if i != first), first)
    return [first, second] if second != first else [first]


def plot_example_events(trajs: Mapping[str, Trajectories], events: Sequence[int], path: Path,
                        labels: Sequence[str] | None = None) -> Path:
    """Speed, spacing, acceleration, jerk against time; one column per event."""
    rows = ("speed (m/s)", "spacing (m)", "acceleration (m/s$^2$)", "jerk (m/s$^3$)")
    fig, axes = plt.subplots(len(rows), len(events), figsize=(5.0 * len(events), 8.0), dpi=110, squeeze=False,
                             sharex="col")
    order = list(trajs)
    for c, e in enumerate(events):
        for name, traj in trajs.items():
            n = int(traj.lengths[e])
            t = np.arange(n) * C.DT_S
            a, j = accel_jerk(traj)
            series = (traj.follower_speed_mps[e, :n], traj.spacing_m[e, :n], a[e, : n - 1], j[e, : n - 2])
            for r, y in enumerate(series):
                axes[r, c].plot(t[: len(y)], y, label=name, **_style(name, order))
            if name == HUMAN:
                axes[0, c].plot(t, traj.leader_speed_mps[e, :n], color="0.6", ls=":", lw=1.2, label="leader")
        axes[0, c].set_title(labels[c] if labels else f"event {e}", fontsize=9)
        axes[-1, c].set_xlabel("time (s)")
        for r, name in enumerate(rows):
            axes[r, c].set_ylabel(name, fontsize=8)
            axes[r, c].grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.tight_layout()
    return save_figure(fig, path)


FIGURE_FILES: dict[str, str] = {
    "min_ttc_cdf": "min_ttc_cdf.png",
    "headway_hist": "headway_hist.png",
    "jerk_hist": "jerk_hist.png",
    "example_events": "example_events.png",
    "reward_curve": "reward_curve.png",
}
"""The file name of every figure that :func:`write_figures` may write (cf-eval checks them first)."""


def write_figures(trajs: Mapping[str, Trajectories], out_dir: Path, best_classical: str | None,
                  run_dir: Path | None = None, event_names: Sequence[str] | None = None) -> dict[str, Path]:
    """All figures into ``out_dir``; returns figure name -> file. ``event_names`` label the
    example events (e.g. "testSet.mat #12"), by position in the trajectories."""
    out = {name: Path(out_dir) / file for name, file in FIGURE_FILES.items()}
    files = {
        "min_ttc_cdf": plot_min_ttc_cdf(trajs, out["min_ttc_cdf"]),
        "headway_hist": plot_headway_hist(trajs, out["headway_hist"]),
        "jerk_hist": plot_jerk_hist(trajs, out["jerk_hist"]),
    }
    if HUMAN in trajs:
        shown = [HUMAN] + [k for k in ("ddpg", best_classical) if k and k in trajs and k != HUMAN]
        picked = example_event_indices(trajs[HUMAN])
        names = ["lowest human minimum TTC", "median human |jerk|"][: len(picked)]
        files["example_events"] = plot_example_events({k: trajs[k] for k in shown}, picked,
                                                      out["example_events"],
                                                      [f"{event_names[e] if event_names else f'event {e}'}: {n}"
                                                       for e, n in zip(picked, names)])
    if run_dir is not None:
        files["reward_curve"] = plot_reward_curve(run_dir, out["reward_curve"])
    return files
