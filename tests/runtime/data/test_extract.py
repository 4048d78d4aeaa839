"""Car-following extraction from a raw NGSIM-format table that the test writes itself.

The fixture is a small synthetic road (feet, ft/s, 10 Hz, NGSIM column layout) with
several vehicles, a gap in one follower's frames, lane changes of a leader and of a
follower, a leader change (cut-in), a Preceding that points into another lane, events
just under and just over 15 s, and speeds chosen in m/s so SI values can be checked.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from runtime.constants import DT_S
from runtime.data.events import EventDataError, load_events
from runtime.data.extract import FT_TO_M, RAW_COLUMNS, extract_events, extract_file, read_raw_table

N_FRAMES = 400
T0_MS = 1_113_433_136_100  # 13 April 2005, as in the I-80 files

# vehicle id -> (initial position m, base speed m/s, length ft)
VEHICLES = {
    10: (200.0, 10.0, 15.0),
    11: (170.0, 10.1, 16.0),
    20: (300.0, 9.0, 14.0),
    21: (240.0, 9.1, 17.0),
    22: (270.0, 9.05, 45.0),  # a truck: gap mode subtracts a long leader length
    30: (240.0, 8.0, 15.5),
    31: (210.0, 8.1, 14.5),
    40: (180.0, 8.05, 16.5),
    50: (200.0, 7.0, 15.0),
    51: (170.0, 7.1, 15.0),
    52: (140.0, 7.2, 15.0),
}


def speed_mps(vid: int) -> np.ndarray:
    base = VEHICLES[vid][1]
    f = np.arange(N_FRAMES)
    return base + 0.8 * np.sin(2 * math.pi * f / 97.0 + vid)


def position_m(vid: int) -> np.ndarray:
    """Trapezoid-integrated position, so spacing follows the paper's update exactly."""
    v = speed_mps(vid)
    steps = (v[1:] + v[:-1]) / 2 * DT_S
    return VEHICLES[vid][0] + np.concatenate([[0.0], np.cumsum(steps)])


def schedule() -> dict[int, list[tuple[int, int, int]]]:
    """vehicle -> [(frame, lane, preceding)] rows."""
    rows: dict[int, list[tuple[int, int, int]]] = {}
    frames = range(N_FRAMES)
    rows[10] = [(f, 1, 0) for f in frames]
    rows[11] = [(f, 1, 10) for f in frames if not 200 <= f <= 204]  # gap of 5 frames
    rows[20] = [(f, 2, 0) for f in frames]
    rows[21] = [(f, 2, 20 if f < 180 else 22) for f in frames]  # 22 cuts in at frame 180
    rows[22] = [(f, 3, 0) if f < 180 else (f, 2, 20) for f in frames]  # lane 3 -> 2
    rows[30] = [(f, 3, 22 if f < 180 else 0) for f in frames]  # its leader leaves the lane
    rows[31] = [(f, 3, 30) if f <= 150 else (f, 4, 0) for f in frames]  # 151 frames, then lane 3 -> 4
    rows[40] = [(f, 4, 31) for f in frames]  # Preceding 31 while 31 is still in lane 3
    rows[50] = [(f, 5, 0) for f in frames]
    rows[51] = [(f, 5, 50 if f < 100 else 0) for f in frames]  # 10 s: too short
    rows[52] = [(f, 5, 51 if f < 150 else 0) for f in frames]  # 15.0 s: not > 15 s
    return rows


# (follower, leader, lane, first frame, frames): what the filter must find, nothing else.
EXPECTED = [
    (11, 10, 1, 0, 200),
    (11, 10, 1, 205, 195),
    (21, 20, 2, 0, 180),
    (21, 22, 2, 180, 220),
    (22, 20, 2, 180, 220),
    (30, 22, 3, 0, 180),
    (31, 30, 3, 0, 151),
    (40, 31, 4, 151, 249),
]


def raw_rows(time_offset_ms: int = 0) -> list[list[float]]:
    out = []
    y_ft = {vid: position_m(vid) / FT_TO_M for vid in VEHICLES}
    for vid, rows in schedule().items():
        v_fps = speed_mps(vid) / FT_TO_M
        length_ft = VEHICLES[vid][2]
        for f, lane, lead in rows:
            # Space_Headway: NGSIM's front-to-front distance; 0 when there is no leader
            headway_ft = y_ft[lead][f] - y_ft[vid][f] if lead else 0.0
            time_headway = headway_ft / v_fps[f] if lead else 9999.99
            out.append(
                [vid, f + 1000, len(rows), T0_MS + time_offset_ms + 100 * (f + 1000), 12.0 * lane - 6.0,
                 y_ft[vid][f], 6_042_000.0, 2_133_000.0 + y_ft[vid][f], length_ft, 6.0, 2, v_fps[f], 0.0, lane, lead,
                 0, headway_ft, time_headway]
            )  # fmt: skip
    return out


