"""`cf-eval`: score the learned controller, the classical ones and the human drivers alike.

    cf-eval --json runs/eval.json --figures runs/eval --report runs/eval/report.md
    cf-eval --events my_events.csv --model my.onnx --controllers ddpg,mpc,human --json out.json

Every controller drives every event closed loop through ``runtime.simulation.rollout``
(the training kinematics, all events at once, deterministic) and is scored by
``runtime.metrics.score``, the module that also scores the humans (their recorded
trajectories, ``Trajectories.human``). The JSON holds exactly
``{"events": N, "controllers": {name: {METRIC: value}}}`` with the keys of
``EVAL_KEYS``; the report adds the paper's numbers beside ours, says where the learned
controller beats the classical ones and where it does not, and the MPC's solve times.

Errors (unreadable events, a model that does not load or fit, a bad option) print one
line on stderr and exit with status 2.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.atomic import write_json_atomic, write_text_atomic
from runtime.contracts import Controller, ControllerBase
from runtime.data.events import EventDataError, EventSet, load_events
from runtime.data.ngsim import DATA_DIR_ENV, require_event_files
from runtime.data.split import load_split, split_for
from runtime.metrics import score
from runtime.simulation import Trajectories, rollout

PROG = "cf-eval"
HUMAN = "human"
DEFAULT_CONTROLLERS = ("ddpg", "idm", "idm-calibrated", "acc", "mpc", HUMAN)
CLASSICAL = ("idm", "idm-calibrated", "acc", "mpc")
EVAL_KEYS: tuple[str, ...] = (
    "events", "steps", "collisions", "min_ttc_below_5s_share", "headway_1_2s_share", "headway_p1_s",
    "headway_p99_s", "jerk_abs_p99_mps3", "mean_step_reward", "mean_speed_ratio", "spacing_rmse_m",
)
"""The metric keys of the JSON, per controller (scripts read them; runtime.metrics defines them)."""


# metric -> +1 when higher is better, -1 when lower is better (what "beats" means)
BETTER = {"collisions": -1, "min_ttc_below_5s_share": -1, "headway_1_2s_share": +1, "jerk_abs_p99_mps3": -1,
          "mean_step_reward": +1}
LABELS = {
    "collisions": "collisions", "min_ttc_below_5s_share": "events with min TTC < 5 s",
    "headway_1_2s_share": "steps with headway in 1-2 s", "jerk_abs_p99_mps3": "abs jerk p99 (m/s^3)",
    "mean_step_reward": "mean step reward",
}


class CliError(Exception):
    """Bad input found by cf-eval itself; printed as one line."""


class _Progress(ControllerBase):
    """Counts the steps of a rollout on a progress bar; passes everything else through."""

    def __init__(self, inner: Controller, bar) -> None:
        self.inner, self.bar, self.name = inner, bar, getattr(inner, "name", "controller")

    def reset(self, n: int) -> None:
        self.inner.reset(n)

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.bar.update(1)
        return self.inner.act(obs)


@dataclass
class Evaluation:
    """What one evaluation produced: metrics, trajectories and run facts per controller."""

    events: EventSet
    metrics: dict[str, dict] = field(default_factory=dict)
    trajectories: dict[str, Trajectories] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)
    mpc_solve_s: list[float] = field(default_factory=list)

    def as_json(self) -> dict:
        return {"events": len(self.events),
                "controllers": {k: {key: _finite(m[key]) for key in EVAL_KEYS} for k, m in self.metrics.items()}}


def _finite(x):
    """JSON has no NaN: undefined metrics are null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def parse_controllers(text: str) -> list[str]:
    from runtime.controllers import available_controllers

    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise CliError("--controllers: give at least one name")
    known = set(available_controllers()) | {HUMAN}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise CliError(f"--controllers: unknown {', '.join(unknown)}; available: {', '.join(sorted(known))}")
    if len(set(names)) != len(names):
        raise CliError("--controllers: a name is given twice")
    return names


