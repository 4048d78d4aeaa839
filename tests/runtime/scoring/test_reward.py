"""Reward features of the paper (eqs. ttc, ttcfeature, lognormal, hdwfeature, jerkfeature, totalfeature)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime import constants as C
from runtime.scoring.reward import (
    RewardConfig,
    SlotRewardConfig,
    f_headway,
    f_jerk,
    f_ttc,
    headway_mode_s,
    headway_mu_for_mode,
    jerk_mps3,
    personality_reward,
    reward_terms,
    target_gap_s,
    time_headway_s,
    time_to_collision_s,
)

finite = st.floats(allow_nan=False, allow_infinity=False)  # every finite float, sub-normals included


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(finite, finite, finite, finite)
def test_reward_is_never_nan_or_minus_inf(spacing_m, speed_mps, rel_mps, jerk):
    terms = reward_terms(spacing_m, speed_mps, rel_mps, jerk)
    for x in (terms.reward, terms.f_ttc, terms.f_headway, terms.f_jerk):
        assert np.isfinite(x), (spacing_m, speed_mps, rel_mps, jerk, terms)
    assert C.F_TTC_MIN <= terms.f_ttc <= 0.0
    assert 0.0 <= terms.f_headway <= 0.66
    assert terms.f_jerk >= 0.0


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(st.floats(-1e3, 0.0), st.floats(0.0, 50.0), st.floats(-50.0, 50.0), st.floats(-100.0, 100.0))
def test_zero_or_negative_spacing_and_zero_speed_stay_finite(spacing_m, speed_mps, rel_mps, jerk):
    for v in (speed_mps, 0.0):
        terms = reward_terms(spacing_m, v, rel_mps, jerk)
        assert np.isfinite(terms.reward)
        assert terms.f_ttc == pytest.approx(C.F_TTC_MIN)  # a collision gets the floor


def test_headway_feature_peaks_near_1_26_s_at_about_0_66():
    h = np.linspace(0.05, 6.0, 200_001)
    f = f_headway(h)
    assert h[f.argmax()] == pytest.approx(math.exp(C.HEADWAY_LOGNORM_MU - C.HEADWAY_LOGNORM_SIGMA**2), abs=1e-4)
    assert h[f.argmax()] == pytest.approx(1.26, abs=0.01)
    assert f.max() == pytest.approx(0.66, abs=0.005)
    # the paper's description: short and long headways both score low
    assert f_headway(0.5) < 0.2 and f_headway(4.0) < 0.1


def test_headway_feature_is_the_lognormal_pdf():
    from scipy.stats import lognorm

    h = np.array([0.3, 0.9, 1.26, 2.0, 5.0])
    want = lognorm.pdf(h, s=C.HEADWAY_LOGNORM_SIGMA, scale=math.exp(C.HEADWAY_LOGNORM_MU))
    np.testing.assert_allclose(f_headway(h), want, rtol=1e-12)


def test_headway_feature_is_zero_for_undefined_headways():
    assert f_headway(np.array([0.0, -1.0, np.inf, 5e-324])).tolist() == [0.0, 0.0, 0.0, 0.0]


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(st.floats(7.0, 1e300, exclude_min=True))
def test_ttc_feature_is_zero_above_7_s(ttc_s):
    assert f_ttc(ttc_s) == 0.0


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(st.floats(0.0, 7.0, exclude_max=True))
def test_ttc_feature_is_negative_below_7_s_and_floored(ttc_s):
    value = f_ttc(ttc_s)
    assert C.F_TTC_MIN <= value < 0.0
    assert value == pytest.approx(math.log(max(ttc_s, C.TTC_FLOOR_S) / 7.0))


def test_ttc_feature_floor_and_boundary_values():
    assert f_ttc(7.0) == 0.0
    assert f_ttc(np.inf) == 0.0
    assert f_ttc(0.0) == pytest.approx(math.log(0.01 / 7.0))
    assert f_ttc(0.001) == pytest.approx(math.log(0.01 / 7.0))
    assert f_ttc(3.5) == pytest.approx(math.log(0.5))
    assert C.F_TTC_MIN == pytest.approx(-6.551, abs=1e-3)


@settings(deadline=None)  # a busy shared CPU must not make it flaky
@given(st.floats(0.01, 500.0), st.floats(0.01, 30.0))
def test_ttc_sign_closing_is_finite_opening_is_inf(spacing_m, speed_diff_mps):
    # closing: the follower is faster, so relative speed (leader - follower) is negative
    assert time_to_collision_s(spacing_m, -speed_diff_mps) == pytest.approx(spacing_m / speed_diff_mps)
    assert time_to_collision_s(spacing_m, speed_diff_mps) == np.inf
    assert time_to_collision_s(spacing_m, 0.0) == np.inf


def test_ttc_by_hand_and_at_collision():
    assert time_to_collision_s(20.0, -4.0) == pytest.approx(5.0)
    assert time_to_collision_s(0.0, -4.0) == 0.0
    assert time_to_collision_s(-1.0, 4.0) == 0.0


def test_headway_by_hand_and_at_standstill():
    assert time_headway_s(30.0, 15.0) == pytest.approx(2.0)
    assert time_headway_s(5.0, 0.0) == np.inf  # a standing follower: no headway, F_headway 0
    assert f_headway(time_headway_s(5.0, 0.0)) == 0.0


def test_jerk_and_its_feature_by_hand():
    assert jerk_mps3(1.0, -0.5, 0.1) == pytest.approx(15.0)
    assert f_jerk(60.0) == pytest.approx(1.0)  # the paper's largest jerk (3 - (-3)) / 0.1
    assert f_jerk(-30.0) == pytest.approx(0.25)
    assert C.JERK_BASE_M2PS6 == pytest.approx(3600.0)


def test_reward_by_hand_with_the_papers_weights():
    # S = 20, v = 16 (headway 1.25 s), closing at 4 m/s (TTC 5 s), jerk 6 m/s^3
    terms = reward_terms(20.0, 16.0, -4.0, 6.0)
    want_ttc = math.log(5.0 / 7.0)
    want_hw = math.exp(-((math.log(1.25) - 0.4226) ** 2) / (2 * 0.4365**2)) / (1.25 * 0.4365 * math.sqrt(2 * math.pi))
    want_jerk = 36.0 / 3600.0
    assert terms.f_ttc == pytest.approx(want_ttc)
    assert terms.f_headway == pytest.approx(want_hw)
    assert terms.f_jerk == pytest.approx(want_jerk)
    assert terms.reward == pytest.approx(want_ttc + want_hw - want_jerk)


def test_weights_are_applied():
    cfg = RewardConfig(w_ttc=2.0, w_headway=0.5, w_jerk=3.0)
    base = reward_terms(20.0, 16.0, -4.0, 6.0)
    terms = reward_terms(20.0, 16.0, -4.0, 6.0, cfg)
    assert terms.reward == pytest.approx(2.0 * base.f_ttc + 0.5 * base.f_headway - 3.0 * base.f_jerk)


def test_scalar_and_array_give_the_same_numbers():
    rng = np.random.default_rng(7)
    s = np.concatenate([rng.uniform(-2, 80, 200), [0.0, 1e-9]])
    v = np.concatenate([rng.uniform(0, 30, 200), [0.0, 0.0]])
    dv = np.concatenate([rng.normal(0, 3, 200), [-1.0, 1.0]])
    j = np.concatenate([rng.normal(0, 20, 200), [0.0, 100.0]])
    cfg = RewardConfig(collision_penalty=10.0)
    batch = reward_terms(s, v, dv, j, cfg)
    grid = reward_terms(s.reshape(2, -1), v.reshape(2, -1), dv.reshape(2, -1), j.reshape(2, -1), cfg)
    for i in range(len(s)):
        one = reward_terms(float(s[i]), float(v[i]), float(dv[i]), float(j[i]), cfg)
        for name in ("reward", "f_ttc", "f_headway", "f_jerk"):
            assert float(getattr(one, name)) == float(getattr(batch, name)[i])
    np.testing.assert_array_equal(grid.reward.ravel(), batch.reward)


def test_collision_penalty_only_at_or_below_zero_spacing():
    cfg = RewardConfig(collision_penalty=100.0)
    s = np.array([-0.5, 0.0, 1e-6, 0.5, 30.0])
    with_pen = reward_terms(s, 10.0, -2.0, 0.0, cfg).reward
    without = reward_terms(s, 10.0, -2.0, 0.0).reward
    np.testing.assert_allclose(without - with_pen, [100.0, 100.0, 0.0, 0.0, 0.0])


def test_config_round_trip_and_validation(tmp_path):
    cfg = RewardConfig(ttc_threshold_s=7.1, headway_mu=0.40, headway_sigma=0.43, collision_penalty=5.0)
    path = cfg.to_json(tmp_path / "reward.json")
    assert json.loads(path.read_text())["headway_mu"] == 0.40
    assert RewardConfig.from_json(path) == cfg
    assert RewardConfig.from_dict({"headway_mu": 0.5}) == RewardConfig(headway_mu=0.5)
    assert set(RewardConfig().to_dict()) >= {"ttc_threshold_s", "headway_mu", "headway_sigma", "jerk_base_m2ps6"}
    with pytest.raises(ValueError, match="unknown reward key.*headway_mu_typo"):
        RewardConfig.from_dict({"headway_mu_typo": 0.5})
    with pytest.raises(ValueError, match="headway_sigma must be > 0"):
        RewardConfig(headway_sigma=0.0)
    with pytest.raises(ValueError, match="ttc_floor_s"):
        RewardConfig(ttc_floor_s=8.0)
    bad = tmp_path / "bad.json"
    bad.write_text("[1, 2]")
    with pytest.raises(ValueError, match="bad.json"):
        RewardConfig.from_json(bad)


@pytest.mark.parametrize(("name", "gap"), [("relaxed", 1.75), ("standard", 1.45), ("aggressive", 1.25)])
def test_personality_moves_the_headway_mode_to_its_target_gap(name, gap):
    """The lognormal's peak sits at the target gap, sigma is the paper's, the rest unchanged."""
    cfg = personality_reward(name)
    assert target_gap_s(name) == gap
    assert cfg.headway_sigma == C.HEADWAY_LOGNORM_SIGMA
    assert headway_mode_s(cfg.headway_mu, cfg.headway_sigma) == pytest.approx(gap, rel=1e-12)
    h = np.linspace(0.3, 4.0, 37001)  # steps of 0.1 ms
    assert h[np.argmax(f_headway(h, cfg.headway_mu, cfg.headway_sigma))] == pytest.approx(gap, abs=1e-4)
    paper = RewardConfig()
    assert {k: v for k, v in cfg.to_dict().items() if k != "headway_mu"} == \
        {k: v for k, v in paper.to_dict().items() if k != "headway_mu"}
    assert personality_reward(name, w_jerk=10.0).w_jerk == 10.0


def test_the_paper_personality_is_the_papers_reward():
    """The default keeps eq. (hdwfeature): mode exp(0.4226 - 0.4365^2) = 1.26 s."""
    assert personality_reward("paper") == RewardConfig()
    assert target_gap_s("paper") == pytest.approx(1.2612, abs=1e-4)
    with pytest.raises(ValueError, match="unknown personality 'sporty'"):
        personality_reward("sporty")
    with pytest.raises(ValueError, match="mode must be > 0"):
        headway_mu_for_mode(0.0)


def test_slot_configs_score_each_slot_with_its_own_reward():
    """A population's slots, each agent's config repeated: element for element the same as
    scoring with that agent's RewardConfig alone."""
    configs = [personality_reward("relaxed", w_jerk=10.0), RewardConfig(collision_penalty=5.0),
               personality_reward("aggressive")]
    slots = SlotRewardConfig(configs, repeats=2)
    rng = np.random.default_rng(3)
    s, v = np.array([-1.0, 12.0, 0.0, 20.0, 8.0, 30.0]), rng.uniform(3, 20, 6)
    dv, j = rng.normal(0, 2, 6), rng.normal(0, 10, 6)
    got = reward_terms(s, v, dv, j, slots)
    for i in range(6):
        one = reward_terms(s[i], v[i], dv[i], j[i], configs[i // 2])
        for name in ("reward", "f_ttc", "f_headway", "f_jerk"):
            assert float(getattr(got, name)[i]) == float(getattr(one, name)), (i, name)


def test_ttc_and_headway_below_one_unit_of_closing_or_speed_and_at_zero():
    """Slow closing and slow driving still give finite values (the guards are at 0, not at 1),
    and exactly 0 is the guarded case."""
    from runtime.scoring.reward import time_headway_s, time_to_collision_s

    assert time_to_collision_s(10.0, -0.5) == pytest.approx(20.0)
    assert time_to_collision_s(10.0, 0.0) == math.inf
    assert time_headway_s(10.0, 0.5) == pytest.approx(20.0)
    assert time_headway_s(10.0, 0.0) == math.inf and time_headway_s(0.0, 0.0) == math.inf


def test_config_checks_at_their_boundaries():
    from runtime.scoring.reward import RewardConfig, SlotRewardConfig, headway_mu_for_mode

    with pytest.raises(ValueError, match="must be below ttc_threshold_s"):
        RewardConfig(ttc_floor_s=7.0, ttc_threshold_s=7.0)
    assert headway_mu_for_mode(0.5) == pytest.approx(math.log(0.5) + C.HEADWAY_LOGNORM_SIGMA ** 2)
    with pytest.raises(ValueError, match="must be > 0 s"):
        headway_mu_for_mode(0.0)
    one = SlotRewardConfig([RewardConfig()], repeats=1)
    assert one.w_ttc.shape == (1,)
    for configs, repeats in (([], 1), ([RewardConfig()], 0)):
        with pytest.raises(ValueError, match="at least one config and repeats >= 1"):
            SlotRewardConfig(configs, repeats)


def test_scoring_has_one_target_gap_per_personality():
    """The one answer every scoring command gives: a personality's target, none for the paper's reward."""
    from runtime.scoring.reward import scoring_target_gap_s

    assert scoring_target_gap_s(None) is None and scoring_target_gap_s("paper") is None
    assert [scoring_target_gap_s(p) for p in ("relaxed", "standard", "aggressive")] == [1.75, 1.45, 1.25]
    with pytest.raises(ValueError, match="unknown personality"):
        scoring_target_gap_s("sporty")
