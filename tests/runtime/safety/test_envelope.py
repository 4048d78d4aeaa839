"""The safety envelope (runtime.safety.envelope): the no-collision guarantee, property-tested over
random safe starts, leaders braking at most 8 m/s^2 and any controller (always +3 m/s^2
included), with and without actuator delay; the rule's formulas; the rate-limited release;
the supervisor's use of it; the emergency range on the CAN path."""

from __future__ import annotations

import itertools
import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces.can.codec import COMMAND_FRAME_ID, COMMAND_MESSAGE, default_codec
from interfaces.can.source import CanSource
from interfaces.can.vehicle_sim import VehicleSim
from runtime import constants as C
from runtime.contracts import Command, ControllerBase, ControllerState, SensorReading
from runtime.plant import PlantConfig
from runtime.safety.envelope import (
    REASONS,
    Envelope,
    EnvelopeConfig,
    add_envelope_arguments,
    envelope_from_args,
    envelope_options,
    envelope_summary,
    in_safe_set,
    max_safe_accel_mps2,
    plan_travel_m,
    rss_safe_distance_m,
)
from runtime.safety.supervisor import Supervisor, SupervisorConfig
from runtime.simulation import rollout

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


def test_rss_safe_distance_at_low_speeds_and_negative_speeds_as_standstill():
    rho, a, b = 0.25, 3.0, 8.0

    def by_hand(v, vl):
        return max(v * rho + 0.5 * a * rho ** 2 + (v + rho * a) ** 2 / (2 * b) - vl ** 2 / (2 * b), 0.0)

    for v, vl in ((0.0, 0.0), (0.5, 0.0), (10.0, 0.5), (10.0, 0.0)):
        assert float(rss_safe_distance_m(v, vl, CFG)) == pytest.approx(by_hand(v, vl), rel=1e-12)
    # a negative reading is a car standing (a reversing leader does not stop the follower sooner)
    assert float(rss_safe_distance_m(-3.0, 0.0, CFG)) == pytest.approx(by_hand(0.0, 0.0), rel=1e-12)
    assert float(rss_safe_distance_m(10.0, -2.0, CFG)) == pytest.approx(by_hand(10.0, 0.0), rel=1e-12)


def test_the_safe_set_takes_the_readings_error_bounds_against_the_follower():
    errs = EnvelopeConfig(gap_error_m=2.0, relative_speed_error_mps=1.0)
    edge = float(rss_safe_distance_m(20.0, 14.0, errs)) + errs.min_gap_m + 2.0  # the leader 1 m/s slower
    assert in_safe_set(np.array([edge - 1e-6, edge + 1e-6]), 20.0, 15.0, errs).tolist() == [False, True]
    assert in_safe_set(edge - 1.0, 20.0, 15.0, CFG)  # without the error bounds, a metre less is still safe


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
def test_exactly_no_budget_left_a_standing_car_may_stand_and_a_moving_one_has_no_command(cfg):
    # min_gap_m behind a standing leader: nothing more may be travelled
    assert float(max_safe_accel_mps2(cfg.min_gap_m, 0.0, 0.0, 0.0, cfg)) == 0.0  # standing still fits exactly
    assert float(max_safe_accel_mps2(cfg.min_gap_m, 5.0, 0.0, 0.0, cfg)) == -np.inf  # moving: no braking fits


@pytest.mark.parametrize("cfg", [CFG, EnvelopeConfig(actuator_delay_s=0.0)], ids=["delay", "no-delay"])
def test_a_car_that_stops_within_the_plan_travels_its_braking_distance_only(cfg):
    assert float(plan_travel_m(0.5, -8.0, -8.0, cfg)) == pytest.approx(0.5 ** 2 / (2 * 8.0), rel=1e-6)
    assert float(plan_travel_m(0.0, 0.0, 0.0, cfg)) == 0.0  # standing, commanded 0: it stays where it is
    assert float(plan_travel_m(0.0, -8.0, -8.0, cfg)) == 0.0


