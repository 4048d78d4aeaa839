"""The platoon instrument (runtime.platoon, cf-platoon): the simulator agrees with the one-car
simulator, its measures agree with the linear constant-time-gap law's known frequency response,
and the string-stability bound 2 (delay + lag) comes out of it on both sides."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.controllers.acc import AccController, AccParams
from runtime.controllers.idm import IdmController
from runtime.plant import PlantConfig
from runtime.platoon import disturbances as D
from runtime.platoon import experiments as X
from runtime.platoon import measures as M
from runtime.platoon.simulator import envelope_for_plant, equilibrium_gap_m, simulate_platoon
from runtime.safety.envelope import EnvelopeConfig
from runtime.simulation import rollout
from train.platoon import cli as platoon_cli

DELAY_S, LAG_S, DT_S = 0.2, 0.3, 0.1
PLANT = PlantConfig(actuator_delay_s=DELAY_S, actuator_lag_s=LAG_S)
OFF = EnvelopeConfig(enabled=False)
FEW_FREQUENCIES = (0.1, 0.3, 0.6, 1.0, 1.5, 2.1)


def ctg(time_gap_s: float, kp: float = 0.5, kd: float = 1.0) -> AccController:
    """The shipped ACC law with chosen gains: the linear constant-time-gap controller."""
    return AccController(AccParams(time_gap_s=time_gap_s, standstill_gap_m=2.0, gap_gain_per_s2=kp,
                                   speed_gain_per_s=kd))


def test_one_follower_is_the_one_car_simulator():
    """A platoon of one behind a replayed leader moves exactly as runtime.simulation.rollout's car
    (same plant with delay, lag and sensor delay, same envelope)."""
    plant = PlantConfig(actuator_delay_s=0.25, actuator_lag_s=0.3, sensor_delay_s=0.1)
    envelope = envelope_for_plant(EnvelopeConfig(), plant)
    leader = D.dip_profile(20.0, 4.0, 2.0, hold_s=1.0, warmup_s=2.0, tail_s=5.0)
    gap0 = 30.0
    # the simulator takes the follower's first state (and its first acceleration, here 0) from the event
    event = np.column_stack([np.full_like(leader, gap0), np.full_like(leader, leader[0]), leader - leader[0], leader])
    controller = IdmController()
    one = rollout(controller, [event], envelope=envelope, plant=plant)
    run = simulate_platoon(controller, leader, 1, np.array([gap0]), plant, envelope)
    np.testing.assert_allclose(run.speed_mps[0, 1], one.follower_speed_mps[0], atol=1e-12)
    np.testing.assert_allclose(run.gap_m[0, 0], one.spacing_m[0], atol=1e-12)


def test_platoons_in_one_batch_are_independent():
    leaders = np.stack([D.dip_profile(v, 2.7, warmup_s=5.0, tail_s=10.0) for v in (25.0, 15.0)])
    c = ctg(1.5)
    gaps = equilibrium_gap_m(c, leaders[:, 0])
    both = simulate_platoon(c, leaders, 3, gaps, PLANT, envelope_for_plant(EnvelopeConfig(), PLANT))
    for b in range(2):
        alone = simulate_platoon(c, leaders[b], 3, gaps[b: b + 1], PLANT, envelope_for_plant(EnvelopeConfig(), PLANT))
        np.testing.assert_array_equal(both.speed_mps[b], alone.speed_mps[0])


def test_equilibrium_gap_of_the_ctg_law_is_s0_plus_h_v():
    gaps = equilibrium_gap_m(ctg(1.3), np.array([5.0, 20.0, 35.0]))
    np.testing.assert_allclose(gaps, 2.0 + 1.3 * np.array([5.0, 20.0, 35.0]), atol=1e-3)


def test_idm_has_no_equilibrium_above_its_desired_speed():
    gaps = equilibrium_gap_m(IdmController(), np.array([20.0, 35.0]))
    assert np.isfinite(gaps[0]) and np.isnan(gaps[1])


@pytest.mark.parametrize("time_gap_s", [0.5, 1.5, 2.5])
def test_measured_gain_is_the_ctg_laws_frequency_response(time_gap_s):
    """The stepped-sine gain of every follower equals the exact sampled |Gamma| of the law, and the
    continuous-time textbook formula to within a few percent."""
    sweep = X.sweep(ctg(time_gap_s), 3, PLANT, None, (25.0,), FEW_FREQUENCIES)
    measured = sweep.extra["gains"][0]  # (F, N)
    exact = M.ctg_gain_sampled(np.array(FEW_FREQUENCIES), 0.5, 1.0, time_gap_s, DELAY_S, LAG_S, DT_S)
    np.testing.assert_allclose(measured, np.repeat(exact[:, None], 3, axis=1), rtol=2e-3)
    continuous = M.ctg_gain(np.array(FEW_FREQUENCIES[:4]), 0.5, 1.0, time_gap_s, DELAY_S, LAG_S)
    np.testing.assert_allclose(measured[:4, 0], continuous, rtol=0.05)


def test_the_bound_two_delay_plus_lag_below_no_gains_are_string_stable():
    """Xiao, Darbha, Gao (2008): below h = 2 (delay + lag) no gains make the law string stable."""
    bound = M.ctg_min_time_gap_s(DELAY_S, LAG_S)
    assert bound == pytest.approx(1.0)
    omegas = np.geomspace(0.01, 10.0, 300)
    peaks = [M.ctg_gain(omegas, kp, kd, 0.8 * bound, DELAY_S, LAG_S).max()
             for kp in np.geomspace(0.01, 3.0, 25) for kd in np.geomspace(0.01, 5.0, 25)]
    assert min(peaks) > 1.0
    assert M.ctg_gain(omegas, 0.5, 1.0, 1.5 * bound, DELAY_S, LAG_S).max() <= 1.0


def test_linearised_prediction_is_the_ctg_laws_own():
    """The slopes of the constant-time-gap law are its gains, and the predicted peak its exact sampled |Gamma|."""
    out = X.sweep(ctg(1.3, kp=0.5, kd=0.8), 2, PLANT, None, (10.0, 25.0), FEW_FREQUENCIES).summary["linearised"]
    for v in ("10", "25"):
        np.testing.assert_allclose(out["slopes"][v], [0.5, -0.65, 0.8], atol=1e-3)
    expected = M.ctg_gain_sampled(X.LINEARISED_FREQUENCIES_RADPS, 0.5, 0.8, 1.3, DELAY_S, LAG_S, DT_S).max()
    assert out["peak_gain"] == pytest.approx(expected, abs=2e-3) and len(out["peak_gain_per_equilibrium"]) == 2
    odd = X.linearised(ctg(1.3), (10.0,), np.array([15.0]), PlantConfig(actuator_delay_s=0.15, actuator_lag_s=0.3))
    assert odd["peak_gain"] is None


def test_instrument_finds_the_ctg_law_stable_above_the_bound_and_unstable_below():
    bound = M.ctg_min_time_gap_s(DELAY_S, LAG_S)
    below = X.sweep(ctg(0.5 * bound), 3, PLANT, None, (25.0,), FEW_FREQUENCIES).summary
    above = X.sweep(ctg(1.5 * bound), 3, PLANT, None, (25.0,), FEW_FREQUENCIES).summary
    assert below["max_vehicle_gain"] > 1.1
    assert above["max_vehicle_gain"] < 1.0
    dip_below = X.dip(ctg(0.5 * bound), 6, PLANT, None).summary
    dip_above = X.dip(ctg(1.5 * bound), 6, PLANT, None).summary
    assert dip_below["dip_ratio_tail_over_head"] > 1.0 > dip_above["dip_ratio_tail_over_head"]
    assert dip_below["l2_ratio_head_to_tail"] > 1.0 > dip_above["l2_ratio_head_to_tail"]
    assert dip_below["collisions"] == dip_above["collisions"] == 0


def test_dip_measures():
    speeds = np.array([[25.0, 25.0, 23.0, 25.0], [25.0, 25.0, 22.0, 25.0], [25.0, 25.0, 21.0, 26.0]])
    dips = M.dips_mps(speeds, 1)
    np.testing.assert_allclose(dips, [2.0, 3.0, 4.0])
    tail_over_head, growth = M.ratios(dips)
    assert tail_over_head == pytest.approx(2.0) and growth == pytest.approx(1.5)
    np.testing.assert_allclose(M.l2_norms(speeds, 1, 0.1), np.sqrt(np.array([4.0, 9.0, 17.0]) * 0.1))


def test_dip_profile_is_six_mph_and_back():
    v = D.dip_profile()
    assert v[0] == v[-1] == D.GUNTER_SPEED_MPS
    assert D.GUNTER_SPEED_MPS - v.min() == pytest.approx(2.68, abs=0.01)
    assert np.abs(np.diff(v)).max() <= D.DIP_ACCEL_MPS2 * DT_S + 1e-12


def test_sensor_noise_differs_between_followers():
    noisy = PlantConfig(gap_noise_m=0.5, relative_speed_noise_mps=0.2, noise_seed=3)
    leader = np.full(200, 20.0)
    run = simulate_platoon(ctg(1.5), leader, 3, np.array([32.0]), noisy, OFF)
    accels = run.accel_command_mps2[0]
    assert not np.allclose(accels[0], accels[1]) and not np.allclose(accels[1], accels[2])
    again = simulate_platoon(ctg(1.5), leader, 3, np.array([32.0]), noisy, OFF)
    np.testing.assert_array_equal(again.accel_command_mps2, run.accel_command_mps2)


def test_cli_writes_the_certificate_keys(tmp_path, capsys):
    out = tmp_path / "p.json"
    rc = platoon_cli.main(["--controller", "acc", "--vehicles", "3", "--equilibria", "25", "--json", str(out),
                           "--markdown", str(tmp_path / "p.md"), "--figures", str(tmp_path / "fig")])
    assert rc == 0
    d = json.loads(out.read_text())
    for key in ("collisions", "dip_ratio_tail_over_head", "l2_ratio_head_to_tail", "max_vehicle_gain", "dips_mps"):
        assert key in d
    assert len(d["dips_mps"]) == 4 and d["collisions"] == 0
    assert d["plant"]["actuator_delay_s"] == DELAY_S and d["plant"]["actuator_lag_s"] == LAG_S
    assert d["envelope"]["actuator_delay_s"] == pytest.approx(DELAY_S + LAG_S)
    assert (tmp_path / "fig" / "space_time.png").read_bytes()[:4] == b"\x89PNG"
    assert (tmp_path / "fig" / "gain.png").read_bytes()[:4] == b"\x89PNG"
    assert "| acc |" in (tmp_path / "p.md").read_text()


def test_cli_reads_acc_parameters_and_the_closing_brake_stays_out_of_the_dip(tmp_path):
    """--params gives the ACC its gains; a closing-speed brake from 1.2 m/s is never reached by the 6 mph dip
    (the same dips bit for bit), while one from 0 m/s brakes in it and changes them."""
    law = {"time_gap_s": 1.25, "standstill_gap_m": 0.0, "gap_gain_per_s2": 0.1, "speed_gain_per_s": 1.05}
    dips = {}
    for name, extra in (("linear", {}), ("brake", {"closing_brake_gain_per_s": 3.0}),
                        ("early", {"closing_brake_gain_per_s": 3.0, "closing_brake_free_mps": 0.0})):
        params, out = tmp_path / f"{name}.json", tmp_path / f"{name}-out.json"
        params.write_text(json.dumps(law | extra))
        assert platoon_cli.main(["--controller", "acc", "--params", str(params), "--vehicles", "3",
                                 "--disturbances", "dip", "--json", str(out)]) == 0
        dips[name] = json.loads(out.read_text())["dips_mps"]
    assert dips["brake"] == dips["linear"] and dips["early"] != dips["linear"]
    assert platoon_cli.main(["--controller", "idm", "--params", str(tmp_path / "linear.json")]) == 2  # ACC fields


@pytest.mark.parametrize("argv, message", [
    (["--vehicles", "101"], "--vehicles"),
    (["--controller", "acc", "--personality", "aggressive"], "--personality"),
    (["--disturbances", "dip,wave"], "--disturbances"),
    (["--equilibria", "5,x"], "--equilibria"),
    (["--controller", "nope"], "--controller"),
    (["--params", "acc.json"], "--params: only with --controller acc, idm, mpc"),
    (["--controller", "acc", "--params", "no-such.json"], "--params: no-such.json: no such file"),
    (["--actuator-lag-s", "-1"], "--actuator-lag-s"),
])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert platoon_cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cf-platoon: error:") and message in err and "\n" not in err


def test_replayed_leaders_of_different_lengths():
    """Recorded leaders (here two of different lengths) each lead a platoon; the stable law damps
    their speed fluctuations, the unstable one amplifies them."""
    t = np.arange(0, 60.0, 0.1)
    leaders = [15.0 + 1.5 * np.sin(0.3 * t), 20.0 + 1.0 * np.sin(0.2 * t[:400])]
    stable = X.replay(ctg(1.5), 5, PLANT, None, leaders).summary
    unstable = X.replay(ctg(0.5), 5, PLANT, None, leaders).summary
    assert stable["events"] == unstable["events"] == 2
    assert stable["l2_ratio_head_to_tail_max"] < 1.0 < unstable["l2_ratio_head_to_tail_median"]
    assert stable["collisions"] == 0