def make(name: str, model_path: Path | None) -> Controller:
    """A controller by registry name; a model that does not load becomes a CliError."""
    from runtime.controllers import make_controller

    try:
        return make_controller(name, model_path=str(model_path) if (model_path and name == "ddpg") else None)
    except FileNotFoundError as exc:
        hint = " (no shipped model yet? pass --model FILE.onnx or leave ddpg out of --controllers)" if name == "ddpg" \
            else ""
        raise CliError(f"{name}: {exc}{hint}") from None
    except (ValueError, OSError) as exc:
        raise CliError(f"{name}: {exc}") from None


def evaluate(events: EventSet, controllers: Sequence[str], model_path: Path | None = None,
             progress: bool = True) -> Evaluation:
    """Roll out and score every controller (and the humans) on ``events``."""
    from tqdm import tqdm

    ev = list(events)
    human = Trajectories.human(ev)
    out = Evaluation(events)
    steps_each = int(max(e.steps for e in ev)) - 1
    built = {name: make(name, model_path) for name in controllers if name != HUMAN}  # fail before any work
    with tqdm(total=steps_each * len(built), desc=PROG, unit="step", disable=not progress, leave=False) as bar:
        for name in controllers:
            t0 = time.perf_counter()
            if name == HUMAN:
                traj = human
            else:
                bar.set_description(f"{PROG} {name}")
                ctrl = built[name]
                try:
                    traj = rollout(_Progress(ctrl, bar), ev)
                except ValueError as exc:  # e.g. an ONNX model whose input does not fit
                    raise CliError(f"{name}: the controller failed on these events: {exc}") from None
                out.mpc_solve_s = list(getattr(ctrl, "solve_times_s", [])) or out.mpc_solve_s
                bar.update(steps_each * (list(built).index(name) + 1) - bar.n)
            out.trajectories[name] = traj
            out.metrics[name] = score(traj, human)
            out.wall_s[name] = time.perf_counter() - t0
    return out


def mpc_single_event_times_s(event, max_steps: int = 300) -> list[float]:
    """Per-step solve times of the MPC driving one event alone (a batch of 1: the runtime's case)."""
    from runtime.controllers import make_controller

    ctrl = make_controller("mpc")
    rollout(ctrl, [event.matrix[: max_steps + 1]])
    return list(ctrl.solve_times_s)


# --- the report --------------------------------------------------------------------------

def _pct(x, digits: int = 1) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{100 * x:.{digits}f} %"


def _num(x, digits: int = 3) -> str:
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
        fmt = _pct if key.endswith("share") else _num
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
            fmt = _pct if key.endswith("share") else _num
            cells.append(f"{verdict} ({fmt(d[key])} vs {fmt(metrics[k][key])})")
        table.append(f"| {k} | " + " | ".join(cells) + " |")
    return summary + table + [""] + lines


