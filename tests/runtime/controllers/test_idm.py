"""IDM (Treiber et al. 2000) behaviour and the controller registry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.controllers import available_controllers, make_controller
from runtime.controllers.idm import (
    IdmController,
    IdmParams,
    equilibrium_gap_m,
    idm_accel_mps2,
)
from runtime.simulation import rollout


def test_free_road_accelerates_toward_desired_speed_and_stops_there():
    idm = IdmController()
    v0 = idm.params.desired_speed_mps
    far = 1e6
    assert idm.act_one(far, 0.0, 0.0) == pytest.approx(idm.params.max_accel_mps2, rel=1e-6)
    below, at, above = (idm.act_one(far, v, 0.0) for v in (0.5 * v0, v0, 1.1 * v0))
    assert 0 < below < idm.params.max_accel_mps2
    assert at == pytest.approx(0.0, abs=1e-6)
    assert above < 0
    # driven on a free road, the speed converges to v0 (simple Euler integration)
    v = 0.0
    for _ in range(3000):
        v += 0.1 * idm.act_one(far, v, 0.0)
    assert v == pytest.approx(v0, abs=0.1)


def test_approaching_a_stopped_car_brakes_hard_and_output_is_bounded():
    idm = IdmController()
    # 20 m/s toward a standing car 30 m ahead: relative speed (leader - follower) = -20
    assert idm.act_one(30.0, 20.0, -20.0) == -3.0
    assert idm.act_one(0.0, 10.0, -10.0) == -3.0  # touching: strongest braking, no division by zero
    assert idm.act_one(-5.0, 10.0, -10.0) == -3.0
    obs = np.random.default_rng(0).uniform([-10, 0, -40], [300, 60, 40], size=(10_000, 3)).astype(np.float32)
    a = idm.act(obs)
    assert a.shape == (10_000,) and a.dtype == np.float32
    assert a.min() >= -3.0 and a.max() <= 3.0 and np.isfinite(a).all()
    # closer or faster approach never brakes less
    assert idm.act_one(20.0, 15.0, -5.0) < idm.act_one(40.0, 15.0, -5.0)
    assert idm.act_one(40.0, 15.0, -8.0) < idm.act_one(40.0, 15.0, -2.0)


def test_equilibrium_gap_at_equal_speed():
    p = IdmParams()
    for v in (5.0, 15.0, 25.0):
        s_star = p.min_gap_m + v * p.time_headway_s
        # at the desired gap s0 + vT the interaction term is exactly 1, so only the free-road term is left
        assert idm_accel_mps2(s_star, v, 0.0, p) == pytest.approx(-p.max_accel_mps2 * (v / p.desired_speed_mps) ** 4)
        # and the true equilibrium gap s_e = (s0 + vT) / sqrt(1 - (v/v0)^delta) gives zero acceleration
        assert idm_accel_mps2(equilibrium_gap_m(v, p), v, 0.0, p) == pytest.approx(0.0, abs=1e-9)
        assert IdmController(p).act_one(float(equilibrium_gap_m(v, p)), v, 0.0) == pytest.approx(0.0, abs=1e-9)
    # at low speed the equilibrium is s0 + vT to within 1%
    assert equilibrium_gap_m(5.0, p) == pytest.approx(p.min_gap_m + 5.0 * p.time_headway_s, rel=0.01)


def test_batch_and_one_state_agree():
    idm = IdmController()
    obs = np.random.default_rng(1).uniform([0, 0, -20], [200, 40, 20], size=(500, 3)).astype(np.float32)
    batch = idm.act(obs)
    one = np.array([idm.act_one(*map(float, row)) for row in obs])
    np.testing.assert_allclose(batch, one, atol=1e-6)
    assert idm.act(np.array([[np.nan, 10.0, 0.0]], np.float32))[0] == 0.0
    assert idm.act_one(float("nan"), 10.0, 0.0) == 0.0


def test_follows_a_braking_leader_without_collision():
    # leader at 15 m/s brakes to a stop and waits; follower starts at the equilibrium gap
    t = np.arange(0, 40, 0.1)
    leader_v = np.clip(15.0 - 3.0 * np.maximum(t - 5.0, 0.0), 0.0, None)
    gap0 = float(equilibrium_gap_m(15.0))
    follower_v = np.full_like(t, 15.0)
    spacing = gap0 + np.concatenate([[0.0], np.cumsum((leader_v - follower_v)[:-1] * 0.1)])
    event = np.stack([spacing, follower_v, leader_v - follower_v, leader_v], axis=1)
    traj = rollout(IdmController(), [event])
    assert not traj.collided.any()
    assert traj.spacing_m[0, -1] == pytest.approx(IdmParams().min_gap_m, abs=1.0)  # stops about s0 behind
    assert traj.follower_speed_mps[0, -1] == pytest.approx(0.0, abs=0.05)


def test_params_from_json_and_validation(tmp_path):
    path = tmp_path / "idm.json"
    path.write_text(json.dumps({"params": {"time_headway_s": 1.2, "min_gap_m": 3.0}, "rmse_m": 4.2}))
    p = IdmParams.from_json(path)
    assert p.time_headway_s == 1.2 and p.min_gap_m == 3.0 and p.accel_exponent == 4.0
    flat = tmp_path / "flat.json"
    flat.write_text(json.dumps(p.to_dict()))
    assert IdmParams.from_json(flat) == p
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"headway": 1.0}))
    with pytest.raises(ValueError, match="bad.json.*unknown IDM parameter"):
        IdmParams.from_json(bad)
    with pytest.raises(ValueError, match="time_headway_s"):
        IdmParams(time_headway_s=-1.0)
    with pytest.raises(ValueError, match="missing.json"):
        IdmParams.from_json(tmp_path / "missing.json")


def test_registry():
    # this project's own controllers, found through its cf.controllers entry points
    assert {"ddpg", "idm", "idm-calibrated", "acc", "mpc"} <= set(available_controllers())
    idm = make_controller("idm", time_headway_s=1.0)
    assert isinstance(idm, IdmController) and idm.params.time_headway_s == 1.0
    with pytest.raises(ValueError, match="unknown controller 'nope'.*idm"):
        make_controller("nope")

