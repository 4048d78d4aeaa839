"""Fit the classical baselines on the training split, once; the results ship as package data.

    python -m train.calibration.baselines            # writes runtime/assets/{idm_calibrated,acc_tuned}.json

* ``idm-calibrated``: the IDM parameters (v0, T, s0, a, b; delta = 4 fixed) that minimise
  the spacing RMSE between the closed-loop IDM follower and the human driver over all
  steps of all training events, one parameter set for all drivers, as in the
  car-following calibration literature (e.g. Punzo, Zheng and Montanino 2021, "About
  calibration of car-following dynamics of automated and human-driven vehicles",
  Transportation Research Part C 128, who recommend a spacing-based measure of fit). An
  event in which the model collides is charged the human spacing itself (the model's
  spacing counts as 0) for the rest of the event, so a collision cannot shorten the
  error sum.
* ``acc``: the time gap, standstill gap and the two gains of the linear ACC
  (``runtime.controllers.acc``) that maximise the paper's mean step reward (``runtime.scoring.metrics.score``)
  on the training split, each colliding event costing 1 (more than the whole reward gap
  between the textbook and the tuned gains), so the optimum is collision-free.

Both run every candidate closed loop through ``runtime.simulation.rollout`` (all training
events at once) and search with scipy's ``differential_evolution`` (seeded, so the
result is reproducible) followed by a bounded Nelder-Mead polish.

* ``mpc``: the MPC keeps the cost scales, horizon and bounds of the authors' notebook
  (``runtime.controllers.mpc``); only its gap policy, the time gap and standstill gap of the
  gap-error term (the two parameters the ACC's gap policy has too), is chosen on the
  training split for the paper's reward, over a small grid (one MPC rollout of the
  training split takes seconds, too slow for a population search).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import optimize

from runtime.common.atomic import write_json_atomic
from runtime.contracts import Controller
from runtime.controllers.acc import ACC_TUNED_FILE, AccController, AccParams
from runtime.controllers.idm import IdmController, IdmParams
from runtime.controllers.mpc import MPC_TUNED_FILE, MpcController, MpcParams
from runtime.data.events import Event, EventDataError, EventSet, load_events
from runtime.data.ngsim import require_event_files
from runtime.data.split import load_split, split_for
from runtime.scoring.metrics import score
from runtime.simulation import Trajectories, rollout

ASSETS_DIR = Path(__file__).resolve().parents[2] / "runtime" / "assets"
IDM_CALIBRATED_FILE = ASSETS_DIR / "idm_calibrated.json"

IDM_FIELDS = ("desired_speed_mps", "time_headway_s", "min_gap_m", "max_accel_mps2", "comfortable_decel_mps2")
IDM_BOUNDS = ((5.0, 45.0), (0.1, 4.0), (0.1, 10.0), (0.1, 4.0), (0.1, 6.0))
"""Search box of the IDM parameters: wide physical ranges around the textbook values
(Treiber and Kesting, "Traffic Flow Dynamics", 2013), so no optimum sits on a wall."""

ACC_FIELDS = ("time_gap_s", "standstill_gap_m", "gap_gain_per_s2", "speed_gain_per_s")
ACC_BOUNDS = ((0.5, 3.0), (0.5, 8.0), (0.01, 2.0), (0.01, 3.0))
"""Search box of the ACC: time gaps of production ACCs and beyond, gains from sluggish to stiff."""

MPC_TIME_GAPS_S = (1.0, 1.1, 1.2, 1.3, 1.4)
MPC_STANDSTILL_GAPS_M = (0.5, 1.0, 2.0)
"""The MPC's grid: time gaps around the reward's preferred headway (the lognormal mode,
exp(mu - sigma^2) = 1.26 s) and standstill gaps within the ACC's search box."""

COLLISION_COST = 1.0
"""ACC objective: reward units lost per colliding training event."""


@dataclass
class FitResult:
    params: dict[str, float]
    objective: float
    textbook_objective: float
    evaluations: int
    wall_s: float


def closed_loop_spacing_rmse_m(traj: Trajectories, human: Trajectories) -> float:
    """Spacing RMSE over every human step; after a collision the model's spacing counts as 0."""
    width = human.spacing_m.shape[1]
    valid = np.arange(width)[None, :] < human.lengths[:, None]
    model = np.maximum(traj.spacing_m[:, :width], 0.0)
    return float(np.sqrt(((model - human.spacing_m) ** 2)[valid].mean()))


