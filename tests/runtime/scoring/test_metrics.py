"""The one metric module, on a hand-made trajectory and on the human drivers of the shared events."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.scoring.metrics import METRIC_KEYS, TARGET_GAP_KEYS, min_ttc_per_event_s, score
from runtime.scoring.reward import reward_terms, time_to_collision_s
from runtime.simulation import Trajectories


@pytest.fixture()
def hand() -> Trajectories:
    """Two events, the leader 2 m/s slower than the follower throughout.

    A (5 steps): spacing 20 18 16 14 12, speed 12 12.1 12.3 12.3 12.0
       TTC 10 9 8 7 6 (min 6); headway 1.67 1.49 1.30 1.14 1.00 (all in [1, 2]);
       accel 1 2 0 -3 -> jerk 10 -20 -30.
    B (4 steps, padded with nonsense that must be ignored): spacing 10 9 8 7, speed 10 10 10.2 10.2
       TTC 5 4.5 4 3.5 (min 3.5); headway 1.0 0.9 0.78 0.69 (one in [1, 2]); accel 0 2 0 -> jerk 20 -20.
    """
    spacing = np.array([[20, 18, 16, 14, 12], [10, 9, 8, 7, 0.5]], dtype=float)
    speed = np.array([[12, 12.1, 12.3, 12.3, 12.0], [10, 10, 10.2, 10.2, 30.0]])
    leader = speed - 2.0
    leader[1, 4] = 0.0
    return Trajectories(spacing, speed, leader, np.array([5, 4]), np.array([False, False]))


def test_hand_made_trajectory(hand):
    m = score(hand)
    assert set(m) == set(METRIC_KEYS)
    assert m["events"] == 2 and m["steps"] == 9 and m["collisions"] == 0
    assert m["min_ttc_below_5s_share"] == 0.5  # B only
    assert m["headway_1_2s_share"] == pytest.approx(6 / 9)
    headways = [20 / 12, 18 / 12.1, 16 / 12.3, 14 / 12.3, 1.0, 1.0, 0.9, 8 / 10.2, 7 / 10.2]
    assert m["headway_p1_s"] == pytest.approx(np.percentile(headways, 1))
    assert m["headway_p99_s"] == pytest.approx(np.percentile(headways, 99))
    assert m["headway_median_s"] == pytest.approx(np.median(headways))
    # |jerk| = 10 20 30 20 20 -> sorted 10 20 20 20 30; p99 = 20 + 0.96 * 10
    assert m["jerk_abs_p99_mps3"] == pytest.approx(29.6)
    assert m["mean_speed_ratio"] == pytest.approx(101.1 / 83.1)
    # step t is scored at s(t+1) with jerk(t), for t = 1 .. T-2
    rows = [(16, 12.3, -2, 10), (14, 12.3, -2, -20), (12, 12.0, -2, -30), (8, 10.2, -2, 20), (7, 10.2, -2, -20)]
    terms = [reward_terms(*r) for r in rows]
    assert m["mean_step_reward"] == pytest.approx(np.mean([float(t.reward) for t in terms]))
    assert m["mean_f_ttc"] == pytest.approx(np.mean([float(t.f_ttc) for t in terms]))
    assert m["mean_f_headway"] == pytest.approx(np.mean([float(t.f_headway) for t in terms]))
    assert m["mean_f_jerk"] == pytest.approx(np.mean([(10**2 + 20**2 + 30**2 + 20**2 + 20**2) / 5 / 3600]))
    assert np.isnan(m["spacing_rmse_m"])  # no human given


def test_target_gap_share(hand):
    """Steps within +-0.5 s of a target gap: of the nine headways above, 1.3 +- 0.5 holds 7."""
    m = score(hand, target_gap_s=1.3)
    assert set(m) == set(METRIC_KEYS) | set(TARGET_GAP_KEYS)
    assert m["target_gap_s"] == 1.3
    headways = np.array([20 / 12, 18 / 12.1, 16 / 12.3, 14 / 12.3, 1.0, 1.0, 0.9, 8 / 10.2, 7 / 10.2])
    assert m["headway_within_0_5s_of_target_share"] == pytest.approx(np.mean(np.abs(headways - 1.3) <= 0.5))
    assert m["headway_within_0_5s_of_target_share"] == pytest.approx(7 / 9)
    assert "target_gap_s" not in score(hand)


def test_min_ttc_per_event(hand):
    np.testing.assert_allclose(min_ttc_per_event_s(hand), [6.0, 3.5])


def test_spacing_rmse_against_the_human(hand):
    human = Trajectories(hand.spacing_m + 1.0, hand.follower_speed_mps, hand.leader_speed_mps, hand.lengths,
                         hand.collided)
    human.spacing_m[1, 4] = 1e6  # beyond B's length: ignored
    assert score(hand, human)["spacing_rmse_m"] == pytest.approx(1.0)


def test_collisions_counted_and_min_ttc_zero():
    m = np.column_stack([[3.0, 1.0, -0.5], [10, 10, 10.0], [-20, -20, -20.0], [-10, -10, -10.0]])
    m[:, 3] = np.maximum(m[:, 1] + m[:, 2], 0.0)
    traj = Trajectories.human([m])
    assert traj.collided.tolist() == [True]
    out = score(traj)
    assert out["collisions"] == 1 and out["min_ttc_below_5s_share"] == 1.0
    assert min_ttc_per_event_s(traj)[0] == 0.0


def test_opening_gap_has_no_finite_ttc():
    m = np.column_stack([[10.0, 10.2, 10.4], [10, 10, 10.0], [2, 2, 2.0], [12, 12, 12.0]])
    traj = Trajectories.human([m])
    assert min_ttc_per_event_s(traj)[0] == np.inf
    assert score(traj)["min_ttc_below_5s_share"] == 0.0


@pytest.mark.ngsim
def test_human_baseline_on_the_shared_events(ngsim_events):
    human = Trajectories.human(ngsim_events.events)
    m = score(human, human)
    assert m["events"] == 557 and m["steps"] == ngsim_events.total_steps == 134072
    assert m["collisions"] == 0
    assert m["min_ttc_below_5s_share"] == pytest.approx(0.35, abs=0.01)  # paper and SOURCES.md: 35 %
    assert 0.5 < m["headway_1_2s_share"] < 0.7  # measured 0.591
    assert 5.0 < m["jerk_abs_p99_mps3"] < 10.0  # measured 7.3; the paper's NGSIM histogram spans -10..10
    assert m["spacing_rmse_m"] == 0.0
    # SOURCES.md: about 6 % of events already start below 5 s of TTC
    first = np.array([time_to_collision_s(e.matrix[0, 0], e.matrix[0, 2]) for e in ngsim_events])
    assert (first < 5.0).mean() == pytest.approx(0.06, abs=0.01)


def test_spacing_rmse_when_the_rollout_is_shorter_than_the_data(hand):
    # a rollout cut to 3 steps against the full human trajectories (5 steps wide)
    short = Trajectories(hand.spacing_m[:, :3] - 2.0, hand.follower_speed_mps[:, :3], hand.leader_speed_mps[:, :3],
                         np.array([3, 3]), hand.collided)
    assert score(short, hand)["spacing_rmse_m"] == pytest.approx(2.0)


def test_two_step_events_have_no_jerk_but_still_score():
    m = np.column_stack([[20.0, 20.0], [10.0, 10.0], [0.0, 0.0], [10.0, 10.0]])
    out = score(Trajectories.human([m]))
    assert out["steps"] == 2 and out["headway_1_2s_share"] == 1.0
    assert np.isnan(out["jerk_abs_p99_mps3"]) and np.isnan(out["mean_step_reward"])
