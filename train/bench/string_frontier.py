"""`cf-bench string-frontier`: how low the NGSIM minimum-TTC share can go for a string-stable law at a time gap.

    cf-bench string-frontier                                  # time gaps 1.25-1.75 s, the training split
    cf-bench string-frontier --time-gaps 1.25 --standstill-gaps-m 0 1 2 --json runs/frontier.json
    cf-bench string-frontier --time-gaps 1.25 --closing-brake-gains 0 1 2 3   # with a closing-speed brake

The string-stable models of the short time gaps miss the minimum-TTC bar (docs/string-stability.md). Is that
the learner's fault or the constraint's? This benchmark asks the same of the textbook law. For each time gap
h and standstill gap s0 it takes every constant-time-gap law a = k_p (s - s0 - h v) + k_d dv of a grid of
gains (``runtime.controllers.acc``), keeps those whose sampled car-to-car gain behind the delayed, lagged car
is <= 1 at every frequency up to 6 rad/s (``runtime.platoon.measures.ctg_gain_sampled``: string stable, as
the certificate asks), drives each closed loop over the chosen split's events under the safety envelope
(``runtime.simulation.rollout``, as `cf-eval` does), and prints the lowest share of events with a minimum
TTC under 5 s among them, with that law's median time headway. The default split is the training split, so
the frontier is a fact about the data that the test split never informs.

``--closing-brake-gains`` adds the ACC's closing-speed brake k_brake min(dv + v_free, 0) to every law
(``runtime.controllers.acc``): a nonlinearity that starts beyond the closing speeds the certificate's experiments
reach, so it leaves the linear laws' string stability alone (``cf-platoon --controller acc --params PARAMS.json``
measures a law with it) and brakes harder than their damping in the fast closings of city traffic.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.common.atomic import write_text_atomic

FREQUENCIES_RADPS = np.linspace(0.01, 6.0, 600)
"""Where the gain is checked: the string term's band (0.05-6 rad/s) and below, finely."""
GAP_GAINS_PER_S2 = (0.05, 0.1, 0.2, 0.3, 0.5, 0.8)
SPEED_GAINS_PER_S = (0.2, 0.35, 0.5, 0.7, 0.9, 1.0, 1.05, 1.1, 1.2)
STABLE_TOLERANCE = 1e-3
"""A law counts as string stable up to this much above 1 (the grid's own rounding)."""


def string_stable_laws(time_gap_s: float, delay_s: float, lag_s: float,
                       gap_gains: tuple[float, ...] = GAP_GAINS_PER_S2,
                       speed_gains: tuple[float, ...] = SPEED_GAINS_PER_S) -> list[tuple[float, float, float]]:
    """(k_p, k_d, peak |Gamma|) of the grid's laws at this time gap that are string stable behind the car."""
    from runtime.platoon.measures import ctg_gain_sampled

    out = []
    for kp, kd in itertools.product(gap_gains, speed_gains):
        peak = float(ctg_gain_sampled(FREQUENCIES_RADPS, kp, kd, time_gap_s, delay_s, lag_s, C.DT_S).max())
        if peak <= 1.0 + STABLE_TOLERANCE:
            out.append((kp, kd, peak))
    return out


def frontier(events: list, time_gaps_s: list[float], standstill_gaps_m: list[float], delay_s: float,
             lag_s: float, gap_gains: tuple[float, ...] = GAP_GAINS_PER_S2,
             speed_gains: tuple[float, ...] = SPEED_GAINS_PER_S, brake_gains_per_s: tuple[float, ...] = (0.0,),
             brake_free_mps: float | None = None) -> list[dict]:
    """One row per (h, s0, closing-brake gain): the string-stable laws' count and the one with the lowest
    minimum-TTC share (the brake from ``brake_free_mps`` of closing speed, default the ACC's)."""
    from runtime.controllers.acc import CLOSING_BRAKE_FREE_MPS, AccController, AccParams
    from runtime.safety.envelope import EnvelopeConfig
    from runtime.scoring.metrics import min_ttc_per_event_s, score
    from runtime.simulation import rollout

    free = CLOSING_BRAKE_FREE_MPS if brake_free_mps is None else brake_free_mps
    rows = []
    for h, s0, brake in itertools.product(time_gaps_s, standstill_gaps_m, brake_gains_per_s):
        laws = []
        for kp, kd, peak in string_stable_laws(h, delay_s, lag_s, gap_gains, speed_gains):
            law = AccController(AccParams(time_gap_s=h, standstill_gap_m=s0, gap_gain_per_s2=kp, speed_gain_per_s=kd,
                                          closing_brake_gain_per_s=brake, closing_brake_free_mps=free))
            traj = rollout(law, events, envelope=EnvelopeConfig())
            m = score(traj)
            laws.append({"gap_gain_per_s2": kp, "speed_gain_per_s": kd, "peak_gain": round(peak, 5),
                         "min_ttc_below_5s_share": float((min_ttc_per_event_s(traj) < C.MIN_TTC_DANGER_S).mean()),
                         "headway_median_s": m["headway_median_s"], "jerk_abs_p99_mps3": m["jerk_abs_p99_mps3"],
                         "collisions": m["collisions"]})
        best = min(laws, key=lambda r: (r["min_ttc_below_5s_share"], -r["headway_median_s"])) if laws else None
        rows.append({"time_gap_s": h, "standstill_gap_m": s0, "closing_brake_gain_per_s": brake,
                     "closing_brake_free_mps": free, "stable_laws": len(laws), "best": best, "laws": laws})
    return rows


