"""Adaptive cruise control (runtime.safety.cruise): the set speed over the follower, no lead as a mode, the
ISO 15622 profile, standstill and go; the same rule in the supervisor (cf-runtime) and in rollout."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from interfaces.replay import ReplaySource
from runtime.cli import main
from runtime.contracts import RADAR_RANGE_M, Command, ControllerState, SensorReading
from runtime.controllers import make_controller
from runtime.data.events import EventDataError, no_lead_rows, validate_event, write_tidy
from runtime.loop import Loop
from runtime.safety import cruise as K
from runtime.safety.supervisor import Supervisor, SupervisorConfig
from runtime.scenarios.bundled import event_from_leader
from runtime.scenarios.maneuvers import Run, maneuver_family, maneuver_scores
from runtime.simulation import rollout


def pulling_away_out_of_range() -> np.ndarray:
    """The leader pulls away from 30 to 40 m/s at 1 m/s^2 and keeps going until far out of range."""
    t = np.arange(0, 60.01, 0.1)
    return event_from_leader(np.clip(30.0 + np.maximum(t - 10.0, 0.0), 30.0, 40.0), 40.0, 30.0)


def run_json(tmp_path, *argv: str) -> dict:
    out = tmp_path / "summary.json"
    assert main([*argv, "--json", str(out), "--no-progress", "--no-rerun"]) == 0
    return json.loads(out.read_text())


# -- the rule -------------------------------------------------------------------------------------------
def test_cruise_takes_the_lower_command_and_cruises_without_a_lead():
    v = np.array([20.0, 20.0, 20.0, 31.0])
    lead = np.array([True, True, False, False])
    follow = np.array([2.5, -1.0, -3.0, 0.0])
    a, mode = K.cruise_step(np.full(4, 50.0), v, np.zeros(4), lead, follow, np.full(4, 30.0), np.full(4, np.nan),
                            iso_profile=False)
    cruise_20 = min(K.CRUISE_GAIN_PER_S * 10.0, K.ISO_ACCEL_MAX_MPS2)
    assert a[0] == pytest.approx(cruise_20) and mode[0] == K.MODE_CRUISE
    assert a[1] == pytest.approx(-1.0) and mode[1] == K.MODE_FOLLOW
    assert a[2] == pytest.approx(cruise_20) and mode[2] == K.MODE_CRUISE  # no lead: the follower's -3 is not used
    assert a[3] == pytest.approx(-K.CRUISE_GAIN_PER_S * 1.0)  # above the set speed: slow down


def test_iso_profile_bounds_the_command_and_its_change():
    rng = np.random.default_rng(0)
    n = 2000
    v = rng.uniform(0.5, 40.0, n)
    prev = rng.uniform(-3.5, 2.0, n).astype(np.float32)
    a, _ = K.cruise_step(rng.uniform(5, 200, n), v, rng.uniform(-10, 10, n), rng.random(n) < 0.7,
                         rng.uniform(-3, 3, n), rng.uniform(0, 40, n), prev)
    assert a.max() <= K.ISO_ACCEL_MAX_MPS2 and a.min() >= -K.ISO_DECEL_MAX_MPS2
    moving = v > K.STANDSTILL_MPS
    assert (np.abs(a - prev)[moving] <= K.iso_jerk_limit_mps3(v)[moving] * 0.1 + 1e-6).all()
    assert K.iso_jerk_limit_mps3(30.0) == pytest.approx(2.5) and K.iso_jerk_limit_mps3(2.0) == pytest.approx(5.0)


def test_set_speed_is_checked():
    with pytest.raises(ValueError, match="set_speed_mps"):
        K.CruiseConfig(-1.0)
    with pytest.raises(ValueError):
        K.CruiseConfig(math.inf)


# -- no lead: a mode -------------------------------------------------------------------------------------
def test_without_set_speed_no_lead_is_still_a_fault_and_with_it_a_mode():
    reading = SensorReading(RADAR_RANGE_M, 25.0, 0.0, lead_valid=False)
    paper = Supervisor()
    d = paper.decide(0.5, paper.check_input(reading))
    assert d.state == ControllerState.FALLBACK and d.reason == "no_lead"
    acc = Supervisor(cruise=K.CruiseConfig(30.0))
    verdict = acc.check_input(SensorReading(math.nan, 25.0, math.nan, lead_valid=False))  # CAN: no measurement
    assert verdict.reason is None and not verdict.lead_valid and verdict.observation == (RADAR_RANGE_M, 25.0, 0.0)
    d = acc.decide(-3.0, verdict)
    assert d.state == ControllerState.ACTIVE and d.reason is None
    assert d.accel_mps2 == pytest.approx(K.ISO_ACCEL_MAX_MPS2)  # cruising up to 30 m/s, the follower's -3 unused
    assert acc.cruise_summary()["no_lead_steps"] == 1


def test_replay_reports_no_lead_beyond_the_radar_range_and_in_marked_rows():
    src = ReplaySource(event_from_leader(np.full(20, 20.0), RADAR_RANGE_M - 1.0, 20.0))
    assert src.read().lead_valid
    src = ReplaySource(event_from_leader(np.full(20, 20.0), RADAR_RANGE_M + 1.0, 20.0))
    assert not src.read().lead_valid
    m, _ = Run(20.0, None, 15.0, 20.0).hold(1.0, lead=False).new_lead(60.0, 15.0, 2.0).event()
    assert no_lead_rows(m)[:11].all() and not no_lead_rows(m)[12:].any()
    src = ReplaySource(validate_event(m, "test", 0))
    seen = []
    while not src.finished:
        r = src.read()
        seen.append((r.lead_valid, r.spacing_m))
        src.send(Command(0.0))
    assert not any(ok for ok, _ in seen[:12]) and all(ok for ok, _ in seen[12:])
    assert seen[12][1] == pytest.approx(60.0)  # the new lead is first seen at the file's gap


def test_a_single_nan_is_still_a_broken_row():
    m = event_from_leader(np.full(20, 20.0), 30.0, 20.0)
    m[5, 0] = np.nan
    with pytest.raises(EventDataError, match="non-finite value at step 5"):
        validate_event(m, "test", 0)
    m[5, 2] = np.nan  # with the relative speed too: a row without a lead
    validate_event(m, "test", 0)


def test_lead_pulling_out_of_range_cruises_at_the_set_speed(tmp_path):
    events = write_tidy([pulling_away_out_of_range()], tmp_path / "away.csv")
    s = run_json(tmp_path, "--source", "replay", "--events", str(events), "--set-speed", "30")
    assert s["collisions"] == 0 and s["fallback_steps"] == 0
    assert s["speed_min_mps"] >= 29.5 and s["speed_max_mps"] <= 30.0 + 1e-4
    assert s["cruise"]["no_lead_steps"] > 100  # the lead did leave the radar
    paper = run_json(tmp_path, "--source", "replay", "--events", str(events))
    assert paper["cruise"] is None and paper["speed_max_mps"] > 35.0  # the paper's follower follows it up


def test_lead_leaving_the_radar_over_can_cruises_too(tmp_path):
    """The vehicle simulator's radar sends LEAD_VALID = 0 beyond 250 m: the same cruise, no fallback."""
    events = write_tidy([pulling_away_out_of_range()], tmp_path / "away.csv")
    s = run_json(tmp_path, "--source", "vcan0", "--can-interface", "virtual", "--with-vehicle-sim", "--fast",
                 "--events", str(events), "--set-speed", "30")
    assert s["collisions"] == 0 and s["fallback_steps"] == 0 and s["speed_min_mps"] >= 29.5
    assert s["cruise"]["no_lead_steps"] > 100


