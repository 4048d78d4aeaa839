"""The linear MPC ACC: the condensed QP against closed forms and scipy, bounds, gap tracking."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import optimize

from runtime import constants as C
from runtime.controllers import make_controller
from runtime.controllers.mpc import (
    MpcController,
    MpcParams,
    condensed_qp,
    qp_linear_term,
    unconstrained_plan,
)
from runtime.simulation import rollout

SMALL = MpcParams(horizon_steps=6)


def test_prediction_matrices_reproduce_the_kinematic_update():
    """e = e_free - E u must equal the gap error of stepping the paper's kinematics with u."""
    p = MpcParams(horizon_steps=8, time_gap_s=1.4, standstill_gap_m=3.0)
    qp = condensed_qp(p)
    rng = np.random.default_rng(0)
    u = rng.uniform(-3, 3, p.horizon_steps)
    s, v, vl = 25.0, 12.0, 10.0
    gaps = []
    for a in u:
        v_next = v + a * C.DT_S  # the leader is held at constant speed in the prediction
        s = s + 0.5 * ((vl - v) + (vl - v_next)) * C.DT_S
        v = v_next
        gaps.append(s - p.standstill_gap_m - p.time_gap_s * v)
    k = np.arange(1, p.horizon_steps + 1)
    e_free = 25.0 + k * C.DT_S * (vl - 12.0) - p.standstill_gap_m - p.time_gap_s * 12.0
    np.testing.assert_allclose(e_free - qp.gap_map @ u, gaps, atol=1e-9)
    np.testing.assert_allclose((vl - 12.0) - qp.rel_map @ u, vl - (12.0 + C.DT_S * np.cumsum(u)), atol=1e-9)


def test_osqp_matches_the_unconstrained_closed_form_when_no_bound_is_active():
    loose = MpcParams(horizon_steps=10, jerk_max_mps3=1e6, accel_min_mps2=-1e3, accel_max_mps2=1e3)
    obs = np.array([[30.0, 10.0, -1.0], [20.0, 15.0, 2.0], [50.0, 5.0, 0.5], [8.0, 9.0, -0.3]], np.float32)
    ctrl = MpcController(loose, eps=1e-9)
    a = ctrl.act(obs)
    expected = unconstrained_plan(loose, obs, np.zeros(len(obs)))
    np.testing.assert_allclose(a, expected[:, 0], atol=1e-6)
    np.testing.assert_allclose(ctrl._x.reshape(len(obs), -1), expected, atol=1e-6)


def test_osqp_matches_scipy_when_bounds_are_active():
    p = MpcParams(horizon_steps=6, jerk_max_mps3=4.0)
    qp = condensed_qp(p)
    obs = np.array([[6.0, 20.0, -6.0], [80.0, 10.0, 3.0]], np.float32)  # hard braking; strong acceleration
    accel_prev = np.array([0.5, -0.5])
    ctrl = MpcController(p, eps=1e-8)
    ctrl.act(obs)  # first step: defines the previous acceleration
    ctrl._accel_prev = accel_prev.copy()  # a known previous acceleration for the comparison
    ctrl._speed_prev = np.full(2, 100.0)
    a = ctrl.act(obs)
    q = qp_linear_term(qp, p, obs, accel_prev)
    step = p.jerk_max_mps3 * C.DT_S
    for i in range(len(obs)):
        lo = np.full(p.horizon_steps, -step)
        hi = np.full(p.horizon_steps, step)
        lo[0], hi[0] = accel_prev[i] - step, accel_prev[i] + step
        res = optimize.minimize(lambda u, qi=q[i]: 0.5 * u @ qp.hessian @ u + qi @ u, np.zeros(p.horizon_steps),
                                jac=lambda u, qi=q[i]: qp.hessian @ u + qi, method="trust-constr",
                                bounds=[(C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)] * p.horizon_steps,
                                constraints=[optimize.LinearConstraint(qp.diff, lo, hi)],
                                options={"gtol": 1e-10, "xtol": 1e-12, "maxiter": 5000})
        assert a[i] == pytest.approx(res.x[0], abs=1e-3)
        # the jerk bound is what binds here, not the cost
        assert abs(a[i] - accel_prev[i]) == pytest.approx(step, abs=1e-4)


