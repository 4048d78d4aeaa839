"""The quality bars (runtime/scoring/quality.py): their verdicts, the selection score, and the README
tables that show them."""

from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from runtime.scoring.quality import (
    DEFAULT_BAR,
    GOAL_BAR,
    PERSONALITY_BAR,
    bar_for,
    dominates,
    metric_value,
    selection_score,
)

README = Path(__file__).resolve().parents[3] / "README.md"


def _m(**kw) -> dict:
    base = {"collisions": 0, "min_ttc_below_5s_share": 0.05, "headway_1_2s_share": 0.95, "jerk_abs_p99_mps3": 2.5,
            "mean_step_reward": 0.63, "headway_median_s": 1.5, "target_gap_s": 1.45,
            "headway_within_0_5s_of_target_share": 0.9}
    return {**base, **kw}


def test_the_default_bar_of_issue_12():
    assert DEFAULT_BAR.passes(_m())
    for key, value in (("collisions", 1), ("min_ttc_below_5s_share", 0.11), ("headway_1_2s_share", 0.89),
                       ("jerk_abs_p99_mps3", 3.01), ("mean_step_reward", 0.619)):
        assert not DEFAULT_BAR.passes(_m(**{key: value})), key
        assert DEFAULT_BAR.violations(_m(**{key: value}))[key] > 0
    assert DEFAULT_BAR.passes(_m(jerk_abs_p99_mps3=3.0, mean_step_reward=0.62, min_ttc_below_5s_share=0.10))
    assert not DEFAULT_BAR.passes(_m(jerk_abs_p99_mps3=float("nan")))


def test_the_personality_bar_is_around_the_target_gap():
    assert metric_value(_m(), "headway_median_offset_s") == pytest.approx(0.05)
    assert PERSONALITY_BAR.passes(_m())
    assert PERSONALITY_BAR.passes(_m(headway_median_s=1.35, jerk_abs_p99_mps3=9.0, mean_step_reward=0.1))
    assert not PERSONALITY_BAR.passes(_m(headway_median_s=1.56))
    assert not PERSONALITY_BAR.passes(_m(headway_median_s=1.34))
    assert not PERSONALITY_BAR.passes(_m(headway_within_0_5s_of_target_share=0.84))
    assert bar_for("paper") is DEFAULT_BAR and bar_for("relaxed") is PERSONALITY_BAR


def test_selection_ranks_every_passing_model_above_every_failing_one():
    good, better = _m(mean_step_reward=0.625), _m(mean_step_reward=0.64)
    jerky = _m(mean_step_reward=0.66, jerk_abs_p99_mps3=3.2)
    assert selection_score(better, "quality") > selection_score(good, "quality") > selection_score(jerky, "quality")
    assert selection_score(jerky, "reward") > selection_score(better, "reward")
    assert selection_score(_m(jerk_abs_p99_mps3=3.2), "quality") > selection_score(_m(jerk_abs_p99_mps3=5.0), "quality")
    assert selection_score(_m(mean_step_reward=float("nan")), "reward") == -math.inf
    with pytest.raises(ValueError, match="select_metric"):
        selection_score(good, "best")


def test_margin_selection_prefers_the_most_room_inside_the_bar():
    """Two passing models: the one whose closest bound is farthest away wins, whatever its reward."""
    close_call = _m(mean_step_reward=0.65, min_ttc_below_5s_share=0.099)  # 0.01 of TTC room
    roomy = _m(mean_step_reward=0.635, min_ttc_below_5s_share=0.06, jerk_abs_p99_mps3=2.6)
    assert selection_score(close_call, "quality") > selection_score(roomy, "quality")
    assert selection_score(roomy, "margin") > selection_score(close_call, "margin") > 0
    assert selection_score(roomy, "margin") == pytest.approx(0.15, abs=2e-3)  # reward: 0.015 over 0.62, scale 0.1
    assert selection_score(_m(jerk_abs_p99_mps3=3.1), "margin") < 0
    # the same smallest slack (the TTC share at its floor): the rest of the room decides
    at_floor = dict(min_ttc_below_5s_share=0.048, target_gap_s=1.45, headway_within_0_5s_of_target_share=0.95)
    tight, centred = _m(headway_median_s=1.49, **at_floor), _m(headway_median_s=1.46, **at_floor)
    assert selection_score(centred, "margin", PERSONALITY_BAR) > selection_score(tight, "margin", PERSONALITY_BAR)
    assert selection_score(centred, "margin", PERSONALITY_BAR) == pytest.approx(0.52, abs=2e-3)


def test_dominates_means_at_least_as_good_on_every_metric():
    classical = _m(jerk_abs_p99_mps3=2.7, min_ttc_below_5s_share=0.2)
    assert dominates(_m(), classical) and not dominates(classical, _m())
    assert not dominates(_m(jerk_abs_p99_mps3=2.8), classical)
    assert dominates(_m(), _m())
    assert GOAL_BAR.bound("jerk_abs_p99_mps3").limit == 2.0 and GOAL_BAR.bound("mean_step_reward").limit == 0.64


def _readme_rows(section: str) -> dict[str, str]:
    text = README.read_text(encoding="utf-8")
    body = text.split(section, 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in body.splitlines():
        cells = [c.strip().replace("\0", "|") for c in line.replace("\\|", "\0").strip().strip("|").split("|")]
        if len(cells) >= 2:
            rows[cells[0]] = cells[1]
    return rows


@pytest.mark.parametrize("bar", [DEFAULT_BAR, PERSONALITY_BAR])
def test_the_readme_tables_show_the_bars_of_runtime_quality(bar):
    """README's quality tables read their bar column from runtime/scoring/quality.py: a row per bound,
    labelled and bounded as the module says."""
    rows = _readme_rows("## What it does, in numbers")
    for b in bar.bounds:
        assert rows.get(b.label) == b.text(), (bar.name, b.label, rows.get(b.label))
    assert not re.search(r"<= 5 \|", README.read_text(encoding="utf-8").split("## What it does, in numbers")[1]
                         .split("\n## ")[0]), "the first bar's jerk limit is still shown"