def test_set_speed_errors_are_one_line(tmp_path, capsys):
    assert main(["--source", "replay", "--set-speed", "-3", "--no-rerun", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--set-speed" in err[0]


# -- one rule for the loop and for rollout ----------------------------------------------------------------
@pytest.mark.parametrize("family", ["cut_out", "stop_and_go"])
def test_loop_and_rollout_give_the_same_commands(family):
    fam = maneuver_family(family)
    run = 1
    event = fam.events[run]
    cruise = K.CruiseConfig(float(fam.set_speeds[run][0]))
    ctl = make_controller("ddpg")
    loop = Loop(ctl, Supervisor(cruise=cruise), keep_commands=True)
    loop.run(ReplaySource(event))
    traj = rollout(make_controller("ddpg"), [event], cruise=cruise, envelope=SupervisorConfig().envelope)
    assert np.array_equal(np.float32(loop.commands), np.float32(traj.command_steps))


# -- standstill and go ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("controller", ["ddpg", "ddpg-relaxed", "ddpg-standard", "ddpg-aggressive", "acc", "idm",
                                        "mpc"])
def test_standstill_holds_and_starts_with_the_leader(controller):
    from runtime.controllers.onnx_policy import personality_model_path
    from train.scenarios.run import SUITE_PLANT

    ctl = make_controller("ddpg", model_path=str(personality_model_path(controller[5:]))) \
        if controller.startswith("ddpg-") else make_controller(controller)
    fam = maneuver_family("stop_and_go")
    traj = rollout(ctl, fam.events, cruise=fam.cruise, set_speeds=fam.set_speeds, plant=SUITE_PLANT,
                   envelope=SupervisorConfig().envelope)
    s = maneuver_scores(traj)
    assert not traj.collided.any()
    assert s["standstill_speed_max_mps"] is not None and s["standstill_speed_max_mps"] <= 0.05
    assert s["start_delay_s"] is not None and s["start_delay_s"] <= 0.5


