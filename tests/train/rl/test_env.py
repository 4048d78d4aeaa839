"""The Gymnasium env and its vector env: API checks, registration, SB3 on it, and that both give the same numbers."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode

from runtime.scoring.reward import RewardConfig, personality_reward
from train.rl.env import ENV_ID, CarFollowingEnv, CarFollowingVectorEnv

pytestmark = pytest.mark.ngsim


def _policy(obs: np.ndarray) -> np.ndarray:
    """A simple deterministic car-follower (vectorised): closes on a 1.5 s headway."""
    obs = np.atleast_2d(obs).astype(np.float64)
    return np.clip(0.3 * (obs[:, 0] - 1.5 * obs[:, 1]) + 0.8 * obs[:, 2], -3.0, 3.0)


def test_check_env_passes(ngsim_events):
    env = CarFollowingEnv(list(ngsim_events)[:5])
    check_env(env, skip_render_check=True)
    obs, info = env.reset(seed=0, options={"event": 2})
    first = ngsim_events[2].matrix[0]
    np.testing.assert_allclose(obs, first[:3].astype(np.float32))
    assert info["event"] == 2 and obs.dtype == np.float32 and env.observation_space.contains(obs)


def test_episode_ends_truncated_at_the_event_end_and_replays_the_leader(ngsim_events):
    ev = ngsim_events[0]
    env = CarFollowingEnv([ev])
    obs, _ = env.reset(options={"event": 0})
    steps, truncated, info = 0, False, {}
    while not truncated:
        obs, r, terminated, truncated, info = env.step(_policy(obs).astype(np.float32))
        steps += 1
        assert not terminated
        leader = obs[1] + obs[2]
        assert leader == pytest.approx(ev.leader_speed_mps[steps], abs=1e-4)
        assert r == pytest.approx(info["f_ttc"] + info["f_headway"] - info["f_jerk"], abs=1e-12)
    assert steps == ev.steps - 1 and info["step"] == ev.steps - 1
    with pytest.raises(RuntimeError):
        env.step(np.array([0.0], dtype=np.float32))


def test_collision_terminates(ngsim_events):
    env = CarFollowingEnv([ngsim_events[0]], RewardConfig(collision_penalty=5.0))
    env.reset(options={"event": 0})
    terminated = truncated = False
    while not (terminated or truncated):
        obs, r, terminated, truncated, _ = env.step(np.array([3.0], dtype=np.float32))
    assert terminated and not truncated and obs[0] <= 0.0
    assert r < -6.5 - 5.0 + 0.1  # floored F_TTC plus the collision penalty


def _gym_episodes(events, reward_config=RewardConfig()):
    """Per event, the Gymnasium env's (reward, terms) rows, states and whether it collided."""
    env = CarFollowingEnv(events, reward_config)
    out = {}
    for i in range(len(events)):
        obs, _ = env.reset(options={"event": i})
        rewards, states, done = [], [], False
        while not done:
            obs, r, term, trunc, info = env.step(_policy(obs).astype(np.float32))
            rewards.append((r, info["f_ttc"], info["f_headway"], info["f_jerk"]))
            states.append(obs.copy())
            done = term or trunc
        out[i] = (np.array(rewards), np.array(states), term)
    return out


