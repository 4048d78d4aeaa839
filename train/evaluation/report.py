"""The markdown report of an evaluation: the table, the paper's numbers beside ours, and
plain statements of where the learned controller beats the classical ones and where not."""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.common.atomic import write_text_atomic
from train.evaluation.evaluate import CLASSICAL, HUMAN, Evaluation

# metric -> +1 when higher is better, -1 when lower is better (what "beats" means)
BETTER = {"collisions": -1, "min_ttc_below_5s_share": -1, "headway_1_2s_share": +1, "jerk_abs_p99_mps3": -1,
          "mean_step_reward": +1}
LABELS = {
    "collisions": "collisions", "min_ttc_below_5s_share": "events with min TTC < 5 s",
    "headway_1_2s_share": "steps with headway in 1-2 s", "jerk_abs_p99_mps3": "abs jerk p99 (m/s^3)",
    "mean_step_reward": "mean step reward",
}


def pct(x, digits: int = 1) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{100 * x:.{digits}f} %"


def num(x, digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return str(x) if isinstance(x, int) else f"{x:.{digits}f}"


def best_classical(metrics: dict[str, dict]) -> str | None:
    """The classical controller with the highest mean step reward (the paper's objective)."""
    cands = [k for k in CLASSICAL if k in metrics and math.isfinite(metrics[k]["mean_step_reward"])]
    return max(cands, key=lambda k: (-metrics[k]["collisions"], metrics[k]["mean_step_reward"])) if cands else None


def comparison_lines(metrics: dict[str, dict]) -> list[str]:
    """Plain statements: where DDPG beats the classical controllers and where it does not."""
    classical = [k for k in CLASSICAL if k in metrics]
    if "ddpg" not in metrics:
        return ["DDPG was not evaluated here, so there is no verdict on the learned controller."]
    if not classical:
        return ["No classical controller was evaluated here, so there is no comparison."]
    d = metrics["ddpg"]
    beats, loses = [], []
    lines = []
    for key, sign in BETTER.items():
        fmt = pct if key.endswith("share") else num
        wins = [k for k in classical if sign * (d[key] - metrics[k][key]) > 1e-12]
        worse = [k for k in classical if sign * (metrics[k][key] - d[key]) > 1e-12]
        best = max(classical, key=lambda k: sign * metrics[k][key])
        if not worse:
            beats.append(LABELS[key])
            tied = [k for k in classical if k not in wins]
            lines.append(f"- **{LABELS[key]}**: DDPG {fmt(d[key])} is the best"
                         + (f" (tied with {', '.join(tied)})" if tied else "")
                         + f"; best classical {best} {fmt(metrics[best][key])}.")
        else:
            loses.append(LABELS[key])
            lines.append(f"- **{LABELS[key]}**: DDPG {fmt(d[key])} is beaten by "
                         + ", ".join(f"{k} ({fmt(metrics[k][key])})" for k in worse) + ".")
    summary = []
    summary.append("The learned controller beats (or ties) every classical controller on: "
                   + (", ".join(beats) if beats else "nothing") + ".")
    summary.append("It does not on: " + (", ".join(loses) if loses else "nothing") + ".")
    dominating = [k for k in classical
                  if all(sign * (metrics[k][key] - d[key]) >= -1e-12 for key, sign in BETTER.items())
                  and any(sign * (metrics[k][key] - d[key]) > 1e-12 for key, sign in BETTER.items())]
    if dominating:
        summary.append(f"{', '.join(dominating)} is at least as good as DDPG on every one of these metrics and better "
                       "on some: on these events the learned controller is not worth shipping over it.")
    else:
        summary.append("No classical controller is at least as good as DDPG on every one of these metrics: each "
                       "one that beats it somewhere loses to it elsewhere (table below).")
    # one row per classical controller: is DDPG better, worse or the same on each metric
    table = ["", "DDPG against each classical controller (DDPG's value first):", "",
             "| DDPG vs | " + " | ".join(LABELS[k] for k in BETTER) + " |", "|---" * (len(BETTER) + 1) + "|"]
    for k in classical:
        cells = []
        for key, sign in BETTER.items():
            diff = sign * (d[key] - metrics[k][key])
            verdict = "better" if diff > 1e-12 else ("worse" if diff < -1e-12 else "same")
            fmt = pct if key.endswith("share") else num
            cells.append(f"{verdict} ({fmt(d[key])} vs {fmt(metrics[k][key])})")
        table.append(f"| {k} | " + " | ".join(cells) + " |")
    return summary + table + [""] + lines


def write_report(path: Path, ev: Evaluation, command: str, split_desc: str, figures: dict[str, Path],
                 mpc_single_s: list[float] | None, model_path: Path | None = None) -> Path:
    m = ev.metrics
    lines = [f"# Evaluation: {len(ev.events)} events ({split_desc})", "", f"Command: `{command}`", ""]
    if "ddpg" in m:
        from runtime.common.atomic import sha256_file
        from runtime.controllers.onnx_policy import default_model_path

        model = Path(model_path) if model_path else default_model_path()
        digest = sha256_file(model)
        lines += [f"DDPG model: `{model.name}` (sha256 `{digest[:16]}...`).", ""]
    lines += ["Every controller drove every event closed loop (`runtime.simulation.rollout`, the training "
              "kinematics) and was scored by `runtime.scoring.metrics.score`, like the human drivers' recorded trajectories.",
              "",
              "| controller | events | steps | collisions | min TTC < 5 s | headway 1-2 s | headway p1 (s) | "
              "headway p99 (s) | abs jerk p99 (m/s^3) | mean step reward | speed ratio | spacing RMSE (m) | wall (s) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, x in m.items():
        lines.append(f"| {name} | {x['events']} | {x['steps']} | {x['collisions']} | "
                     f"{pct(x['min_ttc_below_5s_share'])} | {pct(x['headway_1_2s_share'])} | "
                     f"{num(x['headway_p1_s'], 2)} | {num(x['headway_p99_s'], 2)} | "
                     f"{num(x['jerk_abs_p99_mps3'], 2)} | {num(x['mean_step_reward'])} | "
                     f"{num(x['mean_speed_ratio'])} | {num(x['spacing_rmse_m'], 2)} | "
                     f"{ev.wall_s.get(name, float('nan')):.2f} |")
    if ev.envelope.enabled:
        shares = ", ".join(f"{k} {pct(x['envelope_intervention_share'], 2)}" for k, x in m.items()
                           if x.get("envelope_intervention_share") is not None)
        lines += ["", f"Under the runtime's safety envelope (`runtime.safety.envelope`, RSS safe distance; `--envelope off` "
                  f"scores the controllers alone). Steps in which it changed the command: {shares}."]
    else:
        lines += ["", "Without the safety envelope (`--envelope off`): the controllers alone."]
    d, h = m.get("ddpg"), m.get(HUMAN)
    lines += ["", "## The paper's numbers beside ours", "",
              "| claim (Zhu et al. 2020, Results) | paper | ours |", "|---|---|---|"]
    lines.append(f"| DDPG events with minimum TTC < 5 s | {pct(C.PAPER_DDPG_MIN_TTC_BELOW_5S_SHARE, 0)} | "
                 f"{pct(d['min_ttc_below_5s_share']) if d else 'n/a'} |")
    lines.append(f"| human events with minimum TTC < 5 s | {pct(C.PAPER_HUMAN_MIN_TTC_BELOW_5S_SHARE, 0)} | "
                 f"{pct(h['min_ttc_below_5s_share']) if h else 'n/a'} |")
    lines.append(f"| DDPG headway | always within {C.HEADWAY_BAND_S[0]:g}-{C.HEADWAY_BAND_S[1]:g} s | "
                 + (f"{pct(d['headway_1_2s_share'])} of steps in 1-2 s; p1-p99 {num(d['headway_p1_s'], 2)}-"
                    f"{num(d['headway_p99_s'], 2)} s" if d else "n/a") + " |")
    lo, hi = C.PAPER_HUMAN_HEADWAY_RANGE_S
    lines.append(f"| human headway | {lo:g}-{hi:g} s, many < 1 s and > 3 s | "
                 + (f"{pct(h['headway_1_2s_share'])} of steps in 1-2 s; p1-p99 {num(h['headway_p1_s'], 2)}-"
                    f"{num(h['headway_p99_s'], 2)} s" if h else "n/a") + " |")
    lines.append(f"| DDPG jerk | within +-{C.PAPER_DDPG_JERK_RANGE_MPS3:g} m/s^3 | "
                 f"{'abs jerk p99 ' + num(d['jerk_abs_p99_mps3'], 2) + ' m/s^3' if d else 'n/a'} |")
    lines.append(f"| human jerk | within +-{C.PAPER_HUMAN_JERK_RANGE_MPS3:g} m/s^3 | "
                 f"{'abs jerk p99 ' + num(h['jerk_abs_p99_mps3'], 2) + ' m/s^3' if h else 'n/a'} |")
    lines.append(f"| DDPG mean step reward (converged) | about {C.PAPER_DDPG_STEP_REWARD:g} | "
                 f"{num(d['mean_step_reward']) if d else 'n/a'} |")
    lines += ["", "The paper's DDPG was trained on 1,341 NGSIM events (its own 70/30 split); ours on the 557 public "
              "ones, so the shares are comparable in kind, not to the digit.", "",
              "## Where the learned controller beats the classical ones, and where not", ""]
    lines += comparison_lines(m)
    if "spacing_rmse_m" in next(iter(m.values()), {}):
        rm = {k: x["spacing_rmse_m"] for k, x in m.items() if k != HUMAN}
        if rm:
            closest = min(rm, key=rm.get)
            lines += ["", f"Closest to the human spacing (not a goal of the reward, a measure of human-likeness): "
                      f"{closest} ({num(rm[closest], 2)} m RMSE)."]
    if ev.mpc_solve_s:
        t = np.array(ev.mpc_solve_s) * 1e3
        n = len(ev.events)
        lines += ["", "## MPC solve time", "",
                  f"One warm-started OSQP problem for all {n} events per step (block-diagonal, "
                  f"{len(t)} steps): p50 {np.percentile(t, 50):.2f} ms, p99 {np.percentile(t, 99):.2f} ms per step "
                  f"({1e3 * np.percentile(t, 50) / n:.1f} us per event-step at p50)."]
        if mpc_single_s:
            s = np.array(mpc_single_s) * 1e6
            lines.append(f"One event alone (batch of 1, the runtime's case, {len(s)} steps): "
                         f"p50 {np.percentile(s, 50):.0f} us, p99 {np.percentile(s, 99):.0f} us per step.")
    if figures:
        lines += ["", "## Figures", ""]
        base = path.parent.resolve()
        titles = {"min_ttc_cdf": "CDF of the minimum TTC per event (5 s line)", "headway_hist": "Time headway",
                  "jerk_hist": "Jerk", "example_events": "Two example events",
                  "reward_curve": "Reward curve of the training run"}
        for key, f in figures.items():
            lines += [f"### {titles.get(key, key)}", "", f"![{key}]({os.path.relpath(Path(f).resolve(), base)})", ""]
    return write_text_atomic(path, "\n".join(lines).rstrip() + "\n")


