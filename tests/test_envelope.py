"""The safety envelope (runtime.envelope): the no-collision guarantee, property-tested over
random safe starts, leaders braking at most 8 m/s^2 and any controller (always +3 m/s^2
included), with and without actuator delay; the rule's formulas; the rate-limited release;
the supervisor's use of it; the emergency range on the CAN path."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces.can_codec import COMMAND_FRAME_ID, COMMAND_MESSAGE, default_codec
from interfaces.can_source import CanSource
from interfaces.vehicle_sim import VehicleSim
from runtime import constants as C
from runtime.contracts import Command, ControllerBase, ControllerState, SensorReading
from runtime.envelope import (
    REASONS,
    Envelope,
    EnvelopeConfig,
    in_safe_set,
    max_safe_accel_mps2,
    plan_travel_m,
    rss_safe_distance_m,
)
from runtime.plant import PlantConfig
from runtime.simulation import rollout
from runtime.supervisor import Supervisor, SupervisorConfig

CFG = EnvelopeConfig()
DT = C.DT_S


class Scripted(ControllerBase):
    """Row i plays ``commands[i]`` step by step (the last one held): any controller at all."""

    def __init__(self, commands: np.ndarray) -> None:
        self.commands = np.asarray(commands, dtype=np.float64)
        self.t = 0

    def reset(self, n: int) -> None:
        self.t = 0

    def act(self, obs: np.ndarray) -> np.ndarray:
        a = self.commands[:, min(self.t, self.commands.shape[1] - 1)]
        self.t += 1
        return a


def event(leader_mps: np.ndarray, follower0_mps: float, spacing0_m: float) -> np.ndarray:
    """An event matrix whose row 0 sets the follower's start (a closed-loop rollout uses only it)."""
    m = np.empty((len(leader_mps), 4))
    m[:, 0], m[:, 1], m[:, 3] = spacing0_m, follower0_mps, leader_mps
    m[:, 2] = m[:, 3] - m[:, 1]
    return m


def leader_profile(v0: float, segments, steps: int) -> np.ndarray:
    """Piecewise-constant accelerations (never below -8 m/s^2), never below 0 m/s, then braking at
    the last segment's rate (at most 8, at least 1 m/s^2) to a standstill, and standing there."""
    v = [v0]
    for accel, n in segments:
        for _ in range(n):
            v.append(max(v[-1] + accel * DT, 0.0))
    final = min(segments[-1][0], -1.0) if segments else -CFG.leader_brake_mps2
    while len(v) < steps:
        v.append(max(v[-1] + final * DT, 0.0))
    return np.array(v[:steps])


def safe_start(v0: float, vl0: float, slack_m: float, cfg: EnvelopeConfig = CFG) -> float:
    return float(rss_safe_distance_m(v0, vl0, cfg) + cfg.min_gap_m + slack_m)


def min_gaps(traj) -> np.ndarray:
    return np.array([traj.spacing_m[i, : traj.lengths[i]].min() for i in range(len(traj.lengths))])


# -- the guarantee -------------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(
    v0=st.floats(0.0, 40.0), vl0=st.floats(0.0, 40.0),
    slack=st.one_of(st.just(0.0), st.floats(0.0, 30.0)),
    segments=st.lists(st.tuples(st.sampled_from([-8.0, -8.0, -6.0, -4.0, -2.0, 0.0, 1.0, 3.0]),
                                st.integers(1, 40)), max_size=5),
    commands=st.lists(st.sampled_from([3.0, 3.0, 1.5, 0.0, -1.0, -3.0]), min_size=1, max_size=120),
    delay=st.sampled_from([0.0, 0.05, 0.1, 0.15]),
)
def test_no_collision_from_any_safe_start_for_any_controller_and_leader(v0, vl0, slack, segments, commands, delay):
    steps = 200
    m = event(leader_profile(vl0, segments, steps), v0, safe_start(v0, vl0, slack))
    script = np.array([np.full(len(commands), 3.0), commands])  # always +3, and anything at all
    traj = rollout(Scripted(script), [m, m], envelope=CFG, plant=PlantConfig(actuator_delay_s=delay))
    assert not traj.collided.any()
    assert (min_gaps(traj) > 0.9 * CFG.min_gap_m).all()  # the kept gap, less the simulator's discrete stop
    assert traj.accel_command_mps2.min() >= CFG.emergency_accel_mps2