def write_csv(path: Path, rows: list[list[float]], location: str | None = None) -> Path:
    header = list(RAW_COLUMNS) + (["Location"] if location else [])
    with open(path, "w", encoding="utf-8") as f:
        f.write(",".join(header) + "\n")
        for r in rows:
            f.write(",".join(repr(float(x)) if isinstance(x, float) else str(x) for x in r))
            f.write(f",{location}\n" if location else "\n")
    return path


def write_txt(path: Path, rows: list[list[float]]) -> Path:
    """The header-less, whitespace-separated layout of NGSIM's trajectories-*.txt."""
    with open(path, "w", encoding="utf-8") as f:
        for r in rows:
            f.write("   ".join(repr(float(x)) if isinstance(x, float) else str(x) for x in r) + "\n")
    return path


def summary_of(e) -> tuple[int, int, int, int, int]:
    return (e.follower_id, e.leader_id, e.lane_id, e.first_frame - 1000, e.steps)


def summary(result) -> list[tuple[int, int, int, int, int]]:
    return sorted(summary_of(e) for e in result.events)


@pytest.fixture(scope="module")
def raw_csv(tmp_path_factory) -> Path:
    return write_csv(tmp_path_factory.mktemp("raw") / "trajectories.csv", raw_rows())


def test_exactly_the_expected_events(raw_csv):
    result = extract_file(raw_csv)
    assert summary(result) == sorted(EXPECTED)
    assert result.periods == 1 and result.duplicate_rows == 0
    assert result.rows == sum(len(r) for r in schedule().values())
    # the two short runs (10 s and 15.0 s) were candidates but were dropped
    assert result.candidates == len(EXPECTED) + 2


def test_si_values_come_from_the_right_rows(raw_csv):
    result = extract_file(raw_csv)
    by_pair = {(e.follower_id, e.leader_id, e.first_frame - 1000): e for e in result.events}
    for follower, leader, _, first, n in EXPECTED:
        e = by_pair[(follower, leader, first)]
        frames = np.arange(first, first + n)
        m = e.matrix
        assert m.shape == (n, 4)
        np.testing.assert_allclose(m[:, 1], speed_mps(follower)[frames], rtol=0, atol=1e-9)
        np.testing.assert_allclose(m[:, 3], speed_mps(leader)[frames], rtol=0, atol=1e-9)
        np.testing.assert_allclose(m[:, 2], m[:, 3] - m[:, 1], rtol=0, atol=1e-12)
        # default spacing: bumper-to-bumper gap = front-to-front headway minus the leader's length
        gap = position_m(leader)[frames] - position_m(follower)[frames] - VEHICLES[leader][2] * FT_TO_M
        np.testing.assert_allclose(m[:, 0], gap, rtol=0, atol=1e-9)
        assert e.duration_s == pytest.approx(n * DT_S)


def test_spacing_follows_the_paper_kinematics(raw_csv):
    """S(t+1) = S(t) + (dV(t) + dV(t+1)) / 2 dt: spacing and speeds are in the same units."""
    for e in extract_file(raw_csv).events:
        s, dv = e.matrix[:, 0], e.matrix[:, 2]
        np.testing.assert_allclose(np.diff(s), (dv[1:] + dv[:-1]) / 2 * DT_S, rtol=0, atol=1e-9)


def test_headway_mode_keeps_the_leader_length(raw_csv):
    headway = {(e.follower_id, e.first_frame): e.matrix for e in extract_file(raw_csv, spacing="headway").events}
    gap = {(e.follower_id, e.first_frame): e.matrix for e in extract_file(raw_csv).events}
    assert headway.keys() == gap.keys()
    for (follower, first), m in gap.items():
        leader = next(ld for f, ld, _, fr, _ in EXPECTED if f == follower and fr == first - 1000)
        np.testing.assert_allclose(headway[(follower, first)][:, 0] - m[:, 0], VEHICLES[leader][2] * FT_TO_M)
        np.testing.assert_array_equal(headway[(follower, first)][:, 1:], m[:, 1:])


def test_min_duration_is_a_strict_bound(raw_csv):
    table = read_raw_table(raw_csv)
    assert {e.steps for e in extract_events(table, min_duration_s=18.0).events} == {200, 195, 220, 249}
    # 150 frames = 15.0 s appears once 14.9 s is the bound, 100 frames (10 s) never
    lengths = sorted(e.steps for e in extract_events(table, min_duration_s=14.9).events)
    assert lengths == sorted([n for *_, n in EXPECTED] + [150])