def _search(objective: Callable[[np.ndarray], float], bounds: Sequence[tuple[float, float]], start: np.ndarray,
            maxiter: int, popsize: int, polish_iter: int, seed: int, progress: bool) -> tuple[np.ndarray, int]:
    """Seeded differential evolution (textbook point in the first population), then Nelder-Mead."""
    from tqdm import tqdm

    lo = np.array([b[0] for b in bounds])
    hi = np.array([b[1] for b in bounds])
    calls = 0
    bar = tqdm(total=None, desc="closed-loop evaluations", unit="eval", disable=not progress, leave=False)

    def counted(x: np.ndarray) -> float:
        nonlocal calls
        calls += 1
        bar.update(1)
        return objective(np.clip(x, lo, hi))

    rng = np.random.default_rng(seed)
    n_pop = max(popsize * len(bounds), 5)
    init = lo + (hi - lo) * rng.random((n_pop, len(bounds)))
    init[0] = np.clip(start, lo, hi)
    best = start
    if maxiter > 0:
        res = optimize.differential_evolution(counted, bounds, maxiter=maxiter, init=init, seed=seed, tol=1e-4,
                                              polish=False, updating="immediate")
        best = res.x
    if polish_iter > 0:
        res = optimize.minimize(counted, best, method="Nelder-Mead", bounds=bounds,
                                options={"maxiter": polish_iter, "xatol": 1e-3, "fatol": 1e-5})
        if res.fun <= counted(best):
            best = res.x
    bar.close()
    return np.clip(best, lo, hi), calls


def calibrate_idm(events: Sequence[Event], maxiter: int = 25, popsize: int = 8, polish_iter: int = 150,
                  seed: int = 0, progress: bool = False) -> FitResult:
    """IDM parameters minimising the closed-loop spacing RMSE on ``events``."""
    human = Trajectories.human(events)
    textbook = IdmParams()

    def rmse(params: IdmParams) -> float:
        return closed_loop_spacing_rmse_m(rollout(IdmController(params), events), human)

    def objective(x: np.ndarray) -> float:
        return rmse(IdmParams.from_dict(textbook.to_dict() | dict(zip(IDM_FIELDS, map(float, x)))))

    start = np.array([getattr(textbook, f) for f in IDM_FIELDS])
    t0 = time.perf_counter()
    best, calls = _search(objective, IDM_BOUNDS, start, maxiter, popsize, polish_iter, seed, progress)
    params = IdmParams.from_dict(textbook.to_dict() | dict(zip(IDM_FIELDS, map(float, best))))
    return FitResult(params.to_dict(), rmse(params), rmse(textbook), calls, time.perf_counter() - t0)


def acc_objective(controller: Controller, events: Sequence[Event]) -> tuple[float, dict]:
    """Minus the mean step reward plus the collision cost, and the metrics it came from."""
    m = score(rollout(controller, events), Trajectories.human(events))
    return -m["mean_step_reward"] + COLLISION_COST * m["collisions"], m


def tune_acc(events: Sequence[Event], maxiter: int = 25, popsize: int = 8, polish_iter: int = 150, seed: int = 0,
             progress: bool = False) -> FitResult:
    """ACC time gap, standstill gap and gains maximising the paper's reward on ``events``."""
    textbook = AccParams()

    def objective(x: np.ndarray) -> float:
        return acc_objective(AccController(AccParams(**dict(zip(ACC_FIELDS, map(float, x))))), events)[0]

    start = np.array([getattr(textbook, f) for f in ACC_FIELDS])
    t0 = time.perf_counter()
    best, calls = _search(objective, ACC_BOUNDS, start, maxiter, popsize, polish_iter, seed, progress)
    params = AccParams(**dict(zip(ACC_FIELDS, map(float, best))))
    return FitResult(params.to_dict(), objective(best), objective(start), calls, time.perf_counter() - t0)


def tune_mpc(events: Sequence[Event], time_gaps_s: Sequence[float] = MPC_TIME_GAPS_S,
             standstill_gaps_m: Sequence[float] = MPC_STANDSTILL_GAPS_M, progress: bool = False) -> FitResult:
    """The MPC's (time gap, standstill gap) from a grid, maximising the reward on ``events``."""
    from tqdm import tqdm

    textbook = MpcParams()
    grid = [(t, s) for t in time_gaps_s for s in standstill_gaps_m]
    t0 = time.perf_counter()
    scores = {}
    for t, s in tqdm(grid, desc="MPC grid", disable=not progress, leave=False):
        p = MpcParams.from_dict(textbook.to_dict() | {"time_gap_s": t, "standstill_gap_m": s})
        scores[(t, s)] = acc_objective(MpcController(p), events)[0]
    best = min(scores, key=scores.get)
    params = MpcParams.from_dict(textbook.to_dict() | {"time_gap_s": best[0], "standstill_gap_m": best[1]})
    textbook_obj = acc_objective(MpcController(textbook), events)[0]
    return FitResult(params.to_dict(), scores[best], textbook_obj, len(grid) + 1, time.perf_counter() - t0)