def random_cases(n: int, seed: int, steps: int = 150, cfg: EnvelopeConfig = CFG):
    """Random safe starts, a fifth exactly on the boundary of the safe set, with leaders that brake
    at 8 m/s^2 right away or after random piecewise profiles."""
    rng = np.random.default_rng(seed)
    v0, vl0 = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
    slack = np.where(rng.uniform(size=n) < 0.2, 0.0, rng.exponential(5.0, n))
    mats = []
    for i in range(n):
        segments = [] if i % 3 == 0 else [(float(rng.choice([-8, -6, -3, 0, 1, 3])), int(rng.integers(1, 30)))
                                          for _ in range(3)]
        mats.append(event(leader_profile(vl0[i], segments, steps), v0[i], safe_start(v0[i], vl0[i], slack[i], cfg)))
    return mats


@pytest.mark.parametrize("delay", [0.0, 0.15])
def test_no_collision_in_two_thousand_random_cases_full_throttle(delay):
    mats = random_cases(2000, seed=int(delay * 100))
    traj = rollout(Scripted(np.full((len(mats), 1), 3.0)), mats, envelope=CFG,
                   plant=PlantConfig(actuator_delay_s=delay))
    assert not traj.collided.any() and min_gaps(traj).min() > 0.9 * CFG.min_gap_m


def test_outside_its_assumptions_the_envelope_promises_nothing():
    # the same cases collide without the envelope, and with a plant slower than rho covers: the
    # property above is not vacuous
    mats = random_cases(300, seed=7)
    full = Scripted(np.full((len(mats), 1), 3.0))
    assert rollout(full, mats).collided.mean() > 0.5
    slow = PlantConfig(actuator_delay_s=0.3)
    assert rollout(full, mats, envelope=CFG, plant=slow).collided.any()
    # told the plant's delay (rho = 0.4 s), and starting in its own safe set, it holds again
    wide = EnvelopeConfig(actuator_delay_s=0.3)
    assert not rollout(full, random_cases(300, seed=7, cfg=wide), envelope=wide, plant=slow).collided.any()


# -- the formulas ----------------------------------------------------------------------------------
def test_rss_safe_distance_is_lemma_2_by_hand():
    v, vl, rho, a, b = 20.0, 15.0, 0.25, 3.0, 8.0
    by_hand = v * rho + 0.5 * a * rho ** 2 + (v + rho * a) ** 2 / (2 * b) - vl ** 2 / (2 * b)
    assert float(rss_safe_distance_m(v, vl, CFG)) == pytest.approx(by_hand, rel=1e-12)
    assert CFG.response_time_s(DT) == pytest.approx(0.25)
    assert float(rss_safe_distance_m(0.0, 30.0, CFG)) == 0.0  # [.]_+: a fast leader needs no gap


def test_max_safe_accel_is_the_follower_accel_exactly_on_the_boundary_and_grows_with_the_gap():
    v, vl = np.full(5, 20.0), np.full(5, 15.0)
    edge = float(rss_safe_distance_m(20.0, 15.0, CFG)) + CFG.min_gap_m
    gaps = edge + np.array([-5.0, -1.0, 0.0, 1.0, 5.0])
    c = max_safe_accel_mps2(gaps, v, vl, np.full(5, CFG.follower_accel_mps2), CFG)
    assert c[2] == pytest.approx(CFG.follower_accel_mps2, abs=1e-9)
    assert (np.diff(c) > 0).all() and c[0] < 0 < c[-1]
    assert in_safe_set(gaps, v, vl, CFG).tolist() == [False, False, True, True, True]
    # with nothing in the pipeline (no delay), the plan is one bound over one period
    nodelay = EnvelopeConfig(actuator_delay_s=0.0)
    assert max_safe_accel_mps2(edge, 20.0, 15.0, -np.inf, nodelay) > CFG.follower_accel_mps2
    # no room at all: nothing fits
    assert max_safe_accel_mps2(0.5, 10.0, 0.0, 0.0, CFG) == -np.inf