def test_vector_env_gives_the_gym_env_numbers_per_group(ngsim_events):
    """Two groups of 2 slots (a population of two agents), each with its own reward and event
    order: every event a slot drives gives exactly the Gymnasium env's numbers for that reward."""
    events = list(ngsim_events)[:7]
    rewards = [RewardConfig(), personality_reward("relaxed")]
    expected = [_gym_episodes(events, r) for r in rewards]
    orders = {0: np.array([3, 0, 6, 1, 5, 2, 4]), 1: np.arange(7)}
    venv = CarFollowingVectorEnv(events, 4, rewards, orders=lambda g, n: orders[g])
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    obs, _ = venv.reset(seed=0)
    got = [{i: ([], []) for i in range(7)} for _ in rewards]
    longest = max(e.steps for e in events)
    for _ in range(sum(e.steps for e in events) // 2 + longest):  # past the first order of every group
        ev, group = venv.sim.event_of_slot.copy(), venv.group_of_slot
        accel = _policy(obs).astype(np.float32)
        obs, r, term, trunc, infos = venv.step(accel[:, None])
        ended = term | trunc
        final = np.where(ended[:, None], infos.get("final_obs", obs), obs)
        assert not ended.any() or infos["_final_obs"].tolist() == ended.tolist()
        for s in range(4):
            rows, states = got[group[s]][ev[s]]
            rows.append((r[s], infos["f_ttc"][s], infos["f_headway"][s], infos["f_jerk"][s]))
            states.append(final[s].copy())
    assert venv.episodes.tolist() == [2, 2]
    for g in range(2):
        for i in range(7):
            n = len(expected[g][i][0])
            np.testing.assert_array_equal(np.array(got[g][i][0][:n]), expected[g][i][0])
            np.testing.assert_array_equal(np.array(got[g][i][1][:n]), expected[g][i][1])


def test_same_step_autoreset_loads_the_next_event_of_the_group(ngsim_events):
    events = list(ngsim_events)[:3]
    venv = CarFollowingVectorEnv(events, 1, shuffle=False)
    obs, _ = venv.reset(seed=1)
    np.testing.assert_allclose(obs[0], events[0].matrix[0, :3].astype(np.float32))
    for _ in range(events[0].steps - 2):
        obs, _, term, trunc, infos = venv.step(_policy(obs)[:, None])
        assert not (term | trunc).any() and "final_obs" not in infos
    obs, _, term, trunc, infos = venv.step(_policy(obs)[:, None])
    assert trunc[0] and not term[0] and infos["_final_obs"][0]
    np.testing.assert_allclose(obs[0], events[1].matrix[0, :3].astype(np.float32))  # the next event, same step
    assert infos["final_obs"][0][1] + infos["final_obs"][0][2] == pytest.approx(events[0].leader_speed_mps[-1],
                                                                                abs=1e-4)
    assert venv.episodes.tolist() == [1]


def test_vector_env_state_round_trips(ngsim_events):
    events = list(ngsim_events)[:4]
    a, b = CarFollowingVectorEnv(events, 2), CarFollowingVectorEnv(events, 2)
    obs, _ = a.reset(seed=3)
    for _ in range(300):
        obs, *_ = a.step(_policy(obs)[:, None])
    b.reset(seed=9)
    b.load_state_dict(a.state_dict())
    b.np_random.bit_generator.state = a.np_random.bit_generator.state
    for _ in range(500):
        act = _policy(obs)[:, None]
        obs, r, *_ = a.step(act)
        obs_b, r_b, *_ = b.step(act)
        np.testing.assert_array_equal(obs, obs_b)
        np.testing.assert_array_equal(r, r_b)


def test_registered_with_gymnasium(ngsim_events):
    """gymnasium.make / make_vec build the env by id through its entry points."""
    events = list(ngsim_events)[:4]
    env = gymnasium.make(ENV_ID, events=events)
    assert isinstance(env.unwrapped, CarFollowingEnv)
    check_env(env.unwrapped, skip_render_check=True)
    envs = gymnasium.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", events=events)
    assert isinstance(envs, CarFollowingVectorEnv) and envs.num_envs == 3
    obs, _ = envs.reset(seed=0)
    assert envs.observation_space.contains(obs) and envs.action_space.shape == (3, 1)
    spec = gymnasium.spec(ENV_ID)
    assert spec.entry_point == "train.rl.env:CarFollowingEnv"
    assert spec.vector_entry_point == "train.rl.env:CarFollowingVectorEnv"


def test_a_fresh_interpreter_makes_it_by_module_id(ngsim_files):
    """Gymnasium 1.x has no plugin discovery: "train.rl.env:CarFollowing-v0" imports the module
    that registers it; without events it drives the training split."""
    code = ("import gymnasium; env = gymnasium.make('train.rl.env:CarFollowing-v0'); "
            "print(env.unwrapped.n_events, gymnasium.make('CarFollowing-v0').unwrapped.n_events)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "CF_DATA_DIR": str(ngsim_files[0].parent)})
    assert out.stdout.split() == ["334", "334"]


def test_stable_baselines3_td3_trains_on_the_registered_env(ngsim_events):
    """SB3's TD3 drives gymnasium.make("CarFollowing-v0") for a few hundred steps and learns."""
    from stable_baselines3 import TD3

    env = gymnasium.make(ENV_ID, events=list(ngsim_events)[:3])
    model = TD3("MlpPolicy", env, learning_starts=100, batch_size=32, train_freq=1, gradient_steps=1,
                policy_kwargs={"net_arch": [30]}, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.actor.parameters()]
    model.learn(total_timesteps=300)
    assert model.num_timesteps == 300 and model._n_updates > 0
    assert any(not torch.equal(a, b) for a, b in zip(before, model.actor.parameters()))
    action, _ = model.predict(env.reset(seed=0)[0], deterministic=True)
    assert env.action_space.contains(action)