def _reward_tuned_file(name: str, controller_cls: type[Controller], params_cls: type, r: FitResult,
                       events: Sequence[Event], provenance: dict, objective: str) -> tuple[dict, dict, dict]:
    """The parameter file of a controller tuned for the reward (ACC, MPC), with the training
    metrics of the tuned and the textbook parameters: (body, tuned metrics, textbook metrics)."""
    _, tuned_m = acc_objective(controller_cls(params_cls.from_dict(r.params)), events)
    _, textbook_m = acc_objective(controller_cls(params_cls()), events)
    body = {"controller": name, "params": r.params, "textbook_params": params_cls().to_dict(),
            "objective": objective, "train_metrics": tuned_m, "textbook_train_metrics": textbook_m,
            "evaluations": r.evaluations, "wall_s": round(r.wall_s, 1), **provenance}
    return body, tuned_m, textbook_m


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m train.calibration.baselines",
        description="Calibrate IDM (spacing RMSE) and tune the linear ACC (paper's reward) on the training split, "
        "closed loop, and write their parameter files (the shipped ones live in runtime/assets/).",
    )
    p.add_argument("--events", nargs="+", type=Path, metavar="FILE",
                   help="event files; default: the NGSIM files (data/ngsim or $CF_DATA_DIR)")
    p.add_argument("--split-file", type=Path, metavar="FILE",
                   help="train/test split JSON; default: the shipped split (or a seeded one for other events)")
    p.add_argument("--out-dir", type=Path, default=ASSETS_DIR, metavar="DIR",
                   help=f"where idm_calibrated.json and acc_tuned.json are written (default {ASSETS_DIR})")
    p.add_argument("--only", choices=("idm", "acc", "mpc"), help="fit only one of the three")
    p.add_argument("--maxiter", type=int, default=25, help="differential-evolution generations (default 25)")
    p.add_argument("--popsize", type=int, default=8, help="population per parameter (default 8)")
    p.add_argument("--polish-iter", type=int, default=150, help="Nelder-Mead iterations after it (default 150)")
    p.add_argument("--max-events", type=int, metavar="N", help="use only the first N training events (quick runs)")
    p.add_argument("--seed", type=int, default=0, help="optimizer seed (default 0)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        files = args.events or require_event_files()
        events = load_events(files)
        split = load_split(args.split_file) if args.split_file else split_for(events)
        train, _ = split.apply(events)
    except (EventDataError, FileNotFoundError) as exc:
        print(f"calibrate_baselines: error: {exc}", file=sys.stderr)
        return 2
    if args.max_events:
        train = EventSet(train.events[: args.max_events])
    if len(train) == 0:
        print("calibrate_baselines: error: no training events", file=sys.stderr)
        return 2
    provenance = {
        "train_events": len(train),
        "train_steps": train.total_steps,
        "split_sha256": split.sha256,
        "event_files": [Path(f).name for f in files],
        "optimizer": {"method": "scipy differential_evolution then Nelder-Mead", "maxiter": args.maxiter,
                      "popsize": args.popsize, "polish_iter": args.polish_iter, "seed": args.seed},
        "command": " ".join(["python -m train.calibration.baselines", *(argv if argv is not None else sys.argv[1:])]),
    }
    ev = list(train)
    if args.only in (None, "idm"):
        r = calibrate_idm(ev, args.maxiter, args.popsize, args.polish_iter, args.seed, progress=True)
        body = {"controller": "idm-calibrated", "params": r.params, "textbook_params": IdmParams().to_dict(),
                "objective": "closed-loop spacing RMSE (m) over all training steps",
                "train_spacing_rmse_m": r.objective, "textbook_train_spacing_rmse_m": r.textbook_objective,
                "evaluations": r.evaluations, "wall_s": round(r.wall_s, 1), **provenance}
        path = write_json_atomic(args.out_dir / IDM_CALIBRATED_FILE.name, body, indent=1)
        print(f"idm-calibrated: spacing RMSE {r.textbook_objective:.3f} m (textbook) -> {r.objective:.3f} m "
              f"on {len(ev)} training events; {r.params}; wrote {path}")
    if args.only in (None, "acc"):
        r = tune_acc(ev, args.maxiter, args.popsize, args.polish_iter, args.seed, progress=True)
        body, tuned_m, textbook_m = _reward_tuned_file(
            "acc", AccController, AccParams, r, ev, provenance,
            f"maximise mean step reward (paper) - {COLLISION_COST} x collisions on the training split")
        path = write_json_atomic(args.out_dir / ACC_TUNED_FILE.name, body, indent=1)
        print(f"acc: mean step reward {textbook_m['mean_step_reward']:.4f} ({textbook_m['collisions']} collisions, "
              f"textbook) -> {tuned_m['mean_step_reward']:.4f} ({tuned_m['collisions']} collisions) on {len(ev)} "
              f"training events; {r.params}; wrote {path}")
    if args.only in (None, "mpc"):
        r = tune_mpc(ev, progress=True)
        body, tuned_m, textbook_m = _reward_tuned_file(
            "mpc", MpcController, MpcParams, r, ev, provenance,
            f"maximise mean step reward (paper) - {COLLISION_COST} x collisions on the training "
            f"split, grid time_gap_s {list(MPC_TIME_GAPS_S)} x standstill_gap_m {list(MPC_STANDSTILL_GAPS_M)}")
        path = write_json_atomic(args.out_dir / MPC_TUNED_FILE.name, body, indent=1)
        print(f"mpc: mean step reward {textbook_m['mean_step_reward']:.4f} (defaults) -> "
              f"{tuned_m['mean_step_reward']:.4f} ({tuned_m['collisions']} collisions) on {len(ev)} training events; "
              f"time gap {r.params['time_gap_s']} s, standstill gap {r.params['standstill_gap_m']} m; wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
