"""`cf-calibrate`: the reward constants of the paper measured on car-following data.

The paper takes its reward constants from the NGSIM data (section "Features for reward
function"): the TTC threshold is the 10th percentile of TTC (Fig. "ttc": 7 s) and the
headway feature is a lognormal fitted to the time headways (mu 0.4226, sigma 0.4365).
This command measures both on the given events and scores the human drivers with the
same metric code (``runtime.scoring.metrics``) that later scores every controller.

    cf-calibrate                                  # the NGSIM files in data/ngsim
    cf-calibrate --events my.parquet --json runs/calibration.json
    cf-calibrate --write-config runs/reward.json  # RewardConfig JSON for a training config

Conventions: TTC counts closing steps only (follower faster than leader; an opening gap
has no TTC), so it is the same TTC as the reward's. Headways are S / v over the steps
with v > 0 and S > 0 (a standing follower has no time headway). The lognormal is the
maximum-likelihood fit with the location fixed at 0 (scipy.stats.lognorm.fit(floc=0)),
whose mu = log(scale) and sigma = shape.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from runtime import constants as C
from runtime.common.atomic import write_json_atomic
from runtime.common.command_main import run_command
from runtime.common.output_paths import check_outputs
from runtime.data.events import EventDataError, EventSet, load_events
from runtime.data.ngsim import require_event_files
from runtime.data.split import load_split
from runtime.scoring.metrics import score
from runtime.scoring.reward import RewardConfig, time_headway_s, time_to_collision_s
from runtime.simulation import Trajectories

TTC_PERCENTILE = 10.0
"""The paper's TTC threshold is this percentile of the NGSIM TTC distribution."""
PAPER = {
    "ttc_p10_s": C.TTC_THRESHOLD_S,
    "headway_lognorm_mu": C.HEADWAY_LOGNORM_MU,
    "headway_lognorm_sigma": C.HEADWAY_LOGNORM_SIGMA,
    "min_ttc_below_5s_share": C.PAPER_HUMAN_MIN_TTC_BELOW_5S_SHARE,
}


class CalibrationError(ValueError):
    """The events cannot be calibrated on (no closing steps, too few headways)."""


def _stacked(events: EventSet) -> np.ndarray:
    return np.concatenate([e.matrix for e in events]) if len(events) else np.empty((0, 4))


def ttc_percentile_s(events: EventSet, percentile: float = TTC_PERCENTILE) -> tuple[float, int]:
    """The percentile of TTC over the closing steps, and how many closing steps there were."""
    m = _stacked(events)
    ttc = time_to_collision_s(m[:, 0], m[:, 2])
    closing = ttc[np.isfinite(ttc)]
    if closing.size == 0:
        raise CalibrationError("no closing steps (follower faster than leader) in the events: TTC is undefined")
    return float(np.percentile(closing, percentile)), int(closing.size)


def fit_headway_lognorm(events: EventSet) -> tuple[float, float, int]:
    """Maximum-likelihood lognormal of the time headways: (mu, sigma, headways used)."""
    from scipy.stats import lognorm

    m = _stacked(events)
    h = time_headway_s(m[:, 0], m[:, 1])
    h = h[np.isfinite(h) & (h > 0.0)]
    if h.size < 2:
        raise CalibrationError(f"{h.size} usable headway(s) (S > 0, v > 0); a lognormal fit needs at least 2")
    shape, _loc, scale = lognorm.fit(h, floc=0.0)
    return float(math.log(scale)), float(shape), int(h.size)