@pytest.mark.parametrize("cfg", [CFG, EnvelopeConfig(actuator_delay_s=0.0)], ids=["delay", "no-delay"])
def test_the_largest_safe_command_spends_the_whole_budget(cfg):
    """c* is the largest command that fits: the plan it certifies (R during the delay, c* for one
    period, then b_f to a stop) travels exactly the budget gap - min_gap + v_l^2 / (2 b_l), in each
    branch: c* held for all of rho (a1 >= R), the pipeline's R first (a1 < R), and a stop within the
    period (little room)."""
    rng = np.random.default_rng(1)
    n = 20_000
    v, vl = rng.uniform(0, 40, n), rng.uniform(0, 40, n)
    r = rng.choice([3.0, 1.0, -2.0], n)
    gap = rss_safe_distance_m(v, vl, cfg) + cfg.min_gap_m + rng.normal(0, 5, n)
    gap = np.where(rng.uniform(size=n) < 0.1, cfg.min_gap_m + rng.uniform(0, 2, n), gap)  # little room
    gap, v, vl, r = (x.astype(np.float32).astype(np.float64) for x in (gap, v, vl, r))
    c = max_safe_accel_mps2(gap, v, vl, r, cfg, dtype=np.float64)
    budget = gap - cfg.min_gap_m + vl * vl / (2 * cfg.leader_brake_mps2)
    fits = np.isfinite(c)
    travel = plan_travel_m(v, c, r, cfg, dtype=np.float64)
    assert fits.mean() > 0.5 and np.abs(travel[fits] - budget[fits]).max() < 1e-6
    assert (budget[~fits] <= 1e-9).all() or cfg.delay_s > 0  # no command fits only without any room
    branches = [fits & (c >= r), fits & (c < r) & (v + c * cfg.response_time_s(DT) > 0), fits & (c < -8.0)]
    assert all(b.sum() > 100 for b in branches)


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
    assert EnvelopeConfig(actuator_delay_s=0.0).history_periods(DT) == 0


def test_the_slack_rate_lies_in_zero_to_one_both_ends_checked():
    assert EnvelopeConfig(slack_rate=1.0).slack_rate == 1.0  # the end 1 is allowed: no slack kept
    for bad in (0.0, 1.0 + 1e-9, 1.5):
        with pytest.raises(ValueError, match="slack_rate"):
            EnvelopeConfig(slack_rate=bad)


def test_the_delay_is_actuator_plus_sensor_and_a_rounding_excess_adds_no_period():
    both = EnvelopeConfig(actuator_delay_s=0.1, sensor_delay_s=0.2)
    assert both.delay_s == pytest.approx(0.3) and both.response_time_s(DT) == pytest.approx(0.4)
    assert both.delay_s / DT > 3.0  # 0.30000000000000004 / 0.1: the float sum is a hair above 3 periods
    assert both.history_periods(DT) == 3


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


def test_the_rule_plans_with_the_gap_and_the_leader_less_their_error_bounds():
    rng = np.random.default_rng(2)
    n = 400  # float32-exact readings: quarter metres, whole m/s
    gap, v, rel = rng.integers(8, 240, n) / 4.0, rng.integers(0, 35, n).astype(float), rng.integers(-10, 6, n) * 1.0
    u = np.full(n, 3.0)
    errs = EnvelopeConfig(gap_error_m=2.0, relative_speed_error_mps=1.0)
    out_e, code_e = Envelope(errs, n).limit(np.column_stack([gap, v, rel]), u)
    out, code = Envelope(CFG, n).limit(np.column_stack([gap - 2.0, v, rel - 1.0]), u)
    assert (code != 0).sum() > 50 and np.array_equal(out_e, out) and np.array_equal(code_e, code)


def test_the_barrier_keeps_seventy_percent_of_the_last_slack():
    # within the policy's range the plan's slack may shrink by at most slack_rate (0.3) per period
    v = 20.0
    edge = float(rss_safe_distance_m(v, v, CFG)) + CFG.min_gap_m  # +3 m/s^2 fits exactly here
    env = Envelope(CFG, 1)
    env.slack_m[0] = 15.0  # the last plan had 15 m to spare; +3 now would leave 10 m
    out, code = env.limit(np.array([[edge + 10.0, v, 0.0]]), np.array([3.0]))
    assert REASONS[code[0]] == "envelope_limit" and -3.0 < out[0] < 3.0
    env.sent(out)
    assert float(env.slack_m[0]) == pytest.approx(0.7 * 15.0, abs=2e-3)
    # keeping 70 % of 20 m would take braking harder than -3: the barrier brakes at -3 exactly (its floor),
    # and that is a limit within the policy's range, not an emergency
    env = Envelope(CFG, 1)
    env.slack_m[0] = 20.0
    out, code = env.limit(np.array([[edge + 10.0, v, 0.0]]), np.array([3.0]))
    assert out[0] == -3.0 and REASONS[code[0]] == "envelope_limit"