@pytest.mark.parametrize("cfg", [CFG, EnvelopeConfig(actuator_delay_s=0.0)], ids=["delay", "no-delay"])
def test_the_float32_rule_is_within_a_few_1e5_of_exact_arithmetic(cfg):
    """The rule computes in float32 (as the generated C); the same formulas in float64 on the same
    (float32) inputs: c* within 2e-4 m/s^2 wherever it matters (above -10; lower is the emergency bound
    anyway), the plan's travel within 1e-4 m (measured: 7.2e-5 and 2.5e-5), against a kept gap of 1 m."""
    rng = np.random.default_rng(0)
    n = 200_000
    v, vl, r = (rng.uniform(lo, hi, n).astype(np.float32).astype(np.float64) for lo, hi in ((0, 40), (0, 40),
                                                                                            (-8, 3)))
    gap = np.maximum(rss_safe_distance_m(v, vl, cfg) + cfg.min_gap_m + rng.normal(0, 5, n), 0.0)
    gap = gap.astype(np.float32).astype(np.float64)
    c32 = max_safe_accel_mps2(gap, v, vl, r, cfg).astype(np.float64)
    c64 = max_safe_accel_mps2(gap, v, vl, r, cfg, dtype=np.float64)
    assert np.array_equal(np.isfinite(c32), np.isfinite(c64)) and c32.dtype == np.float64
    near = np.isfinite(c64) & (c64 > -10.0)
    assert near.mean() > 0.5 and np.abs(c32[near] - c64[near]).max() <= 2e-4
    a = rng.uniform(-8, 3, n).astype(np.float32).astype(np.float64)
    travel32 = plan_travel_m(v, a, r, cfg)
    assert travel32.dtype == np.float32
    assert np.abs(travel32 - plan_travel_m(v, a, r, cfg, dtype=np.float64)).max() <= 1e-4


def test_config_refuses_what_the_argument_cannot_cover():
    with pytest.raises(ValueError, match="follower_brake_mps2"):
        EnvelopeConfig(follower_brake_mps2=9.0)
    with pytest.raises(ValueError, match="emergency_accel_mps2"):
        EnvelopeConfig(emergency_accel_mps2=-6.0)
    with pytest.raises(ValueError, match="min_gap_m"):
        EnvelopeConfig(min_gap_m=-1.0)
    assert EnvelopeConfig(actuator_delay_s=0.15).history_periods(DT) == 2
    assert EnvelopeConfig(actuator_delay_s=0.1).history_periods(DT) == 1


# -- the release, the hysteresis, the reasons -------------------------------------------------------
def drive_one(readings, raw: float):
    sup = Supervisor()
    out = []
    for r in readings:
        v = sup.check_input(r)
        out.append(sup.decide(raw if v.observation is not None else None, v))
    return sup, out


def test_release_is_rate_limited_to_ten_m_per_s3_without_a_jerk_spike():
    danger = SensorReading(6.0, 20.0, -8.0)  # 6 m, closing at 8 m/s: emergency braking
    safe = SensorReading(80.0, 12.0, 0.0)
    sup, out = drive_one([danger] + [safe] * 14, raw=1.0)
    cmds = [d.accel_mps2 for d in out]
    assert cmds[0] == CFG.emergency_accel_mps2 and out[0].reason == "envelope_emergency"
    assert out[0].state == ControllerState.OVERRIDE
    rises = np.diff(cmds)
    assert rises.max() <= CFG.release_jerk_mps3 * DT + 1e-12  # at most 1 m/s^2 per period
    assert cmds[1:9] == pytest.approx([-7.0, -6.0, -5.0, -4.0, -3.0, -2.0, -1.0, 0.0])
    assert [d.reason for d in out[1:9]] == ["envelope_release"] * 8
    assert cmds[9:] == [1.0] * 6 and all(d.reason is None for d in out[9:])
    assert out[-1].state == ControllerState.ACTIVE
    assert sup.envelope_steps == 9 and sup.interventions == {"envelope_emergency": 1, "envelope_release": 8}