def _finite_or_none(x: Any) -> Any:
    """JSON has no NaN: undefined figures are written as null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def calibrate(events: EventSet) -> dict[str, Any]:
    """Everything cf-calibrate reports, as the dict it saves as JSON."""
    ttc_p10, closing_steps = ttc_percentile_s(events)
    mu, sigma, headway_steps = fit_headway_lognorm(events)
    human = Trajectories.human(events.events)
    return {
        "ttc_p10_s": ttc_p10,
        "headway_lognorm_mu": mu,
        "headway_lognorm_sigma": sigma,
        "events": len(events),
        "steps": events.total_steps,
        "closing_steps": closing_steps,
        "headway_steps": headway_steps,
        "files": {str(k): v for k, v in events.per_file.items()},
        "duplicates_removed": events.duplicates_removed,
        "human": {k: _finite_or_none(v) for k, v in score(human, human).items()},
        "paper": dict(PAPER),
    }


def reward_config_from(result: dict[str, Any], base: RewardConfig = RewardConfig()) -> RewardConfig:
    """``base`` with the three measured constants in place of the paper's.

    Raises :class:`CalibrationError` when they make no valid reward config: a TTC 10th
    percentile of 0 s (events whose spacing is <= 0 at closing steps: TTC 0) or below the TTC
    floor, or a headway sigma of 0 (all headways equal).
    """
    values = base.to_dict()
    values.update(ttc_threshold_s=result["ttc_p10_s"], headway_mu=result["headway_lognorm_mu"],
                  headway_sigma=result["headway_lognorm_sigma"])
    try:
        return RewardConfig.from_dict(values, source="the measured constants")
    except ValueError as exc:
        hint = (" (TTC is 0 where the spacing is <= 0: do the events hold negative spacing?)"
                if result["ttc_p10_s"] <= base.ttc_floor_s else "")
        raise CalibrationError(f"--write-config: these events give no usable reward config: {exc}{hint}; "
                               f"nothing written") from None


def format_table(result: dict[str, Any]) -> str:
    """The measured figures beside the paper's, for a terminal."""
    h = result["human"]
    files = ", ".join(f"{Path(k).name} {v}" for k, v in result["files"].items())
    rows = [
        ("TTC 10th percentile, closing steps", f"{result['ttc_p10_s']:.3f} s", f"{PAPER['ttc_p10_s']:g} s"),
        ("headway lognormal mu (MLE)", f"{result['headway_lognorm_mu']:.4f}", f"{PAPER['headway_lognorm_mu']:.4f}"),
        ("headway lognormal sigma (MLE)", f"{result['headway_lognorm_sigma']:.4f}",
         f"{PAPER['headway_lognorm_sigma']:.4f}"),
        ("human: events with min TTC < 5 s", _fmt(h["min_ttc_below_5s_share"], "{:.3f}"),
         f"{PAPER['min_ttc_below_5s_share']:.2f}"),
        ("human: steps with headway in [1, 2] s", _fmt(h["headway_1_2s_share"], "{:.3f}"), "-"),
        ("human: |jerk| 99th percentile", _fmt(h["jerk_abs_p99_mps3"], "{:.2f} m/s^3"), "-"),
        ("human: mean step reward", _fmt(h["mean_step_reward"], "{:.4f}"), "-"),
        ("human: collisions", str(h["collisions"]), "-"),
    ]
    w = max(len(r[0]) for r in rows)
    lines = [
        f"{result['events']} events ({files}; {result['duplicates_removed']} duplicates removed), "
        f"{result['steps']} steps, {result['closing_steps']} closing",
        f"{'':{w}}  {'measured':>14}  {'paper':>8}",
        *(f"{name:{w}}  {got:>14}  {paper:>8}" for name, got, paper in rows),
    ]
    return "\n".join(lines)


def _fmt(x: float | None, spec: str) -> str:
    return "n/a" if x is None else spec.format(x)


def _load(paths: Sequence[Path]) -> EventSet:
    from tqdm import tqdm

    # load_events walks the files once, in order: the bar follows it file by file
    return load_events(tqdm(paths, desc="loading events", unit="file", disable=None, leave=False))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cf-calibrate",
        description="Measure the paper's reward constants (TTC 10th percentile, lognormal headway fit) on "
        "car-following events and score the human drivers with the evaluation metrics.",
    )
    p.add_argument("--events", nargs="+", type=Path, metavar="FILE",
                   help="event files (.mat, .npy, .csv, .parquet); duplicates across files are removed. "
                   "Default: the NGSIM files in $CF_DATA_DIR or ./data/ngsim (get them with `cf-data download`).")
    p.add_argument("--subset", choices=("all", "train", "test"), default="all",
                   help="calibrate on all events (default, as the paper did) or only the train/test part of the "
                   "split, e.g. `train` to keep the test events out of the reward constants")
    p.add_argument("--split", type=Path, metavar="FILE",
                   help="split file for --subset (default: the shipped NGSIM split, runtime/assets/ngsim_split.json)")
    p.add_argument("--json", type=Path, metavar="OUT",
                   help="also save the figures as JSON (keys ttc_p10_s, headway_lognorm_mu, headway_lognorm_sigma, "
                   "events, steps, human, ...), written atomically")
    p.add_argument("--write-config", type=Path, metavar="OUT.json",
                   help="write the measured constants as a reward config JSON (RewardConfig fields: ttc_threshold_s, "
                   "headway_mu, headway_sigma, and the paper's values for the rest); load it with "
                   "runtime.scoring.reward.RewardConfig.from_json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    # SIGTERM/SIGHUP like Ctrl-C; an output that cannot be written, or a full disk: one line, status 2
    return run_command("cf-calibrate", lambda: _main(args), errors=(EventDataError, CalibrationError))


def _main(args: argparse.Namespace) -> int:
    paths = list(args.events) if args.events else require_event_files()
    check_outputs({"--json": args.json, "--write-config": args.write_config},
                  inputs={"--events": paths, "--split": args.split})
    events = _load(paths)
    if args.subset != "all":
        split = load_split(args.split) if args.split else load_split()
        train, test = split.apply(events)
        events = train if args.subset == "train" else test
    result = calibrate(events)
    result["subset"] = args.subset
    # made (and so checked) before anything is printed or written
    config = reward_config_from(result) if args.write_config else None
    print(format_table(result))
    if args.json:
        write_json_atomic(args.json, result, indent=2, allow_nan=False)
        print(f"wrote {args.json}")
    if config is not None:
        config.to_json(args.write_config)
        print(f"wrote reward config {args.write_config}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
