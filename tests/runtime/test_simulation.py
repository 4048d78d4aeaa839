"""BatchSimulator and rollout against a plain per-event Python loop over kinematic_step and reward_terms."""

from __future__ import annotations

import numpy as np
import pytest

from runtime import constants as C
from runtime.contracts import ControllerBase
from runtime.kinematics import kinematic_step
from runtime.scoring.reward import RewardConfig, reward_terms
from runtime.simulation import BatchSimulator, Trajectories, rollout


def make_event(steps: int, seed: int, gap_m: float = 25.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    follower = np.clip(14.0 + np.cumsum(rng.normal(0, 0.08, steps)), 0.0, None)
    leader = np.clip(13.0 + np.cumsum(rng.normal(0, 0.08, steps)), 0.0, None)
    rel = leader - follower
    spacing = gap_m + np.concatenate([[0.0], np.cumsum(0.05 * (rel[:-1] + rel[1:]))])
    return np.column_stack([spacing, follower, rel, leader])


def policy(obs: np.ndarray) -> np.ndarray:
    """A deterministic feedback law on the float32 observation (spacing, speed, relative speed)."""
    obs = np.asarray(obs, dtype=np.float64).reshape(-1, 3)
    return 0.2 * (obs[:, 0] - 1.4 * obs[:, 1] - 4.0) + 0.8 * obs[:, 2]


class Feedback(ControllerBase):
    name = "feedback"

    def act(self, obs: np.ndarray) -> np.ndarray:
        return policy(obs)


class FullThrottle(ControllerBase):
    def act(self, obs: np.ndarray) -> np.ndarray:
        return np.full(len(obs), 3.0)


def reference(m: np.ndarray, act, cfg: RewardConfig = RewardConfig()) -> dict[str, np.ndarray | bool]:
    """One event, one step at a time, exactly as the paper describes the simulation."""
    s, v, dv = m[0, 0], m[0, 1], m[0, 2]
    a_prev = (m[1, 1] - m[0, 1]) / C.DT_S  # the human's first acceleration (README convention)
    out: dict[str, list] = {"reward": [], "f_ttc": [], "f_headway": [], "f_jerk": [], "spacing": [s], "speed": [v]}
    terminated = False
    for t in range(len(m) - 1):
        obs = np.array([[s, v, dv]], dtype=np.float32)
        a = float(np.clip(act(obs)[0], C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2))
        nxt = kinematic_step(s, v, dv, m[t + 1, 3], a)
        jerk = (float(nxt.accel_realised_mps2) - a_prev) / C.DT_S
        terms = reward_terms(nxt.spacing_m, nxt.follower_speed_mps, nxt.relative_speed_mps, jerk, cfg)
        for k in ("reward", "f_ttc", "f_headway", "f_jerk"):
            out[k].append(float(getattr(terms, k)))
        s, v, dv, a_prev = float(nxt.spacing_m), float(nxt.follower_speed_mps), float(nxt.relative_speed_mps), \
            float(nxt.accel_realised_mps2)
        out["spacing"].append(s)
        out["speed"].append(v)
        if s <= 0.0:
            terminated = True
            break
    return {**{k: np.array(x) for k, x in out.items()}, "terminated": terminated}


@pytest.fixture()
def events() -> list[np.ndarray]:
    return [make_event(40 + 9 * i, seed=i) for i in range(6)]


def test_batch_equals_the_per_event_loop(events):
    sim = BatchSimulator(events)
    sim.load_all()
    got = {i: {"reward": [], "f_ttc": [], "f_headway": [], "f_jerk": []} for i in range(len(events))}
    ends = {}
    step = 0
    while sim.active.any():
        res = sim.step(policy(sim.observation()))
        step += 1
        for i in np.flatnonzero(res.stepped):
            for k in got[i]:
                got[i][k].append(float(getattr(res.terms, k)[i]))
        for i in np.flatnonzero(res.truncated | res.terminated):
            ends[int(i)] = (step, bool(res.terminated[i]))
        assert not (res.terms.reward[~res.stepped]).any()  # idle slots give nothing
    for i, m in enumerate(events):
        ref = reference(m, policy)
        for k in got[i]:
            np.testing.assert_allclose(got[i][k], ref[k], rtol=1e-12, atol=1e-12)
        # truncated at the last data row: T - 1 steps, not terminated
        assert ends[i] == (len(m) - 1, False) == (len(ref["reward"]), ref["terminated"])


def test_truncation_at_the_event_end_and_final_observation():
    m = make_event(5, seed=1)
    sim = BatchSimulator([m])
    sim.load_all()
    flags = []
    for _ in range(4):
        res = sim.step(np.zeros(1))
        flags.append((bool(res.terminated[0]), bool(res.truncated[0])))
    assert flags == [(False, False)] * 3 + [(False, True)]
    assert not sim.active[0] and sim.t[0] == 4
    ref = reference(m, lambda obs: np.zeros(1))
    np.testing.assert_allclose(res.observation[0], [ref["spacing"][-1], ref["speed"][-1], m[4, 3] - ref["speed"][-1]],
                               rtol=1e-6)
    res = sim.step(np.ones(1))  # stepping an idle slot changes nothing
    assert not res.stepped[0] and res.reward[0] == 0.0 and sim.t[0] == 4


def test_termination_on_collision():
    m = make_event(60, seed=2, gap_m=3.0)  # small gap, full throttle: it will hit the leader
    full = lambda obs: np.full(len(obs), 3.0)  # noqa: E731
    ref = reference(m, full, RewardConfig(collision_penalty=50.0))
    assert ref["terminated"]
    sim = BatchSimulator([m, make_event(60, seed=3)], reward=RewardConfig(collision_penalty=50.0))
    sim.load_all()
    rewards = []
    while sim.active[0]:
        res = sim.step(np.full(2, 3.0))
        rewards.append(res.reward[0])
    assert res.terminated[0] and not res.truncated[0]
    assert sim.spacing_m[0] <= 0.0
    np.testing.assert_allclose(rewards, ref["reward"], rtol=1e-12)
    assert rewards[-1] < -50.0  # floor of F_TTC plus the penalty on the collision step


def test_slots_are_reloaded_with_new_events(events):
    # 2 slots drive 6 events: a finished slot takes the next event at once
    sim = BatchSimulator(events, n_slots=2)
    sim.load([0, 1], [0, 1])
    queue = list(range(2, len(events)))
    got: dict[int, list[float]] = {i: [] for i in range(len(events))}
    while sim.active.any():
        ev = sim.event_of_slot.copy()
        res = sim.step(policy(sim.observation()))
        for slot in np.flatnonzero(res.stepped):
            got[int(ev[slot])].append(float(res.reward[slot]))
        done = np.flatnonzero(res.truncated | res.terminated)
        for slot in done:
            if queue:
                sim.load([slot], [queue.pop(0)])
                assert sim.t[slot] == 0 and sim.active[slot]
                np.testing.assert_array_equal(sim.observation()[slot],
                                              events[sim.event_of_slot[slot]][0, :3].astype(np.float32))
    for i, m in enumerate(events):
        np.testing.assert_allclose(got[i], reference(m, policy)["reward"], rtol=1e-12, atol=1e-12)


def test_actions_are_clipped_to_the_plant_bounds_and_nan_is_zero():
    # the actuator takes the envelope's emergency braking (-8 m/s^2), below the policy's -3
    m = make_event(10, seed=4)
    a = BatchSimulator([m, m, m, m])
    a.load_all()
    res = a.step(np.array([100.0, np.nan, -100.0, -5.0]))
    np.testing.assert_allclose(res.accel_realised_mps2, [3.0, 0.0, -8.0, -5.0])


def test_rollout_matches_the_loop_and_the_collision(events):
    crash = make_event(60, seed=2, gap_m=3.0)
    evs = [*events, crash]
    traj = rollout(Feedback(), evs)
    for i, m in enumerate(events):
        ref = reference(m, policy)
        assert traj.lengths[i] == len(m) and not traj.collided[i]
        np.testing.assert_allclose(traj.spacing_m[i, : len(m)], ref["spacing"], rtol=1e-12)
        np.testing.assert_allclose(traj.follower_speed_mps[i, : len(m)], ref["speed"], rtol=1e-12)
        np.testing.assert_array_equal(traj.leader_speed_mps[i, : len(m)], m[:, 3])
    full = rollout(FullThrottle(), [crash])
    ref = reference(crash, lambda obs: np.full(len(obs), 3.0))
    assert full.collided[0] and full.lengths[0] == len(ref["spacing"]) < len(crash)
    np.testing.assert_allclose(full.spacing_m[0, : full.lengths[0]], ref["spacing"], rtol=1e-12)
    assert (full.spacing_m[0, full.lengths[0]:] == ref["spacing"][-1]).all()  # padded with the last value
    assert (full.accel_command_mps2[0, : full.lengths[0] - 1] == 3.0).all()


class HumanReplay(ControllerBase):
    """Plays the recorded human acceleration back, by step index."""

    def __init__(self, events):
        self.accel = [np.diff(m[:, 1]) / C.DT_S for m in events]
        self.t = 0

    def reset(self, n):
        self.t = 0

    def act(self, obs):
        a = np.array([acc[min(self.t, len(acc) - 1)] for acc in self.accel])
        self.t += 1
        return a


@pytest.mark.ngsim
def test_replaying_the_human_acceleration_reproduces_the_data(ngsim_events):
    # some humans brake or accelerate harder than the paper's +-3 m/s^2 (up to 5 m/s^2):
    # the simulator clips those, so replay only events within the bounds
    mats = [e.matrix for e in ngsim_events.events[:80] if np.abs(np.diff(e.matrix[:, 1])).max() / C.DT_S <= 3.0]
    assert len(mats) > 40
    traj = rollout(HumanReplay(mats), mats)
    human = Trajectories.human(mats)
    np.testing.assert_array_equal(traj.lengths, human.lengths)
    np.testing.assert_allclose(traj.follower_speed_mps, human.follower_speed_mps, atol=1e-9)
    # the spacing drifts only by the data's own departure from the trapezoid rule
    assert np.abs(traj.spacing_m - human.spacing_m).max() < 0.3


# --- memory follows the steps, not events x longest event ---------------------------------

@pytest.fixture()
def one_long_beside_short(event_from_leader) -> list[np.ndarray]:
    """30 events of 50 steps and one of 2000: padded to the longest, 31 x 2000 = 62,000 cells
    for 3,500 steps (18x)."""
    return [event_from_leader(np.full(50, 10.0 + 0.1 * i), 10.0, 20.0) for i in range(30)] + \
        [event_from_leader(np.full(2000, 12.0), 12.0, 25.0)]


def _array_bytes(obj: object, depth: int = 2) -> int:
    """Bytes of every numpy array an object holds in its attributes (and theirs, ``depth`` deep)."""
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if depth == 0 or not hasattr(obj, "__dict__"):
        return 0
    return sum(_array_bytes(v, depth - 1) for v in vars(obj).values())


def test_simulator_and_trajectories_hold_the_steps_not_the_padding(one_long_beside_short):
    events = one_long_beside_short
    steps = sum(len(m) for m in events)  # 3500
    sim = BatchSimulator(events)
    assert _array_bytes(sim) <= 4 * 8 * steps + 20 * 8 * len(events)  # the rows, plus per-slot state
    traj = rollout(Feedback(), events)
    human = Trajectories.human(events)
    for t in (traj, human):
        assert t.lengths.sum() == steps
        assert _array_bytes(t) == t.nbytes <= 4 * 8 * steps + 3 * 8 * len(events)  # 3 states (+ commands)
        assert t.spacing_m.shape == (len(events), 2000)  # the padded view, only on request


def test_rollout_and_score_allocate_with_the_steps(one_long_beside_short):
    """Peak bytes allocated by each phase (tracemalloc sees numpy's buffers; deterministic):
    at most 30 float arrays of the steps (measured: 7, 17, 14). The padded version peaked at
    91 (human), 153 (rollout) and 187 (score) such arrays on these events."""
    import tracemalloc

    from runtime.scoring.metrics import score

    events = one_long_beside_short
    budget = 30 * 8 * sum(len(m) for m in events)
    warm = events[:2]  # first calls fill caches (imports, ufunc loops) that are not per-step memory
    score(rollout(Feedback(), warm), Trajectories.human(warm))
    tracemalloc.start()
    try:
        def peak_of(fn):
            base = tracemalloc.get_traced_memory()[0]
            tracemalloc.reset_peak()
            out = fn()
            return out, tracemalloc.get_traced_memory()[1] - base

        human, human_peak = peak_of(lambda: Trajectories.human(events))
        traj, rollout_peak = peak_of(lambda: rollout(Feedback(), events))
        m, score_peak = peak_of(lambda: score(traj, human))
    finally:
        tracemalloc.stop()
    assert m["events"] == 31 and m["collisions"] == 0
    assert max(human_peak, rollout_peak, score_peak) <= budget, (human_peak, rollout_peak, score_peak, budget)


def test_padded_and_flat_forms_agree(events):
    traj = rollout(Feedback(), events)
    again = Trajectories(traj.spacing_m, traj.follower_speed_mps, traj.leader_speed_mps, traj.lengths,
                         traj.collided, traj.accel_command_mps2)
    for name in ("spacing_steps", "follower_speed_steps", "leader_speed_steps", "command_steps", "lengths"):
        np.testing.assert_array_equal(getattr(again, name), getattr(traj, name))
    flat = Trajectories.from_steps(traj.spacing_steps, traj.follower_speed_steps, traj.leader_speed_steps,
                                   traj.lengths, traj.collided, traj.command_steps, width=traj.width)
    np.testing.assert_array_equal(flat.spacing_m, traj.spacing_m)
    np.testing.assert_array_equal(flat.accel_command_mps2, traj.accel_command_mps2)
