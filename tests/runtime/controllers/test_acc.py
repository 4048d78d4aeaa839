"""The constant-time-gap linear ACC: the control law, its bounds, convergence, its parameter files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime import constants as C
from runtime.controllers import make_controller
from runtime.controllers.acc import (
    ACC_TUNED_FILE,
    AccController,
    AccParams,
    load_acc_params,
    make_acc,
)
from runtime.simulation import rollout


def test_law_matches_hand_computation_and_bounds():
    p = AccParams(time_gap_s=1.5, standstill_gap_m=3.0, gap_gain_per_s2=0.2, speed_gain_per_s=0.5)
    ctrl = AccController(p)
    obs = np.array([[30.0, 10.0, -1.0], [10.0, 20.0, -5.0], [200.0, 5.0, 3.0], [np.nan, 1.0, 0.0]], np.float32)
    a = ctrl.act(obs)
    # 0.2 * (30 - 3 - 15) + 0.5 * (-1) = 1.9; the others saturate at the paper's bounds
    np.testing.assert_allclose(a, [1.9, C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2, 0.0], atol=1e-6)
    for row, expected in zip(obs, a):
        assert ctrl.act_one(*row) == pytest.approx(expected, abs=1e-6)


def test_closing_brake_acts_only_beyond_its_free_closing_speed():
    """k_brake min(dV + v_free, 0) on top of the linear law: silent while the follower closes in at most v_free,
    then k_brake m/s^2 more per m/s of closing speed; batch and one-state paths agree."""
    base = AccParams(time_gap_s=1.25, standstill_gap_m=0.0, gap_gain_per_s2=0.1, speed_gain_per_s=1.0)
    braked = AccParams.from_dict(base.to_dict() | {"closing_brake_gain_per_s": 2.0, "closing_brake_free_mps": 1.2})
    rel = np.array([1.0, 0.0, -1.0, -1.2, -1.7, -2.2])
    obs = np.stack([np.full_like(rel, 40.0), np.full_like(rel, 20.0), rel], 1)  # 1.5 m/s^2 + dV: unclipped
    extra = AccController(braked).act(obs) - AccController(base).act(obs)
    np.testing.assert_allclose(extra, [0.0, 0.0, 0.0, 0.0, -1.0, -2.0], atol=1e-12)
    for row, expected in zip(obs, AccController(braked).act(obs)):
        assert AccController(braked).act_one(*row) == pytest.approx(expected, abs=1e-12)
    assert AccParams().closing_brake_gain_per_s == 0.0  # off unless asked for


@pytest.mark.parametrize("params", [AccParams(), AccParams(time_gap_s=2.0, standstill_gap_m=4.0,
                                                           gap_gain_per_s2=0.5, speed_gain_per_s=1.0)])
def test_converges_to_the_desired_time_gap_behind_a_constant_speed_leader(params, event_from_leader):
    leader = 15.0
    event = event_from_leader(np.full(int(120.0 / C.DT_S) + 1, leader), follower_mps=11.0, spacing_m=45.0)
    traj = rollout(AccController(params), [event])
    assert not traj.collided[0]
    n = traj.lengths[0]
    gap_m = traj.spacing_m[0, n - 1]
    speed = traj.follower_speed_mps[0, n - 1]
    assert speed == pytest.approx(leader, abs=0.05)
    assert gap_m == pytest.approx(params.standstill_gap_m + params.time_gap_s * leader, abs=0.2)
    # and it got there from far away: the start was 45 m, not the target
    assert abs(traj.spacing_m[0, 0] - gap_m) > 5


def test_params_validate_and_round_trip(tmp_path):
    with pytest.raises(ValueError, match="time_gap_s"):
        AccParams(time_gap_s=-1.0)
    with pytest.raises(ValueError, match="unknown"):
        AccParams.from_dict({"gain": 1.0})
    p = AccParams(time_gap_s=1.3, standstill_gap_m=2.5, gap_gain_per_s2=0.3, speed_gain_per_s=0.8)
    path = tmp_path / "acc.json"
    path.write_text(json.dumps({"params": p.to_dict()}))
    assert load_acc_params(path) == p
    assert make_controller("acc", model_path=str(path)).params == p
    assert make_acc(str(path), time_gap_s=2.0).params.time_gap_s == 2.0
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="bad.json"):
        load_acc_params(bad)


def test_shipped_tuned_params_are_used_by_the_registry():
    assert ACC_TUNED_FILE.is_file(), "runtime/assets/acc_tuned.json is written by train/calibration/baselines.py"
    shipped = load_acc_params()
    assert make_controller("acc").params == shipped
    assert shipped != AccParams()  # tuned, not the textbook gains
