"""`cf-bench train`: the population trainer against Stable-Baselines3's DDPG, env steps per second.

Both use Table I (lr 1e-3, gamma 0.99, batch 32, replay 7000, tau 0.001), OU noise theta
0.15 sigma 0.2 m/s^2, one hidden layer of 30 units and ONE gradient update per environment
step (SB3: train_freq=1, gradient_steps=1), on the same NGSIM training events and the same
Gymnasium environment (``CarFollowing-v0``: SB3 drives ``gymnasium.make`` of it, the
population its vector env), with torch on one thread for both. In one process the runs
alternate SB3, K = 1, K = 16, K = 64 (``--populations``), ``--repeats`` times; medians are reported.

* population K: ``train.rl.training_loop.train`` with the ``paper`` preset and K seeds, one episode over
  the events; the figure is all agents' env steps over the learning loop's wall time
  (``timing.csv`` ``env_steps_per_s``: the evaluation and file writes are left out).
* sb3: ``stable_baselines3.DDPG("MlpPolicy", gymnasium.make("CarFollowing-v0", ...)).learn(N)``.

Stable-Baselines3 is a benchmark dependency (extra ``bench``; the test extra has it too).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from runtime.common.atomic import write_text_atomic
from runtime.common.output_paths import check_outputs

POPULATIONS = (1, 16, 64)


def _population(k: int, events, validation, test, seed: int, device: str) -> float:
    from train.rl.config import preset
    from train.rl.population import Population
    from train.rl.training_loop import SplitEvents, train

    pop = Population.grid(preset("paper", episodes=1), {"seed": [seed * 1000 + i for i in range(k)]})
    with tempfile.TemporaryDirectory() as d:
        train(pop, SplitEvents(list(events), list(validation), list(test)), d, device=device, progress=False)
        with open(Path(d) / "timing.csv", newline="") as fh:
            return float(list(csv.DictReader(fh))[-1]["env_steps_per_s"])


def _sb3(events, steps: int, seed: int) -> float:
    import gymnasium
    import numpy as np
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    import train.rl.env  # noqa: F401  (registers CarFollowing-v0)

    env = gymnasium.make("CarFollowing-v0", events=list(events))
    # SB3 adds the noise to the action rescaled to [-1, 1]: sigma 0.2 m/s^2 is 0.2 / 3 there.
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(1), np.full(1, 0.2 / 3.0), theta=0.15, dt=1.0)
    model = DDPG("MlpPolicy", env, learning_rate=1e-3, buffer_size=7000, learning_starts=32, batch_size=32,
                 tau=1e-3, gamma=0.99, train_freq=1, gradient_steps=1, action_noise=noise,
                 policy_kwargs={"net_arch": [30]}, seed=seed, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def _events_for(train_events, steps: int) -> list:
    """The first training events that hold about ``steps`` environment steps (one episode)."""
    out, total = [], 0
    for e in train_events:
        out.append(e)
        total += len(e.matrix) - 1
        if total >= steps:
            break
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3,
                   help="alternating runs of each trainer (median reported); default 3")
    p.add_argument("--steps", type=int, default=3000,
                   help="environment steps per agent in each population run, and SB3's steps (default 3000)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="the population's device (default cpu)")
    p.add_argument("--populations", type=int, nargs="+", default=list(POPULATIONS), metavar="K",
                   help="population sizes to time (default " + " ".join(map(str, POPULATIONS))
                        + "; a smoke test runs e.g. --steps 200 --repeats 1 --populations 1 2)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.steps < 200 or min(args.populations) < 1:
        print("cf-bench train: error: --repeats >= 1, --steps >= 200 and --populations >= 1 needed", file=sys.stderr)
        return 2
    check_outputs({"--json": args.json})
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        print("cf-bench train: error: stable-baselines3 is not installed (pip install -e '.[bench]')", file=sys.stderr)
        return 2
    import torch

    from runtime.data import load_events
    from runtime.data.ngsim import require_event_files
    from runtime.data.split import split_for

    torch.set_num_threads(1)
    if args.device == "cuda" and not torch.cuda.is_available():
        print("cf-bench train: error: --device cuda: no CUDA device is available to torch here", file=sys.stderr)
        return 2
    try:
        events = load_events(require_event_files())
    except FileNotFoundError as exc:
        print(f"cf-bench train: error: {exc}", file=sys.stderr)
        return 2
    split = split_for(events)
    train_events = _events_for(list(split.part(events, "train")), args.steps)
    validation, test = list(split.part(events, "validation"))[:4], list(split.part(events, "test"))[:4]
    sb3: list[float] = []
    populations = sorted(set(args.populations))
    pops: dict[int, list[float]] = {k: [] for k in populations}
    for r in range(args.repeats):
        sb3.append(_sb3(train_events, args.steps, seed=r + 1))
        for k in populations:
            pops[k].append(_population(k, train_events, validation, test, seed=r + 1, device=args.device))
        print(f"run {r + 1}/{args.repeats}: SB3 {sb3[-1]:.0f} steps/s; population "
              + ", ".join(f"K={k} {pops[k][-1]:.0f}" for k in populations) + " env steps/s", file=sys.stderr)
    out = {
        "sb3_steps_per_s": statistics.median(sb3),
        "population_steps_per_s": {str(k): statistics.median(v) for k, v in pops.items()},
        "repeats": args.repeats, "steps_per_agent": sum(len(e.matrix) - 1 for e in train_events),
        "events": len(train_events), "device": args.device, "torch_threads": torch.get_num_threads(),
        "updates_per_env_step": 1, "batch_size": 32,
    }
    for k in populations:
        out[f"ratio_k{k}"] = out["population_steps_per_s"][str(k)] / out["sb3_steps_per_s"]
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        write_text_atomic(args.json, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
