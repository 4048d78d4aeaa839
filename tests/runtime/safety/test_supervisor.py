"""Safety supervisor: bounds, fallback entry/ramp/recovery, stale input, faults, override."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.contracts import ControllerState, InputVerdict, SensorReading
from runtime.safety.cruise import CruiseConfig
from runtime.safety.driver import DriverInput
from runtime.safety.envelope import OFF
from runtime.safety.supervisor import Supervisor, SupervisorConfig

GOOD = SensorReading(30.0, 20.0, 0.0)


def step(sup: Supervisor, reading: SensorReading, raw: float = 0.5):
    """One period as the loop runs it: the controller runs only on an observation the verdict allows."""
    verdict = sup.check_input(reading)
    obs = verdict.observation
    return obs, sup.decide(raw if obs is not None else None, verdict)


def test_valid_input_passes_the_command_through():
    sup = Supervisor()
    obs, d = step(sup, GOOD, 1.25)
    assert obs == (30.0, 20.0, 0.0)
    assert d.accel_mps2 == 1.25 and d.state == ControllerState.ACTIVE and d.reason is None
    assert not sup.interventions


@pytest.mark.parametrize("reading, reason", [
    (SensorReading(math.nan, 20.0, 0.0), "nonfinite"),
    (SensorReading(30.0, math.inf, 0.0), "nonfinite"),
    (SensorReading(-1.0, 20.0, 0.0), "negative_gap"),
    (SensorReading(30.0, -0.5, 0.0), "negative_speed"),
    (SensorReading(400.0, 20.0, 0.0), "out_of_range"),
    (SensorReading(30.0, 90.0, 0.0), "out_of_range"),
    (SensorReading(30.0, 20.0, -60.0), "out_of_range"),
    (SensorReading(30.0, 20.0, 0.0, lead_valid=False), "no_lead"),
    (SensorReading(30.0, 20.0, 0.0, fault="crc"), "crc"),
    (SensorReading(30.0, 20.0, 0.0, fresh=False, fault="counter"), "counter"),
])
def test_bad_input_enters_fallback_at_once_with_its_reason(reading, reason):
    sup = Supervisor()
    step(sup, GOOD)
    obs, d = step(sup, reading)
    assert obs is None
    assert d.state == ControllerState.FALLBACK and d.reason == reason
    assert sup.interventions == {reason: 1} and sup.fallback_entries == 1


def test_fallback_ramp_is_jerk_limited_toward_minus_two_and_holds_harder_braking():
    cfg = SupervisorConfig()
    sup = Supervisor(cfg, dt_s=0.1)
    step(sup, GOOD, 1.0)
    bad = SensorReading(math.nan, 20.0, 0.0)
    seen = [step(sup, bad)[1].accel_mps2 for _ in range(8)]
    assert seen == pytest.approx([0.5, 0.0, -0.5, -1.0, -1.5, -2.0, -2.0, -2.0])
    # already braking harder than the fallback target: held, not released
    sup2 = Supervisor(cfg)
    step(sup2, GOOD, -2.8)
    assert [step(sup2, bad)[1].accel_mps2 for _ in range(3)] == [-2.8, -2.8, -2.8]


def test_stale_only_after_three_periods_without_a_valid_frame_and_recovery_after_three_frames():
    sup = Supervisor()
    step(sup, GOOD, 1.0)
    old = SensorReading(30.0, 20.0, 0.0, fresh=False)
    # periods 1 and 2 without a frame: the controller still runs on the last valid observation
    for _ in range(2):
        obs, d = step(sup, old, 0.7)
        assert obs == (30.0, 20.0, 0.0) and d.state == ControllerState.ACTIVE and d.accel_mps2 == 0.7
    obs, d = step(sup, old)
    assert obs is None and d.state == ControllerState.FALLBACK and d.reason == "stale"
    # valid frames again: FALLBACK (ramp) for the first two, ACTIVE from the third on
    fresh = SensorReading(29.0, 20.0, -0.5)
    states = [step(sup, fresh, 0.3)[1] for _ in range(4)]
    assert [s.state for s in states] == [ControllerState.FALLBACK] * 2 + [ControllerState.ACTIVE] * 2
    assert [s.reason for s in states] == [None] * 4
    assert states[2].accel_mps2 == 0.3
    assert sup.interventions == {"stale": 1}
    assert sup.fallback_entries == 1 and sup.fallback_steps == 3


def test_no_frame_before_the_first_valid_one_is_stale():
    sup = Supervisor()
    _, d = step(sup, SensorReading(math.nan, math.nan, math.nan, fresh=False))
    assert d.state == ControllerState.FALLBACK and d.reason == "stale"


def test_policy_nan_and_out_of_range_commands():
    sup = Supervisor()
    assert step(sup, GOOD, 7.0)[1].accel_mps2 == 3.0
    assert sup.interventions["clamp"] == 1
    d = step(sup, GOOD, math.nan)[1]
    assert d.state == ControllerState.FALLBACK and d.reason == "policy_nonfinite"
    assert math.isfinite(d.accel_mps2)


def test_collision_override_is_off_by_default_and_brakes_when_on():
    closing = SensorReading(8.0, 25.0, -10.0)  # 8 m gap, closing at 10 m/s: cannot stop behind the leader
    off = Supervisor(SupervisorConfig(envelope=OFF))  # (the envelope, on by default, would brake here too)
    assert step(off, closing, 1.0)[1].state == ControllerState.ACTIVE
    on = Supervisor(SupervisorConfig(collision_override=True, envelope=OFF))
    assert on.stopping_distance_violated((8.0, 25.0, -10.0))
    assert not on.stopping_distance_violated((60.0, 20.0, 0.0))
    d = step(on, closing, 1.0)[1]
    assert d.state == ControllerState.OVERRIDE and d.accel_mps2 == -3.0 and d.reason == "collision_override"
    assert on.override_steps == 1
    # a safe state afterwards returns to the controller
    assert step(on, SensorReading(60.0, 20.0, 0.0), 0.2)[1].state == ControllerState.ACTIVE


@pytest.mark.parametrize("speed_mps, rel_mps", [(20.0, 0.0), (30.0, -4.0), (10.0, -2.0),
                                               (10.0, -9.1),  # a leader at 0.9 m/s: not yet stopped
                                               (10.0, -12.0)])  # a leader speed below 0 counts as 0
def test_collision_override_boundary_holds_the_reaction_distance(speed_mps, rel_mps):
    """gap + v_l^2 / (2 b) >= v_f tau + v_f^2 / (2 b) + s_min, at its boundary: the gap the rule
    needs includes the v_f * tau driven during the reaction time (a hand computation of it)."""
    cfg = SupervisorConfig(collision_override=True, envelope=OFF)
    on = Supervisor(cfg)
    b, tau, s_min = cfg.override_brake_mps2, cfg.override_reaction_s, cfg.override_min_gap_m
    v_l = max(speed_mps + rel_mps, 0.0)
    boundary_gap_m = speed_mps * tau + (speed_mps ** 2 - v_l ** 2) / (2 * b) + s_min
    assert speed_mps * tau >= 1.0  # the reaction term is far above the float32 rounding of the boundary
    for margin_m in (0.05, 0.5 * speed_mps * tau):
        assert on.stopping_distance_violated((boundary_gap_m - margin_m, speed_mps, rel_mps))
        assert not on.stopping_distance_violated((boundary_gap_m + margin_m, speed_mps, rel_mps))
    d = step(on, SensorReading(boundary_gap_m - 0.05, speed_mps, rel_mps), 1.0)[1]
    assert d.reason == "collision_override" and d.accel_mps2 == -3.0
    d = step(Supervisor(cfg), SensorReading(boundary_gap_m + 0.05, speed_mps, rel_mps), 1.0)[1]
    assert d.reason is None and d.accel_mps2 == 1.0


def test_collision_override_exactly_on_its_boundary_is_no_violation():
    """Both cars standing, exactly the minimum gap between them: the rule holds with equality."""
    on = Supervisor(SupervisorConfig(collision_override=True, envelope=OFF))
    assert not on.stopping_distance_violated((2.0, 0.0, 0.0))
    assert on.stopping_distance_violated((1.999, 0.0, 0.0))


finite_or_not = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-100, 300))


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(finite_or_not, finite_or_not, finite_or_not, st.booleans(), st.booleans(),
                          st.sampled_from([None, "crc", "counter", "dlc"]), finite_or_not), min_size=1, max_size=30),
       st.booleans(), st.booleans())
def test_command_always_finite_and_bounded(seq, override, envelope):
    sup = Supervisor(SupervisorConfig(collision_override=override, envelope=SupervisorConfig().envelope if envelope
                                      else OFF))
    for gap, v, rel, fresh, lead, fault, raw in seq:
        verdict = sup.check_input(SensorReading(gap, v, rel, lead_valid=lead, fresh=fresh, fault=fault))
        obs = verdict.observation
        d = sup.decide(raw if obs is not None else None, verdict)
        assert math.isfinite(d.accel_mps2) and -8.0 <= d.accel_mps2 <= 3.0
        # below the policy's bound only by the envelope's emergency braking (or its release), or the fallback holding it
        if d.accel_mps2 < -3.0:
            assert envelope and (d.reason in ("envelope_emergency", "envelope_release")
                                 or d.state == ControllerState.FALLBACK)
        assert (d.state == ControllerState.FALLBACK) == (obs is None or not math.isfinite(raw))


@pytest.mark.parametrize("reading", [
    SensorReading(0.0, 20.0, 0.0),  # a gap of 0 m is a collision, not a sensor error
    SensorReading(30.0, 0.0, 0.0),  # standing still
    SensorReading(100.0, 20.0, 0.0),  # a gap beyond the speed's limit, within the spacing's
    SensorReading(30.0, 60.0, 0.0),  # a speed beyond the relative speed's limit, within its own
    SensorReading(250.0, 70.0, -50.0),
    SensorReading(250.0, 20.0, 50.0),
])
def test_input_limits_are_inclusive_and_each_checks_its_own_quantity(reading):
    obs, d = step(Supervisor(SupervisorConfig(envelope=OFF)), reading, 0.25)  # (the envelope would brake on some)
    assert obs is not None and d.reason is None and d.accel_mps2 == 0.25


@pytest.mark.parametrize("reading, reason", [
    (SensorReading(-1e-3, 20.0, 0.0), "negative_gap"),
    (SensorReading(30.0, -1e-3, 0.0), "negative_speed"),
    (SensorReading(250.01, 20.0, 0.0), "out_of_range"),
    (SensorReading(30.0, 70.01, 0.0), "out_of_range"),
    (SensorReading(30.0, 20.0, 50.01), "out_of_range"),
])
def test_input_just_past_a_limit_is_refused(reading, reason):
    assert step(Supervisor(), reading)[1].reason == reason


def test_a_new_supervisor_counts_from_zero_and_ramps_from_zero():
    sup = Supervisor()
    assert (sup.fallback_entries, sup.fallback_steps, sup.override_steps, sup.envelope_steps) == (0, 0, 0, 0)
    assert not sup.interventions
    # a fault in the very first period: the ramp starts from 0 m/s^2 (nothing was sent yet)
    d = step(sup, SensorReading(math.nan, 20.0, 0.0))[1]
    assert d.accel_mps2 == pytest.approx(-0.5)
    sup.reset()
    assert step(sup, SensorReading(math.nan, 20.0, 0.0))[1].accel_mps2 == pytest.approx(-0.5)


def test_recovery_counts_the_valid_frames_before_a_policy_fault():
    """Recovery needs ``recovery_frames`` valid frames in a row; a fallback for a non-finite
    command keeps the streak of valid frames it arrived on."""
    sup = Supervisor()
    assert step(sup, GOOD, math.nan)[1].reason == "policy_nonfinite"  # frame 1 of the streak
    states = [step(sup, GOOD, 0.5)[1].state for _ in range(3)]
    assert states == [ControllerState.FALLBACK, ControllerState.ACTIVE, ControllerState.ACTIVE]


def test_a_missed_deadline_counts_only_for_a_command_the_controller_gave():
    sup = Supervisor()
    d = sup.decide(0.5, sup.check_input(GOOD), deadline_missed=True)
    assert (d.reason, d.state) == ("controller_deadline", ControllerState.FALLBACK)
    # the input's own verdict stays the reason, with or without a late command
    assert sup.decide(0.5, InputVerdict(None, "stale"), deadline_missed=True).reason == "stale"
    # nothing was computed (recovering): no deadline to miss
    assert sup.decide(None, InputVerdict(None, None), deadline_missed=True).reason is None
    assert sup.interventions == {"controller_deadline": 1, "stale": 1}


@pytest.mark.parametrize("raw, sent, reason", [(3.0, 3.0, None), (-3.0, -3.0, None), (3.5, 3.0, "clamp"),
                                               (-7.0, -3.0, "clamp")])
def test_the_command_bounds_are_inclusive_and_clamp_both_ways(raw, sent, reason):
    d = step(Supervisor(SupervisorConfig(envelope=OFF)), GOOD, raw)[1]
    assert (d.accel_mps2, d.reason, d.state) == (sent, reason, ControllerState.ACTIVE)


def test_the_envelope_limits_the_command_inside_the_supervisor():
    sup = Supervisor()  # the envelope is on by default
    d = step(sup, SensorReading(8.0, 25.0, -10.0), 1.0)[1]  # closing fast on a short gap
    assert d.state == ControllerState.OVERRIDE and d.reason.startswith("envelope_") and d.accel_mps2 < -3.0
    assert sup.envelope_steps == 1 and sup.interventions == {d.reason: 1}


# -- the cruise and driver paths (runtime.safety.cruise, runtime.safety.driver) -------------------------------------------
def _cruising(set_speed_mps: float = 30.0) -> Supervisor:
    return Supervisor(cruise=CruiseConfig(set_speed_mps))


@pytest.mark.parametrize("speed_mps, reason", [(0.0, None), (35.0, None), (60.0, None), (70.0, None),
                                               (-0.001, "negative_speed"), (70.001, "out_of_range"),
                                               (math.inf, "nonfinite")])
def test_without_a_lead_only_the_own_speed_is_judged_within_inclusive_limits(speed_mps, reason):
    """No lead is a mode: the gap and relative speed are no measurement, the own speed is, within
    [0, 70 m/s] inclusive (above the 50 m/s relative-speed limit too: that limit is not the speed's)."""
    verdict = _cruising().check_input(SensorReading(math.nan, speed_mps, math.nan, lead_valid=False))
    assert verdict.reason == reason


def test_each_cruising_period_is_counted_once_in_its_mode():
    sup = _cruising()
    for gap_m in (40.0, 40.0, 40.0):
        sup.decide(0.0, sup.check_input(SensorReading(gap_m, 25.0, 0.0)))
    sup.decide(0.0, sup.check_input(SensorReading(math.nan, 25.0, math.nan, lead_valid=False)))
    assert sum(sup.cruise_modes.values()) == 4 and sup.no_lead_steps == 1


def test_the_drivers_controls_are_stamped_with_their_period_and_reach_the_cruise():
    sup = _cruising(30.0)
    for period in range(4):
        press = DriverInput(engage=True) if period == 3 else DriverInput()
        sup.decide(0.5, sup.check_input(SensorReading(40.0, 20.0, 0.0, driver=press)))
    assert sup.driver.transitions == [(3, "DISENGAGED", "ENGAGED", "engage")]
    assert sup.driver.set_speed_mps == 20.0 and sup.cruise.set_speed_mps[0] == 20.0  # engaged at the car's speed
    sup.decide(0.5, sup.check_input(SensorReading(40.0, 20.0, 0.0, driver=DriverInput(set_speed_mps=25.0))))
    assert sup.cruise.set_speed_mps[0] == 25.0


def test_engaging_at_an_unknown_speed_sets_zero():
    sup = _cruising(30.0)
    sup.check_input(SensorReading(40.0, math.nan, 0.0, driver=DriverInput(engage=True)))
    assert sup.driver.set_speed_mps == 0.0 and sup.cruise.set_speed_mps[0] == 0.0


def test_the_gap_callback_comes_once_per_change():
    sup = _cruising()
    calls: list[str] = []
    sup.on_gap = calls.append
    for gap in (None, "relaxed", "relaxed", None, "aggressive", "aggressive"):
        sup.check_input(SensorReading(40.0, 20.0, 0.0, driver=DriverInput(gap=gap)))
    assert calls == ["relaxed", "aggressive"]


@pytest.mark.parametrize("policy_mps2", [-2.0, 0.5, 1.0])
def test_gas_override_takes_away_braking_only(policy_mps2):
    """Under the gas pedal the command is the engaged one when it accelerates, 0 when it would brake."""
    def command(gas: bool) -> float:
        sup = _cruising(30.0)
        sup.check_input(SensorReading(80.0, 20.0, 0.0, driver=DriverInput(engage=True, set_speed_mps=30.0)))
        d = sup.decide(policy_mps2, sup.check_input(SensorReading(80.0, 20.0, 0.0, driver=DriverInput(gas=gas))))
        assert sup.driver.state.name == ("GAS_OVERRIDE" if gas else "ENGAGED")
        return d.accel_mps2

    engaged = command(gas=False)
    assert engaged != 0.0 and command(gas=True) == (engaged if engaged > 0.0 else 0.0)


def test_a_lost_lead_ends_the_envelopes_hold():
    sup = _cruising(30.0)
    d = sup.decide(1.0, sup.check_input(SensorReading(12.0, 20.0, -5.0)))  # closing fast: the envelope holds back
    assert d.reason is not None and d.reason.startswith("envelope") and sup._envelope.engaged[0]
    sup.decide(1.0, sup.check_input(SensorReading(math.nan, 20.0, math.nan, lead_valid=False)))
    assert not sup._envelope.engaged[0]  # a lead seen again is judged afresh