def test_min_speed_ends_events_at_slow_frames(raw_csv):
    table = read_raw_table(raw_csv)
    assert summary(extract_events(table, min_speed_mps=5.0)) == sorted(EXPECTED)  # every speed is above 6 m/s
    assert extract_events(table, min_speed_mps=30.0).events == []
    floor = 9.0  # cuts the lane-2 followers (9.1 +- 0.8 m/s) into pieces, keeps lane 1 (10.1 +- 0.8)
    result = extract_events(table, min_speed_mps=floor, min_duration_s=1.0)
    assert {(e.follower_id, e.first_frame) for e in result.events} >= {(11, 1000), (11, 1205)}
    for e in result.events:
        assert e.matrix[:, 1].min() >= floor
        first, last = e.first_frame - 1000, e.first_frame - 1000 + e.steps - 1
        parent = next(x for x in EXPECTED if x[:2] == (e.follower_id, e.leader_id) and x[3] <= first < x[3] + x[4])
        v = speed_mps(e.follower_id)
        # maximal: the run stops only where the parent event stops or the speed drops below the floor
        assert first == parent[3] or v[first - 1] < floor
        assert last == parent[3] + parent[4] - 1 or v[last + 1] < floor
    assert any(e.follower_id == 21 and e.steps < 180 for e in result.events)


def test_headerless_whitespace_layout_gives_the_same_events(tmp_path, raw_csv):
    txt = write_txt(tmp_path / "trajectories-0400-0415.txt", raw_rows())
    a, b = extract_file(raw_csv), extract_file(txt)
    assert summary(a) == summary(b)
    for x, y in zip(a.events, b.events):
        np.testing.assert_array_equal(x.matrix, y.matrix)


def test_periods_are_kept_apart_and_duplicate_rows_dropped(tmp_path):
    # A second 15-minute period reuses the same vehicle ids and frame numbers an hour later.
    rows = raw_rows() + raw_rows(time_offset_ms=3_600_000) + raw_rows()[:50]
    result = extract_file(write_csv(tmp_path / "two_periods.csv", rows))
    assert result.periods == 2
    assert result.duplicate_rows == 50
    found = sorted((e.period, *summary_of(e)) for e in result.events)
    assert found == sorted((p, *x) for p in (0, 1) for x in EXPECTED)


def test_location_filter(tmp_path):
    path = tmp_path / "combined.csv"
    write_csv(path, raw_rows(), location="i-80")
    with open(path, "a", encoding="utf-8") as f:  # another location's vehicles, same ids
        for r in raw_rows(time_offset_ms=7 * 3_600_000)[:2000]:
            f.write(",".join(str(x) for x in r) + ",us-101\n")
    assert summary(extract_file(path, location="I-80")) == sorted(EXPECTED)
    assert extract_file(path, location="us-101").rows == 2000
    with pytest.raises(EventDataError, match="no trajectory rows with Location lankershim"):
        extract_file(path, location="lankershim")


def test_bad_input_names_the_file_and_line(tmp_path):
    with pytest.raises(EventDataError, match="no such file"):
        extract_file(tmp_path / "missing.csv")
    short = tmp_path / "short.csv"
    short.write_text("Vehicle_ID,Frame_ID,v_Vel\n1,2,3\n")
    with pytest.raises(EventDataError, match=r"short.csv: missing column\(s\) Lane_ID, Preceding"):
        extract_file(short)
    bad = write_csv(tmp_path / "bad.csv", raw_rows()[:3])
    text = bad.read_text().splitlines()
    text[2] = "ten" + text[2][text[2].index(","):]  # Vehicle_ID of the second row
    bad.write_text("\n".join(text) + "\n")
    with pytest.raises(EventDataError, match="bad.csv: line 3: a non-numeric value"):
        extract_file(bad)


def test_extracted_events_pass_validation_via_the_tidy_table(tmp_path, raw_csv):
    from runtime.data.events import write_tidy

    events = extract_file(raw_csv).events
    out = write_tidy([e.matrix for e in events], tmp_path / "events.csv")
    loaded = load_events([out])
    assert len(loaded) == len(EXPECTED)
    for e, back in zip(events, loaded):
        np.testing.assert_array_equal(e.matrix, back.matrix)


def test_chunked_reading_gives_the_same_table(raw_csv, monkeypatch):
    import runtime.data.extract as extract

    whole = read_raw_table(raw_csv)
    monkeypatch.setattr(extract, "CHUNK_ROWS", 7)  # many chunks and a ragged last one
    chunked = read_raw_table(raw_csv)
    assert whole.keys() == chunked.keys()
    for k in whole:
        np.testing.assert_array_equal(whole[k], chunked[k])
