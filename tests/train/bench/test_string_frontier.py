"""`cf-bench string-frontier`: the string-stable constant-time-gap laws and the lowest minimum-TTC share among
them, end to end on a few NGSIM events."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.data.events import Event
from runtime.platoon.measures import ctg_gain_sampled, ctg_min_time_gap_s
from train.bench import string_frontier as frontier


def test_only_string_stable_laws_are_kept():
    laws = frontier.string_stable_laws(1.25, 0.2, 0.3)
    assert 0 < len(laws) < len(frontier.GAP_GAINS_PER_S2) * len(frontier.SPEED_GAINS_PER_S)
    for kp, kd, peak in laws:
        assert peak == pytest.approx(ctg_gain_sampled(frontier.FREQUENCIES_RADPS, kp, kd, 1.25, 0.2, 0.3, 0.1).max())
        assert peak <= 1.0 + frontier.STABLE_TOLERANCE
    # a law the filter drops amplifies somewhere in the band
    dropped = set(zip(frontier.GAP_GAINS_PER_S2, frontier.SPEED_GAINS_PER_S)) - {(kp, kd) for kp, kd, _ in laws}
    kp, kd = sorted(dropped)[0]
    assert ctg_gain_sampled(frontier.FREQUENCIES_RADPS, kp, kd, 1.25, 0.2, 0.3, 0.1).max() > 1.001
    # below 2 (delay + lag) no gains are string stable (Xiao, Darbha, Gao 2008)
    assert frontier.string_stable_laws(0.9 * ctg_min_time_gap_s(0.2, 0.3), 0.2, 0.3) == []


def test_events_starting_in_danger_are_counted():
    def event(spacing_m: float, relative_mps: float, index: int) -> Event:
        m = np.tile([spacing_m, 10.0, relative_mps, 10.0 + relative_mps], (5, 1))
        return Event(m, "synthetic", index)

    # TTC 2 s at the first step; a gap that opens; TTC 10 s
    assert frontier.starts_in_danger_share([event(4.0, -2.0, 0), event(20.0, 1.0, 1), event(20.0, -2.0, 2)]) \
        == pytest.approx(1 / 3)


@pytest.mark.ngsim
def test_the_frontier_is_the_best_stable_law_on_the_split(ngsim_files, tmp_path, capsys):
    out = tmp_path / "frontier.json"
    assert frontier.main(["--time-gaps", "1.25", "--max-events", "12", "--json", str(out)]) == 0
    body = json.loads(out.read_text())
    assert body["split"] == "train" and body["events"] == 12
    (row,) = body["rows"]
    assert row["time_gap_s"] == 1.25 and row["stable_laws"] == len(row["laws"]) > 0
    shares = [law["min_ttc_below_5s_share"] for law in row["laws"]]
    assert row["best"]["min_ttc_below_5s_share"] == min(shares) >= body["starts_in_danger_share"]
    assert all(law["collisions"] == 0 and law["peak_gain"] <= 1.001 for law in row["laws"])
    assert "lowest min-TTC share" in capsys.readouterr().out
    assert frontier.main(["--time-gaps", "0"]) == 2
    assert frontier.main(["--max-events", "0"]) == 2


@pytest.mark.ngsim
def test_the_closing_brake_adds_rows_and_is_silent_below_its_free_speed(ngsim_files, tmp_path):
    """One row per brake gain, the same string-stable laws in each (the brake is outside the linear filter); a
    brake that never reaches its free closing speed gives the linear laws' figures exactly."""
    out = tmp_path / "brake.json"
    args = ["--time-gaps", "1.25", "--max-events", "12", "--json", str(out)]
    assert frontier.main(args + ["--closing-brake-gains", "0", "2"]) == 0
    linear, braked = json.loads(out.read_text())["rows"]
    assert (linear["closing_brake_gain_per_s"], braked["closing_brake_gain_per_s"]) == (0.0, 2.0)
    assert braked["closing_brake_free_mps"] == 1.2 and braked["stable_laws"] == linear["stable_laws"]
    assert frontier.main(args + ["--closing-brake-gains", "2", "--closing-brake-free-mps", "100"]) == 0
    (silent,) = json.loads(out.read_text())["rows"]
    assert [dict(law) for law in silent["laws"]] == linear["laws"]
    assert frontier.main(["--closing-brake-gains", "-1"]) == 2