def starts_in_danger_share(events: list) -> float:
    """The share of events whose first state already has a TTC under 5 s: no controller changes it, so no law's
    minimum-TTC share goes below this."""
    from runtime.scoring.reward import time_to_collision_s

    first = [time_to_collision_s(e.spacing_m[:1], e.relative_speed_mps[:1])[0] for e in events]
    return float(np.mean(np.asarray(first) < C.MIN_TTC_DANGER_S)) if events else float("nan")


def _print(out: dict) -> None:
    lines = [f"{out['split']} split ({out['events']} events), string stable behind a {out['delay_s']} s delay and a "
             f"{out['lag_s']} s lag (|Gamma| <= 1 up to 6 rad/s)",
             f"  {'h (s)':>6} {'s0 (m)':>7} {'brake (1/s)':>11} {'stable laws':>12} {'lowest min-TTC share':>21} "
             f"{'k_p':>6} {'k_d':>6} {'median headway (s)':>19} {'jerk p99':>9}"]
    for r in out["rows"]:
        b = r["best"]
        tail = f"{b['min_ttc_below_5s_share']:>21.3f} {b['gap_gain_per_s2']:>6} {b['speed_gain_per_s']:>6} " \
               f"{b['headway_median_s']:>19.2f} {b['jerk_abs_p99_mps3']:>9.2f}" if b else f"{'-':>21}"
        lines.append(f"  {r['time_gap_s']:>6} {r['standstill_gap_m']:>7} {r['closing_brake_gain_per_s']:>11} "
                     f"{r['stable_laws']:>12} {tail}")
    if any(r["closing_brake_gain_per_s"] for r in out["rows"]):
        lines.append(f"  the closing-speed brake acts beyond {out['rows'][0]['closing_brake_free_mps']} m/s of closing "
                     "speed")
    lines.append(f"  events starting with a TTC under 5 s, which no law changes: {out['starts_in_danger_share']:.3f}")
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench string-frontier", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--time-gaps", nargs="+", type=float, default=[1.25, 1.35, 1.45, 1.75], metavar="S",
                   help="time gaps h of the law, in s (default 1.25 1.35 1.45 1.75: aggressive, about the paper's "
                        "reward, standard, relaxed)")
    p.add_argument("--standstill-gaps-m", nargs="+", type=float, default=[0.0], metavar="M",
                   help="standstill gaps s0 of the law, in m (default 0: the gap the reward's time headway asks for)")
    p.add_argument("--closing-brake-gains", nargs="+", type=float, default=[0.0], metavar="PER_S",
                   help="closing-speed brake gains k_brake added to every law, in m/s^2 per m/s of closing speed "
                        "beyond --closing-brake-free-mps (default 0: the linear laws alone)")
    p.add_argument("--closing-brake-free-mps", type=float, default=None, metavar="MPS",
                   help="closing speed up to which the brake is silent, m/s (default 1.2: "
                        "runtime.controllers.acc.CLOSING_BRAKE_FREE_MPS)")
    p.add_argument("--split", choices=("train", "validation", "test"), default="train",
                   help="whose events to drive (default train)")
    p.add_argument("--max-events", type=int, default=None, metavar="N", help="only the first N events of the split")
    p.add_argument("--delay-s", type=float, default=0.2, help="the car's actuator delay, s (default 0.2, cf-platoon's)")
    p.add_argument("--lag-s", type=float, default=0.3, help="the car's first-order lag, s (default 0.3, cf-platoon's)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write every stable law's figures to this JSON file")
    args = p.parse_args(argv)
    bad = [name for name, ok in (("--time-gaps must be > 0", min(args.time_gaps) > 0),
                                 ("--standstill-gaps-m must be >= 0", min(args.standstill_gaps_m) >= 0),
                                 ("--delay-s and --lag-s must be >= 0", min(args.delay_s, args.lag_s) >= 0),
                                 ("--max-events must be >= 1", args.max_events is None or args.max_events >= 1),
                                 ("--closing-brake-gains must be >= 0", min(args.closing_brake_gains) >= 0),
                                 ("--closing-brake-free-mps must be >= 0",
                                  args.closing_brake_free_mps is None or args.closing_brake_free_mps >= 0))
           if not ok]
    if bad:
        print(f"cf-bench string-frontier: error: {bad[0]}", file=sys.stderr)
        return 2
    from runtime.data import load_events
    from runtime.data.ngsim import require_event_files
    from runtime.data.split import split_for

    try:
        events = load_events(require_event_files())
    except (FileNotFoundError, ValueError) as exc:
        print(f"cf-bench string-frontier: error: {exc}", file=sys.stderr)
        return 2
    part = list(split_for(events).part(events, args.split))[: args.max_events]
    out = {"split": args.split, "events": len(part), "delay_s": args.delay_s, "lag_s": args.lag_s,
           "starts_in_danger_share": starts_in_danger_share(part),
           "rows": frontier(part, args.time_gaps, args.standstill_gaps_m, args.delay_s, args.lag_s,
                            brake_gains_per_s=tuple(args.closing_brake_gains),
                            brake_free_mps=args.closing_brake_free_mps)}
    _print(out)
    if args.json:
        write_text_atomic(args.json, json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
