"""`cf-bench train`: our DDPG trainer against Stable-Baselines3's DDPG, env steps per second.

Both use Table I (lr 1e-3, gamma 0.99, batch 32, replay 7000, tau 0.001), OU noise
theta 0.15 sigma 0.2 m/s^2, one hidden layer of 30 units, and ONE gradient update per
environment step (SB3: train_freq=1, gradient_steps=1), on the same NGSIM training
events, with torch on one thread for both (two cores; tiny nets gain nothing from more).
Runs alternate ours / SB3 ``--repeats`` times in one process; medians are reported.

* ours: ``train.ddpg.train`` with the ``paper`` preset (vectorised env with one slot,
  which gives the Gymnasium env's numbers, tests/test_env.py), timed over whole
  episodes including its evaluation of the deterministic policy.
* ours_gym: our learner (``DDPGLearner``, ``ReplayBuffer``, ``OUNoise``) driving the
  very ``CarFollowingEnv`` instance type that SB3 drives, for a same-env comparison.
* sb3: ``stable_baselines3.DDPG("MlpPolicy", CarFollowingEnv(...)).learn(N)``.

Stable-Baselines3 is a benchmark-only dependency (extra ``bench``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from runtime.atomic import write_text_atomic
from runtime.outputs import check_outputs


def _ours_trainer(train_events, test_events, seed: int) -> float:
    from train import ddpg
    from train.config import preset

    cfg = preset("paper", episodes=1, seed=seed)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = ddpg.train(cfg, train_events, test_events, d, progress=False)
        wall = time.perf_counter() - t0
    return res.rows[-1]["env_steps"] / wall


def _ours_gym(train_events, steps: int, seed: int) -> float:
    import numpy as np

    from runtime import constants as C
    from train.config import preset
    from train.ddpg import DDPGLearner, init_networks
    from train.env import CarFollowingEnv
    from train.noise import OUNoise
    from train.replay import ReplayBuffer

    cfg = preset("paper", seed=seed)
    env = CarFollowingEnv(train_events)
    learner = DDPGLearner(cfg, *init_networks(cfg))
    replay, rng = ReplayBuffer(cfg.replay_size), np.random.default_rng(seed)
    noise = OUNoise(1, cfg.ou_theta, cfg.ou_sigma_mps2, cfg.ou_dt)
    row = np.zeros(9)
    obs_row = np.zeros((1, 3))
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)
    for _ in range(steps):
        obs_row[0] = obs
        accel = learner.act(obs_row) + noise.sample(rng)
        np.clip(accel, C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2, out=accel)
        nxt, r, term, trunc, _ = env.step(accel.astype(np.float32))
        row[0:3], row[3], row[4], row[5:8], row[8] = obs, accel[0], r, nxt, term
        replay.add_one(row)
        if replay.size >= cfg.batch_size:
            learner.update(replay.sample(rng, cfg.batch_size))
        if term or trunc:
            obs, _ = env.reset()
            noise.reset()
        else:
            obs = nxt
    return steps / (time.perf_counter() - t0)


def _sb3(train_events, steps: int, seed: int) -> float:
    import numpy as np
    from stable_baselines3 import DDPG
    from stable_baselines3.common.noise import OrnsteinUhlenbeckActionNoise

    from train.env import CarFollowingEnv

    env = CarFollowingEnv(train_events)
    # SB3 adds the noise to the action rescaled to [-1, 1]: sigma 0.2 m/s^2 is 0.2 / 3 there.
    noise = OrnsteinUhlenbeckActionNoise(np.zeros(1), np.full(1, 0.2 / 3.0), theta=0.15, dt=1.0)
    model = DDPG("MlpPolicy", env, learning_rate=1e-3, buffer_size=7000, learning_starts=32, batch_size=32,
                 tau=1e-3, gamma=0.99, train_freq=1, gradient_steps=1, action_noise=noise,
                 policy_kwargs={"net_arch": [30]}, seed=seed, device="cpu")
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    return steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="cf-bench train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3, help="alternating runs of each trainer (median reported); default 3")
    p.add_argument("--events", type=int, default=40,
                   help="training events per run of our trainer (one episode over them; default 40, ~9.5k steps)")
    p.add_argument("--sb3-steps", type=int, default=5000, help="environment steps per SB3 run (default 5000)")
    p.add_argument("--json", type=Path, default=None, metavar="FILE", help="also write the figures to this JSON file")
    args = p.parse_args(argv)
    if args.repeats < 1 or args.events < 2 or args.sb3_steps < 100:
        print("cf-bench train: error: --repeats >= 1, --events >= 2, --sb3-steps >= 100 needed", file=sys.stderr)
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
    try:
        events = load_events(require_event_files())
    except FileNotFoundError as exc:
        print(f"cf-bench train: error: {exc}", file=sys.stderr)
        return 2
    train_set, test_set = split_for(events).apply(events)
    train_events, test_events = list(train_set)[: args.events], list(test_set)[:20]
    ours, ours_gym, sb3 = [], [], []
    for k in range(args.repeats):
        ours.append(_ours_trainer(train_events, test_events, seed=k + 1))
        ours_gym.append(_ours_gym(train_events, args.sb3_steps, seed=k + 1))
        sb3.append(_sb3(train_events, args.sb3_steps, seed=k + 1))
        print(f"run {k + 1}/{args.repeats}: ours {ours[-1]:.0f} steps/s, ours on the Gymnasium env "
              f"{ours_gym[-1]:.0f} steps/s, SB3 {sb3[-1]:.0f} steps/s", file=sys.stderr)
    out = {
        "ours_steps_per_s": statistics.median(ours),
        "ours_gym_steps_per_s": statistics.median(ours_gym),
        "sb3_steps_per_s": statistics.median(sb3),
        "repeats": args.repeats,
        "torch_threads": torch.get_num_threads(),
        "updates_per_env_step": 1,
        "batch_size": 32,
    }
    out["ratio"] = out["ours_steps_per_s"] / out["sb3_steps_per_s"]
    out["ratio_gym"] = out["ours_gym_steps_per_s"] / out["sb3_steps_per_s"]
    text = json.dumps(out, indent=1)
    print(text)
    if args.json:
        write_text_atomic(args.json, text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