def write_report(path: Path, ev: Evaluation, command: str, split_desc: str, figures: dict[str, Path],
                 mpc_single_s: list[float] | None, model_path: Path | None = None) -> Path:
    m = ev.metrics
    lines = [f"# Evaluation: {len(ev.events)} events ({split_desc})", "", f"Command: `{command}`", ""]
    if "ddpg" in m:
        from runtime.controllers.onnx_policy import default_model_path
        from runtime.data.download import sha256_file

        model = Path(model_path) if model_path else default_model_path()
        digest = sha256_file(model)
        lines += [f"DDPG model: `{model.name}` (sha256 `{digest[:16]}...`).", ""]
    lines += ["Every controller drove every event closed loop (`runtime.simulation.rollout`, the training "
              "kinematics) and was scored by `runtime.metrics.score`, like the human drivers' recorded trajectories.",
              "",
              "| controller | events | steps | collisions | min TTC < 5 s | headway 1-2 s | headway p1 (s) | "
              "headway p99 (s) | abs jerk p99 (m/s^3) | mean step reward | speed ratio | spacing RMSE (m) | wall (s) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, x in m.items():
        lines.append(f"| {name} | {x['events']} | {x['steps']} | {x['collisions']} | "
                     f"{_pct(x['min_ttc_below_5s_share'])} | {_pct(x['headway_1_2s_share'])} | "
                     f"{_num(x['headway_p1_s'], 2)} | {_num(x['headway_p99_s'], 2)} | "
                     f"{_num(x['jerk_abs_p99_mps3'], 2)} | {_num(x['mean_step_reward'])} | "
                     f"{_num(x['mean_speed_ratio'])} | {_num(x['spacing_rmse_m'], 2)} | "
                     f"{ev.wall_s.get(name, float('nan')):.2f} |")
    d, h = m.get("ddpg"), m.get(HUMAN)
    lines += ["", "## The paper's numbers beside ours", "",
              "| claim (Zhu et al. 2020, Results) | paper | ours |", "|---|---|---|"]
    lines.append(f"| DDPG events with minimum TTC < 5 s | {_pct(C.PAPER_DDPG_MIN_TTC_BELOW_5S_SHARE, 0)} | "
                 f"{_pct(d['min_ttc_below_5s_share']) if d else 'n/a'} |")
    lines.append(f"| human events with minimum TTC < 5 s | {_pct(C.PAPER_HUMAN_MIN_TTC_BELOW_5S_SHARE, 0)} | "
                 f"{_pct(h['min_ttc_below_5s_share']) if h else 'n/a'} |")
    lines.append(f"| DDPG headway | always within {C.HEADWAY_BAND_S[0]:g}-{C.HEADWAY_BAND_S[1]:g} s | "
                 + (f"{_pct(d['headway_1_2s_share'])} of steps in 1-2 s; p1-p99 {_num(d['headway_p1_s'], 2)}-"
                    f"{_num(d['headway_p99_s'], 2)} s" if d else "n/a") + " |")
    lo, hi = C.PAPER_HUMAN_HEADWAY_RANGE_S
    lines.append(f"| human headway | {lo:g}-{hi:g} s, many < 1 s and > 3 s | "
                 + (f"{_pct(h['headway_1_2s_share'])} of steps in 1-2 s; p1-p99 {_num(h['headway_p1_s'], 2)}-"
                    f"{_num(h['headway_p99_s'], 2)} s" if h else "n/a") + " |")
    lines.append(f"| DDPG jerk | within +-{C.PAPER_DDPG_JERK_RANGE_MPS3:g} m/s^3 | "
                 f"{'abs jerk p99 ' + _num(d['jerk_abs_p99_mps3'], 2) + ' m/s^3' if d else 'n/a'} |")
    lines.append(f"| human jerk | within +-{C.PAPER_HUMAN_JERK_RANGE_MPS3:g} m/s^3 | "
                 f"{'abs jerk p99 ' + _num(h['jerk_abs_p99_mps3'], 2) + ' m/s^3' if h else 'n/a'} |")
    lines.append(f"| DDPG mean step reward (converged) | about {C.PAPER_DDPG_STEP_REWARD:g} | "
                 f"{_num(d['mean_step_reward']) if d else 'n/a'} |")
    lines += ["", "The paper's DDPG was trained on 1,341 NGSIM events (its own 70/30 split); ours on the 557 public "
              "ones, so the shares are comparable in kind, not to the digit.", "",
              "## Where the learned controller beats the classical ones, and where not", ""]
    lines += comparison_lines(m)
    if "spacing_rmse_m" in next(iter(m.values()), {}):
        rm = {k: x["spacing_rmse_m"] for k, x in m.items() if k != HUMAN}
        if rm:
            closest = min(rm, key=rm.get)
            lines += ["", f"Closest to the human spacing (not a goal of the reward, a measure of human-likeness): "
                      f"{closest} ({_num(rm[closest], 2)} m RMSE)."]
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


# --- the command --------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Score the DDPG controller, the classical baselines (IDM, calibrated IDM, linear ACC, MPC ACC) "
        "and the human drivers on the same events, closed loop with the training kinematics, and reproduce the "
        "paper's figures (Zhu et al. 2020).",
    )
    p.add_argument("--events", nargs="+", type=Path, metavar="FILE",
                   help=f"event files (.mat, .npy, .csv, .parquet). Default: the NGSIM files in the data folder "
                   f"(${DATA_DIR_ENV}, else ./data/ngsim)")
    p.add_argument("--model", type=Path, metavar="FILE.onnx",
                   help="the ONNX model run as 'ddpg' (default: the shipped runtime/assets/ddpg_default.onnx)")
    p.add_argument("--controllers", default=",".join(DEFAULT_CONTROLLERS), metavar="LIST",
                   help=f"comma-separated names, in table order (default {','.join(DEFAULT_CONTROLLERS)}); "
                   "'human' is the recorded drivers")
    p.add_argument("--split", choices=("test", "all"),
                   help="score the test split only, or all events (default: all with --events, else test)")
    p.add_argument("--split-file", type=Path, metavar="FILE",
                   help="train/test split JSON (default: the shipped split, or a seeded one for other events)")
    p.add_argument("--json", type=Path, required=True, metavar="OUT.json",
                   help='write {"events": N, "controllers": {name: {metric: value}}} here')
    p.add_argument("--figures", type=Path, metavar="DIR", help="write the paper's figures (PNG) into DIR")
    p.add_argument("--report", type=Path, metavar="FILE.md",
                   help="write a markdown report: table, paper's numbers beside ours, verdict, figures")
    p.add_argument("--run-dir", type=Path, metavar="runs/NAME",
                   help="a training run folder; its metrics.csv gives the reward-curve figure (needs --figures)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _load(args) -> tuple[EventSet, str]:
    files = args.events or require_event_files()
    for f in files:
        if not Path(f).is_file():
            raise CliError(f"--events: {f}: no such file")
    events = load_events(files)
    split = args.split or ("all" if args.events else "test")
    if split == "all":
        return events, "all events"
    s = split_for(events, args.split_file)
    if args.split_file is None and s.sha256 != load_split().sha256:
        print(f"{PROG}: note: the shipped split does not cover these events; using a new seeded 70/30 split "
              f"(seed 0) of them", file=sys.stderr)
    _, test = s.apply(events)
    if len(test) == 0:
        raise CliError("--split test: no test events in these files")
    return test, f"test split {s.sha256[:12]}"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    command = "cf-eval " + " ".join(argv if argv is not None else sys.argv[1:])
    try:
        controllers = parse_controllers(args.controllers)
        if args.model is not None:
            if "ddpg" not in controllers:
                raise CliError("--model is the 'ddpg' controller's model, but ddpg is not in --controllers")
            if not args.model.is_file():
                raise CliError(f"--model: {args.model}: no such file")
        if args.run_dir is not None and args.figures is None:
            raise CliError("--run-dir draws the reward curve, which needs --figures DIR")
        events, split_desc = _load(args)
        ev = evaluate(events, controllers, args.model, progress=not args.no_progress)
        figures: dict[str, Path] = {}
        if args.figures is not None:
            from train.figures import write_figures

            names = [f"{Path(e.source).name} #{e.index}" for e in ev.events]
            figures = write_figures(ev.trajectories, args.figures, best_classical(ev.metrics), args.run_dir, names)
    except (CliError, EventDataError, FileNotFoundError) as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # e.g. a run folder without a usable metrics.csv
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    body = ev.as_json()
    write_json_atomic(args.json, body, indent=1, allow_nan=False)
    if args.report is not None:
        single = mpc_single_event_times_s(ev.events[0]) if ev.mpc_solve_s else None
        write_report(args.report, ev, command, split_desc, figures, single, args.model)
    width = max(len(k) for k in body["controllers"])
    print(f"{'controller':<{width}}  collisions  minTTC<5s  hw1-2s  |jerk|p99  reward  spacingRMSE")
    for name, x in body["controllers"].items():
        print(f"{name:<{width}}  {x['collisions']:>10}  {_pct(x['min_ttc_below_5s_share']):>9}  "
              f"{_pct(x['headway_1_2s_share']):>6}  {_num(x['jerk_abs_p99_mps3'], 2):>9}  "
              f"{_num(x['mean_step_reward']):>6}  {_num(x['spacing_rmse_m'], 2):>11}")
    print(f"wrote {args.json}" + (f", {args.report}" if args.report else "")
          + (f", {len(figures)} figures in {args.figures}" if figures else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
