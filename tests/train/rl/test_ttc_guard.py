"""The TTC guard of the actor's loss (train/rl/ttc_guard.py): where it charges, how much, and that a
learner with it brakes where one without it does not."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from train.rl import replay_memory as R
from train.rl.config import preset
from train.rl.ddpg import PopulationDDPG
from train.rl.ttc_guard import braking_needed_mps2, excess_mps2, leader_accel_mps2

torch.set_num_threads(1)


def _t(*values: float) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


def test_the_braking_needed_stops_the_ttc_from_falling():
    """a_req = -c^2 / g: a car 8 m behind, closing at 2 m/s (TTC 4 s), must brake at 0.5 m/s^2; at that
    braking and a leader at constant speed, the TTC one small step later is the same (dTTC/dt = 0)."""
    needed, where = braking_needed_mps2(_t(8.0), _t(-2.0))
    assert where.item() and needed.item() == pytest.approx(-0.5)
    dt = 1e-4
    gap, closing = 8.0 - 2.0 * dt, 2.0 + needed.item() * dt
    assert gap / closing == pytest.approx(4.0, abs=1e-6)


def test_a_braking_leader_asks_for_its_braking_too():
    """With the leader at -1 m/s^2, the follower must brake at 1.5 m/s^2 to keep a TTC of 4 s from falling; the
    leader's acceleration is read off a transition from the leader's speed v + dv before and after it."""
    needed, where = braking_needed_mps2(_t(8.0), _t(-2.0), _t(-1.0))
    assert where.item() and needed.item() == pytest.approx(-1.5)
    before, after = _t(8.0, 10.0, -2.0), _t(7.8, 10.05, -2.15)  # follower +0.5 m/s^2, leader -1.0 m/s^2
    assert leader_accel_mps2(before, after).item() == pytest.approx(-1.0)


@pytest.mark.parametrize("spacing_m, relative_speed_mps, charged", [
    (8.0, -2.0, True),     # TTC 4 s
    (14.0, -2.0, True),    # TTC 7 s, the paper's threshold: still inside
    (14.2, -2.0, False),   # TTC 7.1 s
    (8.0, 0.0, False),     # the gap holds: no TTC
    (8.0, 1.5, False),     # the gap opens
])
def test_it_charges_inside_the_papers_ttc_threshold_only(spacing_m, relative_speed_mps, charged):
    assert bool(braking_needed_mps2(_t(spacing_m), _t(relative_speed_mps))[1].item()) is charged
    assert (excess_mps2(_t(spacing_m), _t(relative_speed_mps), _t(3.0)).item() > 0) is charged


def test_a_longer_horizon_charges_earlier():
    assert not braking_needed_mps2(_t(20.0), _t(-2.0))[1].item()  # TTC 10 s: outside the paper's 7 s
    assert braking_needed_mps2(_t(20.0), _t(-2.0), ttc_s=12.0)[1].item()


def test_the_charge_is_linear_in_the_command_above_the_braking_needed():
    accel = _t(-1.0, -0.5, 0.0, 1.0).requires_grad_()
    excess = excess_mps2(_t(8.0, 8.0, 8.0, 8.0), _t(-2.0, -2.0, -2.0, -2.0), accel)
    assert excess.tolist() == pytest.approx([0.0, 0.0, 0.5, 1.5])
    excess.sum().backward()
    assert accel.grad.tolist() == [0.0, 0.0, 1.0, 1.0]


def test_a_learner_with_the_guard_brakes_where_one_without_it_does_not():
    """Two agents of one seed on replayed states closing in at TTC 4 s with a reward that does not care:
    the guarded agent's command falls to the braking needed (-0.5 m/s^2), the other's stays above it."""
    base = preset("default", seed=6)
    learner = PopulationDDPG([base, dataclasses.replace(base, ttc_guard_weight=30.0)], dtype=torch.float64)
    obs = np.broadcast_to([8.0, 6.0, -2.0], (2, 32, 3))
    x, prev = learner.inputs(obs, np.zeros((2, 32)))
    rows = torch.zeros(2, 32, R.COLS, dtype=torch.float64)
    rows[..., R.X], rows[..., R.NEXT_X] = torch.from_numpy(x), torch.from_numpy(x)
    rows[..., R.REWARD] = 0.5
    start = learner.act(rows[..., R.X], None)[:, 0, 0].clone()
    assert torch.equal(start[0], start[1]) and start[0] > 0  # the same seed: the same first actor, not braking
    for _ in range(400):
        learner.update(rows)
    plain, guarded = learner.act(rows[..., R.X], None)[:, 0, 0].tolist()
    assert guarded <= -0.5 + 0.05 < plain