@pytest.mark.parametrize("delay", [0.0, 1e-11], ids=["none", "below-a-period-rounding"])
def test_on_a_safe_gap_every_command_passes_as_given_and_nothing_is_ramped(delay):
    # the release ramp follows only a period in which the envelope lowered the command; a delay too short
    # to hold any earlier command (k = 0) leaves nothing in the pipeline
    env = Envelope(EnvelopeConfig(actuator_delay_s=delay), 1)
    assert env.k == 0
    for u in (-3.0, 3.0, -3.0, 3.0, 0.0, 2.0):
        out, code = env.limit(np.array([[80.0, 12.0, 0.0]]), np.array([u]))
        env.sent(out)
        assert out[0] == u and code[0] == 0 and not env.engaged[0]


def test_a_lost_lead_ends_the_hysteresis_and_forgets_the_slack_of_that_car_only():
    env = Envelope(CFG, 2)
    danger = np.array([[6.0, 20.0, -8.0], [6.0, 20.0, -8.0]])
    out, code = env.limit(danger, np.array([1.0, 1.0]))
    env.sent(out)
    assert env.engaged.tolist() == [True, True] and np.isfinite(env.slack_m).all()
    env.lost_lead(np.array([True, False]))
    assert env.engaged.tolist() == [False, True]
    assert env.slack_m[0] == np.inf and np.isfinite(env.slack_m[1]) and env.slack_m.dtype == np.float32
    # the car without a lead is judged afresh: a safe gap now lets its command through at once, unramped
    out, code = env.limit(np.array([[80.0, 12.0, 0.0], [80.0, 12.0, 0.0]]), np.array([1.0, 1.0]))
    assert out[0] == 1.0 and code[0] == 0
    assert out[1] < 1.0 and REASONS[code[1]] == "envelope_release"


def _envelope_parser(both: bool = False):
    import argparse

    p = argparse.ArgumentParser(prog="x")
    add_envelope_arguments(p, both=both)
    return p


def test_the_command_line_gives_the_config_and_back():
    p = _envelope_parser()
    assert "(default: on)" in p.format_help() and envelope_from_args(p.parse_args([])) == CFG
    both = _envelope_parser(both=True)
    assert "default: both" in both.format_help() and envelope_from_args(both.parse_args([])).enabled
    off = envelope_from_args(p.parse_args(["--envelope", "off"]))
    assert not off.enabled and envelope_options(off) == ["--envelope", "off"]
    assert envelope_options(CFG) == []
    given = ["--envelope-delay-s", "0.2", "--envelope-leader-brake", "6", "--envelope-brake", "6",
             "--envelope-min-gap-m", "0"]
    cfg = envelope_from_args(p.parse_args(given))
    assert (cfg.actuator_delay_s, cfg.leader_brake_mps2, cfg.follower_brake_mps2, cfg.min_gap_m) == (0.2, 6.0, 6.0, 0.0)
    assert cfg.emergency_accel_mps2 == -6.0  # a leader assumed to brake less than 8: the bound is its braking
    assert envelope_options(cfg) == given and envelope_from_args(p.parse_args(envelope_options(cfg))) == cfg
    low = envelope_from_args(p.parse_args(["--envelope-leader-brake", "0.5", "--envelope-brake", "0.5",
                                           "--envelope-min-gap-m", "0.5"]))
    assert (low.follower_brake_mps2, low.emergency_accel_mps2, low.min_gap_m) == (0.5, -0.5, 0.5)


@pytest.mark.parametrize("argv, message", [
    (["--envelope-brake", "0"], "--envelope-brake: must be a number > 0"),
    (["--envelope-leader-brake", "inf"], "--envelope-leader-brake: must be a number > 0"),
    (["--envelope-min-gap-m", "-0.5"], "--envelope-min-gap-m: must be a number >= 0"),
    (["--envelope-gap-error-m", "nan"], "--envelope-gap-error-m: must be a number >= 0"),
    (["--envelope-brake", "8.5"], "more than --envelope-leader-brake"),
    (["--envelope-leader-brake", "9", "--envelope-brake", "8.5"], "more than the emergency bound"),
])
def test_the_command_line_refuses_what_the_envelope_cannot_cover(argv, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        envelope_from_args(_envelope_parser().parse_args(argv))


def test_the_summary_gives_the_response_time_to_the_nanosecond():
    s = envelope_summary(CFG)
    assert s["response_time_s"] == 0.25 and s["actuator_delay_s"] == CFG.actuator_delay_s and s["enabled"]
    assert envelope_summary(EnvelopeConfig(sensor_delay_s=4e-10))["response_time_s"] == 0.25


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
