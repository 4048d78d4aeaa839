"""The paper's kinematic point-mass update, eq. (update), on hand cases, properties and the NGSIM data."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.constants import DT_S
from runtime.kinematics import is_collision, kinematic_step

spacing = st.floats(0.1, 200.0)
speed = st.floats(0.0, 40.0)
accel = st.floats(-3.0, 3.0)


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(spacing, speed, accel)
def test_equal_speeds_keep_the_spacing(spacing_m, leader_mps, accel_mps2):
    # follower at the leader's speed now and the leader moving exactly as the follower will:
    # relative speed 0 at both ends of the step, so the trapezoid adds nothing.
    follower_next = max(leader_mps + accel_mps2 * DT_S, 0.0)
    out = kinematic_step(spacing_m, leader_mps, 0.0, follower_next, accel_mps2)
    assert out.relative_speed_mps == pytest.approx(0.0, abs=1e-12)
    assert out.spacing_m == pytest.approx(spacing_m, abs=1e-9)


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(spacing, speed, st.floats(0.01, 10.0), st.floats(0.0, 10.0))
def test_positive_relative_speed_opens_the_gap(spacing_m, follower_mps, rel_now_mps, rel_next_extra_mps):
    # leader faster than the follower at both ends of the step (constant follower speed)
    out = kinematic_step(spacing_m, follower_mps, rel_now_mps, follower_mps + rel_next_extra_mps, 0.0)
    assert out.spacing_m > spacing_m


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(spacing, speed, st.floats(-10.0, -0.01), accel)
def test_closing_shrinks_the_gap(spacing_m, follower_mps, rel_mps, accel_mps2):
    follower_next = max(follower_mps + accel_mps2 * DT_S, 0.0)
    leader_next = max(follower_next + rel_mps, 0.0)
    if leader_next - follower_next >= 0.0:
        return  # the leader cannot go slower than standing still
    out = kinematic_step(spacing_m, follower_mps, rel_mps, leader_next, accel_mps2)
    assert out.spacing_m < spacing_m


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(spacing, speed, st.floats(-10.0, 10.0), speed, st.floats(-100.0, 100.0))
def test_speed_never_below_zero_and_realised_accel_matches(spacing_m, follower_mps, rel_mps, leader_next, accel_mps2):
    out = kinematic_step(spacing_m, follower_mps, rel_mps, leader_next, accel_mps2)
    assert out.follower_speed_mps >= 0.0
    assert out.follower_speed_mps == pytest.approx(max(follower_mps + accel_mps2 * DT_S, 0.0))
    assert out.accel_realised_mps2 == pytest.approx((out.follower_speed_mps - follower_mps) / DT_S, abs=1e-9)
    assert out.accel_realised_mps2 >= accel_mps2 - 1e-9  # only ever cut where the car would reverse


def test_trapezoid_rule_by_hand():
    # v = 10, dV = 2 (leader 12), a = 1: v' = 10.1; leader' = 12.5 -> dV' = 2.4;
    # S' = 20 + (2 + 2.4) / 2 * 0.1 = 20.22
    out = kinematic_step(20.0, 10.0, 2.0, 12.5, 1.0, 0.1)
    assert out.follower_speed_mps == pytest.approx(10.1)
    assert out.relative_speed_mps == pytest.approx(2.4)
    assert out.spacing_m == pytest.approx(20.22)
    assert out.accel_realised_mps2 == pytest.approx(1.0)


def test_stop_at_zero_speed_by_hand():
    # v = 0.1 with a = -3: v' would be -0.2, is 0; realised accel is -1 m/s^2
    out = kinematic_step(5.0, 0.1, -0.1, 0.0, -3.0, 0.1)
    assert out.follower_speed_mps == 0.0
    assert out.accel_realised_mps2 == pytest.approx(-1.0)
    assert out.spacing_m == pytest.approx(5.0 + 0.5 * (-0.1 + 0.0) * 0.1)


def test_vectorised_equals_scalar():
    rng = np.random.default_rng(3)
    s, v, dv, vl, a = rng.uniform(1, 50, 64), rng.uniform(0, 30, 64), rng.normal(0, 2, 64), rng.uniform(0, 30, 64), \
        rng.uniform(-3, 3, 64)
    batch = kinematic_step(s, v, dv, vl, a)
    for i in range(64):
        one = kinematic_step(s[i], v[i], dv[i], vl[i], a[i])
        for got, want in zip(one, batch):
            assert float(got) == float(want[i])


def test_collision_is_spacing_at_or_below_zero():
    assert is_collision(np.array([-1.0, 0.0, 1e-9])).tolist() == [True, True, False]


@pytest.mark.ngsim
def test_reproduces_the_shared_events_from_their_own_speeds(ngsim_events):
    """SOURCES.md: the data's spacing follows the trapezoid rule to about 0.013 m per step."""
    one_step_err, rollout_err_per_step = [], []
    for e in ngsim_events:
        m = e.matrix
        accel = np.diff(m[:, 1]) / DT_S  # the human's own acceleration
        out = kinematic_step(m[:-1, 0], m[:-1, 1], m[:-1, 2], m[1:, 3], accel)
        np.testing.assert_allclose(out.follower_speed_mps, m[1:, 1], atol=1e-9)
        one_step_err.append(out.spacing_m - m[1:, 0])
        # closed loop: the spacing integrated from step 0 with the update alone
        s = m[0, 0] + np.concatenate([[0.0], np.cumsum(out.spacing_m - m[:-1, 0])])
        rollout_err_per_step.append(np.abs(s - m[:, 0]).max() / (len(m) - 1))
    err = np.abs(np.concatenate(one_step_err))
    # measured: mean 0.0044 m, 96.5 % of steps below 0.013 m, largest 0.033 m
    assert err.mean() < 0.006
    assert np.percentile(err, 95) < 0.013
    assert err.max() < 0.04
    assert max(rollout_err_per_step) < 0.013  # the one-step errors do not accumulate