# -- the maneuver suite in cf-scenarios -------------------------------------------------------------------------
def test_cf_scenarios_scores_the_maneuvers(tmp_path, capsys):
    from train.scenarios import cli as scenario_suite

    out = tmp_path / "suite"
    assert scenario_suite.main(["--out", str(out), "--families", "set_speed,cut_out", "--controllers",
                                "acc,ddpg-relaxed", "--no-progress", "--no-figure"]) == 0
    table = json.loads((out / "table.json").read_text())
    for family in ("set_speed", "cut_out"):
        for name in ("acc", "ddpg-relaxed"):
            on, off = (table["families"][family]["controllers"][name][s] for s in ("on", "off"))
            for key in ("speed_min_mps", "speed_max_mps", "standstill_speed_max_mps", "start_delay_s",
                        "iso15622_ok"):
                assert key in on
            assert on["collisions_of_safe_starts"] == 0 and on["iso15622_ok"]
    set_speed = table["families"]["set_speed"]["controllers"]["acc"]["on"]
    assert set_speed["speed_min_mps"] == pytest.approx(15.0, abs=0.05)  # 20 -> 15 m/s
    assert set_speed["speed_max_mps"] == pytest.approx(35.0, abs=0.05)  # 30 -> 35 m/s
    assert set_speed["runs_needing_envelope"] == 0 and set_speed["iso15622_runs_judged"] == 4
    cut_out = table["families"]["cut_out"]["controllers"]["acc"]
    assert cut_out["on"]["runs_with_emergency"] == 2  # the revealed stopped cars: the envelope's, as AEB
    assert cut_out["off"]["collisions"] == 2  # within ISO's limits alone they cannot be met
    md = (out / "table.md").read_text()
    assert "## Adaptive cruise control maneuvers" in md and "| cut_out | acc | 4 | 0 |" in md
    manifest = json.loads((out / "scenarios.json").read_text())
    assert manifest["cut_out"]["replay"].endswith("--set-speed 35") and manifest["cut_out"]["eval"] is None