def test_limit_within_the_policy_range_and_nothing_on_a_safe_gap():
    sup, out = drive_one([SensorReading(60.0, 20.0, 0.0)] * 3, raw=2.5)
    assert [d.accel_mps2 for d in out] == [2.5] * 3 and not sup.interventions
    edge = float(rss_safe_distance_m(20.0, 18.0, CFG)) + CFG.min_gap_m
    _, out = drive_one([SensorReading(edge - 0.5, 20.0, -2.0)], raw=2.5)
    assert out[0].reason == "envelope_limit" and -3.0 <= out[0].accel_mps2 < 2.5


def test_a_stopped_follower_behind_a_stopped_leader_stays_stopped():
    # hysteresis: a controller that wants to creep into the last metre is held at 0, not let go
    # and braked at -8 in turn
    env = Envelope(CFG, 1)
    gap = CFG.min_gap_m + 0.05
    outs = []
    for _ in range(30):
        out, code = env.limit(np.array([[gap, 0.0, 0.0]]), np.array([0.8]))
        env.sent(out)
        outs.append(float(out[0]))
    assert min(outs) >= CFG.emergency_accel_mps2 and max(outs[5:]) <= 0.0
    # once the leader drives off, the follower may go again (ramped)
    for _ in range(15):
        out, code = env.limit(np.array([[gap + 1.0, 0.0, 3.0]]), np.array([0.8]))
        env.sent(out)
    assert float(out[0]) == 0.8 and int(code[0]) == 0


def test_off_is_the_controller_alone_and_reasons_are_named():
    sup = Supervisor(SupervisorConfig(envelope=EnvelopeConfig(enabled=False)))
    v = sup.check_input(SensorReading(6.0, 20.0, -8.0))
    assert sup.decide(1.0, v).accel_mps2 == 1.0 and sup.envelope_steps == 0
    assert REASONS[1:] == ("envelope_limit", "envelope_emergency", "envelope_release")


def test_rollout_and_supervisor_apply_the_same_rule():
    mats = random_cases(20, seed=3, steps=80)
    commands = np.random.default_rng(0).choice([3.0, 0.0, -2.0], size=(20, 80))
    traj = rollout(Scripted(commands), mats, envelope=CFG)
    from interfaces.replay import ReplaySource
    from runtime.loop import Loop

    for i in (0, 5, 11):
        loop = Loop(Scripted(commands[i: i + 1]), keep_commands=True)
        with ReplaySource(mats[i]) as src:
            loop.run(src)
        np.testing.assert_array_equal(np.array(loop.commands, dtype=np.float32),
                                      traj.accel_command_mps2[i, : traj.lengths[i] - 1].astype(np.float32))


# -- the emergency range on the CAN path -----------------------------------------------------------------
_channels = itertools.count()


def test_emergency_braking_travels_over_can_and_the_vehicle_applies_it():
    codec = default_codec()
    frame = codec.decode(COMMAND_FRAME_ID, codec.encode(COMMAND_MESSAGE, 0, accel_cmd_mps2=-8.0, controller_state=2))
    assert frame.accel_cmd_mps2 == -8.0
    ch = f"test-envelope-{next(_channels)}"
    m = event(np.full(40, 20.0), 20.0, 50.0)
    with VehicleSim(ch, "virtual", [m], wait_for_command=False) as sim, CanSource(ch, "virtual") as src:
        sim.step()
        src.read()
        src.send(Command(-8.0, ControllerState.OVERRIDE))
        state = sim.step()
    assert state.accel_applied_mps2 == -8.0 and math.isclose(state.follower_speed_mps, 19.2, abs_tol=1e-9)
    assert state.command_state == ControllerState.OVERRIDE

def test_one_car_on_floats_and_a_batch_on_numpy_give_identical_commands():
    rng = np.random.default_rng(5)
    n = 300
    batch, single = Envelope(CFG, n), [Envelope(CFG, 1) for _ in range(n)]
    for _ in range(40):
        obs = np.column_stack([rng.uniform(-1, 60, n), rng.uniform(0, 35, n), rng.uniform(-15, 5, n)])
        u = rng.uniform(-3, 3, n)
        out, code = batch.limit(obs, u)
        batch.sent(out)
        for i, e in enumerate(single):
            o, c = e.limit(obs[i: i + 1], u[i: i + 1])
            e.sent(o)
            assert o[0] == out[i] and c[0] == code[i]
    assert {int(c) for c in code} <= set(range(len(REASONS)))