def test_closed_loop_respects_accel_and_jerk_bounds_and_tracks_the_gap(event_from_leader):
    p = MpcParams(horizon_steps=8, jerk_max_mps3=5.0)
    t = np.arange(0, 60.0, C.DT_S)
    # cruise at 20 m/s, brake hard to 5 m/s, then hold: the controller must brake within its bounds
    leader = np.clip(20.0 - 4.0 * np.clip(t - 10.0, 0.0, None), 5.0, 20.0)
    event = event_from_leader(leader, follower_mps=20.0, spacing_m=30.0)
    ctrl = MpcController(p)
    traj = rollout(ctrl, [event])
    assert not traj.collided[0]
    cmd = traj.accel_command_mps2[0, : traj.lengths[0] - 1]
    assert cmd.min() >= C.ACCEL_MIN_MPS2 - 1e-9 and cmd.max() <= C.ACCEL_MAX_MPS2 + 1e-9
    jerk = np.diff(cmd) / C.DT_S
    assert np.abs(jerk).max() <= p.jerk_max_mps3 + 1e-6
    assert cmd.min() < -2.0  # it really braked
    n = traj.lengths[0]
    assert traj.follower_speed_mps[0, n - 1] == pytest.approx(5.0, abs=0.05)
    assert traj.spacing_m[0, n - 1] == pytest.approx(p.standstill_gap_m + p.time_gap_s * 5.0, abs=0.3)
    assert len(ctrl.solve_times_s) == n - 1 and ctrl.not_solved == 0


def test_a_batch_is_the_same_as_each_event_alone(event_from_leader):
    rng = np.random.default_rng(1)
    events = []
    for i in range(3):
        leader = np.clip(12 + np.cumsum(rng.normal(0, 0.1, 150)), 0, None)
        events.append(event_from_leader(leader, follower_mps=10.0 + i, spacing_m=15.0 + 5 * i))
    batch = rollout(MpcController(SMALL, eps=1e-7), events)
    for i, e in enumerate(events):
        alone = rollout(MpcController(SMALL, eps=1e-7), [e])
        np.testing.assert_allclose(batch.spacing_m[i], alone.spacing_m[0], atol=1e-3)


def test_params_validate_and_registry(tmp_path):
    with pytest.raises(ValueError, match="horizon_steps"):
        MpcParams(horizon_steps=0)
    with pytest.raises(ValueError, match="jerk_max_mps3"):
        MpcParams(jerk_max_mps3=0.0)
    path = tmp_path / "mpc.json"
    path.write_text(json.dumps({"params": {"horizon_steps": 5, "time_gap_s": 1.5}}))
    ctrl = make_controller("mpc", model_path=str(path))
    assert isinstance(ctrl, MpcController) and ctrl.params.horizon_steps == 5 and ctrl.params.time_gap_s == 1.5
    # one state at a time (the runtime's path) and NaN input holding speed
    assert np.isfinite(ctrl.act_one(20.0, 10.0, 0.0))
    assert ctrl.act(np.array([[np.nan, 10.0, 0.0], [20.0, 10.0, 0.0]]))[0] == 0.0


def test_shipped_tuned_params_are_used_by_the_registry():
    from runtime.controllers.mpc import MPC_TUNED_FILE, load_mpc_params

    assert MPC_TUNED_FILE.is_file(), "runtime/assets/mpc_tuned.json is written by train/calibration/baselines.py"
    assert make_controller("mpc").params == load_mpc_params()


def test_cf_runtime_refuses_a_horizon_that_would_not_fit_in_memory(tmp_path, capsys):
    """horizon_steps 20000 would build (H x H) matrices of 3.2 GB each: one line, exit 2."""
    import json

    from runtime.cli import main
    from runtime.controllers.mpc import MAX_HORIZON_STEPS

    params = tmp_path / "mpc.json"
    params.write_text(json.dumps({"horizon_steps": 20000}))
    assert main(["--source", "replay", "--controller", "mpc", "--model", str(params), "--no-rerun"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "horizon_steps" in err[0] and str(MAX_HORIZON_STEPS) in err[0]
