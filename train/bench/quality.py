"""`cf-bench quality`: where the learned controllers stand against the bars and the goal.

    cf-bench quality                                        # the shipped models
    cf-bench quality --checkpoints runs/pop/agents/*/best.pt --json runs/bench_quality.json

On the test split (scored as `cf-eval` scores it: ``runtime.simulation.rollout`` and
``runtime.scoring.metrics.score``, each model with its personality's reward and target gap), every
candidate is held to its bar (``runtime.scoring.quality``: the default bar for the paper's reward,
the personality bar otherwise). The goal: the best default model meets ``GOAL_BAR`` and
dominates (``runtime.scoring.quality.dominates``) every classical controller of `cf-eval` at once;
for each classical controller the metrics on which the model loses are listed.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from runtime.common.atomic import write_text_atomic
from runtime.scoring.quality import DOMINANCE, GOAL_BAR, bar_for, dominates

CLASSICAL = ("idm", "idm-calibrated", "acc", "mpc")


def _candidates(args) -> dict[str, tuple[object, str]]:
    """name -> (controller, personality): torch checkpoints, or the shipped ONNX models."""
    from runtime.controllers import make_controller
    from train.rl.checkpoint import actor_controller, load_actor, load_checkpoint

    out = {}
    for path in args.checkpoints or []:
        ckpt = load_checkpoint(path)
        name = str(ckpt.get("agent") or Path(path).parent.name)
        out[name] = (actor_controller(load_actor(path, ckpt)), str(ckpt.get("config", {}).get("personality", "paper")))
    if not out:
        for personality, file in shipped_models().items():
            out[file.stem] = (make_controller("ddpg", model_path=str(file)), personality)
    return out


def shipped_models() -> dict[str, Path]:
    """personality -> the shipped ONNX model of it (the default model is the paper's reward)."""
    from runtime.controllers.onnx_policy import personality_model_path
    from runtime.scoring.reward import PERSONALITIES

    files = {p: personality_model_path(p) for p in PERSONALITIES}
    return {p: f for p, f in files.items() if f.is_file()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench quality", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoints", nargs="+", type=Path, default=None, metavar="best.pt",
                   help="trainer checkpoints to measure (default: the shipped ONNX models)")
    p.add_argument("--max-events", type=int, default=None, metavar="N",
                   help="score only the first N test events (a quick look; the figures are for the whole split)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.max_events is not None and args.max_events < 1:
        print("cf-bench quality: error: --max-events must be >= 1", file=sys.stderr)
        return 2
    import torch

    from runtime.data import load_events
    from runtime.data.events import EventSet
    from runtime.data.ngsim import require_event_files
    from runtime.data.split import split_for
    from runtime.scoring.metrics import score
    from runtime.scoring.reward import personality_reward, scoring_target_gap_s
    from runtime.simulation import Trajectories, rollout
    from train.evaluation.evaluate import evaluate
    from train.rl.checkpoint import CheckpointError

    torch.set_num_threads(1)
    try:
        events = load_events(require_event_files())
        candidates = _candidates(args)
    except (FileNotFoundError, CheckpointError, ValueError) as exc:
        print(f"cf-bench quality: error: {exc}", file=sys.stderr)
        return 2
    test = split_for(events).part(events, "test")
    if args.max_events:
        test = EventSet(list(test)[: args.max_events])
    human = Trajectories.human(list(test))
    classical = evaluate(test, [*CLASSICAL, "human"], progress=False).metrics
    out: dict = {"events": len(test), "classical": classical, "candidates": {}}
    for name, (ctrl, personality) in candidates.items():
        m = score(rollout(ctrl, list(test)), human, reward=personality_reward(personality),
                  target_gap_s=scoring_target_gap_s(personality))
        bar = bar_for(personality)
        entry = {"personality": personality, "metrics": m, "bar": bar.name, "passes_bar": bar.passes(m)}
        if personality == "paper":
            entry["goal_misses"] = {k: v for k, v in GOAL_BAR.violations(m).items() if v}
            entry["dominates"] = {c: dominates(m, classical[c]) for c in CLASSICAL}
            entry["loses_to"] = {c: [k for k, s in DOMINANCE.items() if s * (m[k] - classical[c][k]) < 0]
                                 for c in CLASSICAL}
            entry["goal_met"] = not entry["goal_misses"] and all(entry["dominates"].values())
        out["candidates"][name] = entry
    defaults = [e for e in out["candidates"].values() if e["personality"] == "paper"]
    out["goal_met"] = any(e["goal_met"] for e in defaults)
    _print(out)
    if args.json:
        write_text_atomic(args.json, json.dumps(out, indent=1, default=float) + "\n")
    return 0


def _print(out: dict) -> None:
    keys = list(DOMINANCE) + ["headway_median_s", "headway_within_0_5s_of_target_share"]
    head = "  " + f"{'controller':<28}" + "".join(f"{k[:14]:>16}" for k in keys)
    lines = [f"test split ({out['events']} events)", head]
    for name, m in list(out["classical"].items()) + [(n, e["metrics"]) for n, e in out["candidates"].items()]:
        lines.append("  " + f"{name:<28}" + "".join(f"{m.get(k, float('nan')):>16.4g}" for k in keys))
    for name, e in out["candidates"].items():
        verdict = f"{e['bar']} bar {'met' if e['passes_bar'] else 'NOT met'}"
        if "goal_met" in e:
            loses = "; ".join(f"{c}: {', '.join(ks)}" for c, ks in e["loses_to"].items() if ks) or "none"
            verdict += f"; goal {'met' if e['goal_met'] else 'not met'} (misses {e['goal_misses'] or 'none'}; " \
                       f"loses to {loses})"
        lines.append(f"  {name}: {verdict}")
    print("\n".join(lines))
