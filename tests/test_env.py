"""The Gymnasium env and the vectorised env: API check, and that both give the same numbers."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from runtime.reward import RewardConfig
from runtime.simulation import BatchSimulator
from train.env import CarFollowingEnv, VecCarFollowingEnv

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


def test_vec_env_gives_the_gym_env_numbers(ngsim_events):
    events = list(ngsim_events)[:9]
    gym_env = CarFollowingEnv(events)
    expected = {}
    for i in range(len(events)):
        obs, _ = gym_env.reset(options={"event": i})
        rewards, states, done = [], [], False
        while not done:
            obs, r, term, trunc, info = gym_env.step(_policy(obs).astype(np.float32))
            rewards.append((r, info["f_ttc"], info["f_headway"], info["f_jerk"]))
            states.append(obs.copy())
            done = term or trunc
        expected[i] = (np.array(rewards), np.array(states), term)

    venv = VecCarFollowingEnv(events, n_envs=4)
    order = np.array([3, 0, 8, 1, 5, 2, 7, 4, 6])
    obs = venv.start(order)
    got = {i: ([], [], False) for i in range(len(events))}
    while not venv.done:
        ev = venv.event_of_slot.copy()
        active = venv.sim.active.copy()
        # act in float32 like the gym env's float32 action space
        accel = _policy(obs).astype(np.float32).astype(np.float64)
        nxt, r, term, trunc, stepped, terms = venv.step(accel)
        assert (stepped == active).all()
        for s in np.flatnonzero(stepped):
            got[ev[s]][0].append((r[s], terms.f_ttc[s], terms.f_headway[s], terms.f_jerk[s]))
            got[ev[s]][1].append(nxt[s].copy())
            if term[s]:
                got[ev[s]] = (got[ev[s]][0], got[ev[s]][1], True)
        obs = venv.obs
    for i in range(len(events)):
        np.testing.assert_array_equal(np.array(got[i][0]), expected[i][0])
        np.testing.assert_array_equal(np.array(got[i][1]), expected[i][1])
        assert got[i][2] == expected[i][2]
        assert len(got[i][0]) == events[i].steps - 1 or got[i][2]


def test_vec_env_drives_every_queued_event_once(ngsim_events):
    events = list(ngsim_events)[:7]
    venv = VecCarFollowingEnv(events, n_envs=3)
    obs = venv.start(np.arange(7))
    steps, seen = 0, set()
    while not venv.done:
        seen.update(venv.event_of_slot[venv.sim.active].tolist())
        _, _, term, _, stepped, _ = venv.step(_policy(obs))
        assert not term.any()
        steps += int(stepped.sum())
        obs = venv.obs
    assert seen == set(range(7))
    assert steps == sum(e.steps - 1 for e in events)


def test_one_slot_vec_env_is_the_batch_simulator(ngsim_events):
    ev = ngsim_events[4]
    venv = VecCarFollowingEnv([ev], n_envs=1)
    sim = BatchSimulator([ev], n_slots=1)
    venv.start([0])
    sim.load([0], [0])
    rng = np.random.default_rng(0)
    while not venv.done:
        a = rng.uniform(-1, 1, 1)
        _, r, *_ = venv.step(a)
        assert r[0] == sim.step(a).reward[0]
