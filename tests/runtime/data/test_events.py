"""Event loaders (.mat, .npy, tidy CSV / Parquet), validation and de-duplication."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from runtime.data.events import (
    COLUMNS,
    TIDY_COLUMNS,
    Event,
    EventDataError,
    event_hash,
    load_event_file,
    load_events,
    validate_event,
    write_tidy,
)
from runtime.data.ngsim import DISTINCT_EVENTS, NGSIM_FILES


def make_event(steps: int, seed: int) -> np.ndarray:
    """A valid (T, 4) event: speeds >= 0, relative = leader - follower, spacing by the trapezoid rule."""
    rng = np.random.default_rng(seed)
    follower = np.clip(12.0 + np.cumsum(rng.normal(0, 0.05, steps)), 0.0, None)
    leader = np.clip(12.5 + np.cumsum(rng.normal(0, 0.05, steps)), 0.0, None)
    rel = leader - follower
    spacing = 20.0 + np.concatenate([[0.0], np.cumsum(0.05 * (rel[:-1] + rel[1:]))])
    return np.column_stack([spacing, follower, rel, leader])


@pytest.fixture()
def events() -> list[np.ndarray]:
    return [make_event(151 + 7 * i, seed=i) for i in range(5)]


def cell_array(mats: list[np.ndarray]) -> np.ndarray:
    cells = np.empty((len(mats), 1), dtype=object)
    for i, m in enumerate(mats):
        cells[i, 0] = m
    return cells


def object_array(mats: list[np.ndarray]) -> np.ndarray:
    arr = np.empty(len(mats), dtype=object)
    for i, m in enumerate(mats):
        arr[i] = m
    return arr


def test_mat_variable_is_found_not_named(tmp_path, events):
    path = tmp_path / "mine.mat"
    scipy.io.savemat(path, {"myCarFollowingEvents": cell_array(events), "note": np.array([1.0, 2.0])})
    loaded = load_event_file(path)
    assert len(loaded) == len(events)
    for e, m in zip(loaded, events):
        np.testing.assert_array_equal(e.matrix, m)
        assert e.hash == event_hash(m)
    assert [e.index for e in loaded] == list(range(len(events)))
    assert loaded[0].source == "mine.mat"


def test_mat_picks_the_event_cell_array_beside_another_cell_array(tmp_path, events):
    names = np.empty((2, 1), dtype=object)
    names[0, 0], names[1, 0] = "a", "b"
    path = tmp_path / "two_cells.mat"
    scipy.io.savemat(path, {"labels": names, "data": cell_array(events)})
    assert len(load_event_file(path)) == len(events)


def test_mat_without_a_cell_array_is_refused(tmp_path):
    path = tmp_path / "plain.mat"
    scipy.io.savemat(path, {"x": np.zeros((3, 4))})
    with pytest.raises(EventDataError, match=r"plain\.mat.*cell array"):
        load_event_file(path)


def test_npy_object_array(tmp_path, events):
    path = tmp_path / "events.npy"
    np.save(path, object_array(events), allow_pickle=True)
    loaded = load_event_file(path)
    assert [e.hash for e in loaded] == [event_hash(m) for m in events]


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_tidy_round_trip(tmp_path, events, suffix):
    path = write_tidy(events, tmp_path / f"events{suffix}")
    assert not list(tmp_path.glob(".*.tmp"))
    loaded = load_event_file(path)
    assert [e.hash for e in loaded] == [event_hash(m) for m in events]  # bit-exact values
    if suffix == ".csv":
        header = path.read_text().splitlines()[0]
        assert header.split(",") == list(TIDY_COLUMNS)


def test_tidy_rows_may_come_in_any_order(tmp_path, events):
    path = write_tidy(events[:3], tmp_path / "events.csv")
    header, *rows = path.read_text().splitlines()
    rng = np.random.default_rng(0)
    shuffled = [rows[i] for i in rng.permutation(len(rows))]
    path.write_text("\n".join([header, *shuffled]) + "\n")
    loaded = load_event_file(path)
    first_seen = []  # events come in the order their event_id first appears
    for r in shuffled:
        eid = int(r.split(",")[0])
        if eid not in first_seen:
            first_seen.append(eid)
    assert [e.hash for e in loaded] == [event_hash(events[i]) for i in first_seen]


def test_tidy_missing_column_is_named(tmp_path):
    path = tmp_path / "bad.csv"
    path.write_text("event_id,step,spacing_m,follower_speed_mps,leader_speed_mps\n0,0,1,1,1\n")
    with pytest.raises(EventDataError, match=r"bad\.csv.*relative_speed_mps"):
        load_event_file(path)


def test_tidy_step_gap_names_file_and_event(tmp_path, events):
    path = write_tidy(events[:2], tmp_path / "gap.csv")
    lines = path.read_text().splitlines()
    victim = next(i for i, line in enumerate(lines) if line.startswith("1,5,"))
    del lines[victim]
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(EventDataError, match=r"gap\.csv: event 1 .*steps are not 0\.\.T-1"):
        load_event_file(path)


def _bad(kind: str, m: np.ndarray) -> object:
    m = m.copy()
    if kind == "shape":
        return m[:, :3]
    if kind == "short":
        return m[:1]
    if kind == "nan":
        m[10, 0] = np.nan
        return m
    if kind == "negative speed":
        m[4, 1] = -0.5
        m[4, 2] = m[4, 3] - m[4, 1]
        return m
    if kind == "relative speed sign":
        m[:, 2] = -m[:, 2]
        return m
    raise AssertionError(kind)


BAD_KINDS = {
    "shape": r"shape \(\d+, 3\)",
    "short": r"1 step\(s\), need at least 2",
    "nan": "non-finite value at step 10",
    "negative speed": "negative follower_speed_mps",
    "relative speed sign": "relative speed is not leader minus follower",
}


def _write_tidy_unchecked(mats: list[np.ndarray], path) -> None:
    """The tidy table written by hand, without write_tidy's validation, in event order."""
    ids = np.concatenate([np.full(len(m), i) for i, m in enumerate(mats)])
    steps = np.concatenate([np.arange(len(m)) for m in mats])
    values = np.concatenate(mats)
    if path.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table({"event_id": ids, "step": steps, **{c: values[:, j] for j, c in enumerate(COLUMNS)}}),
                       path)
    else:
        lines = [",".join(TIDY_COLUMNS)]
        lines += [f"{i},{t}," + ",".join(repr(float(x)) for x in row) for i, t, row in zip(ids, steps, values)]
        path.write_text("\n".join(lines) + "\n")


CASES = [(suffix, kind) for suffix in (".mat", ".npy", ".csv", ".parquet") for kind in sorted(BAD_KINDS)
         if not (suffix in (".csv", ".parquet") and kind == "shape")]  # a tidy table always has 4 value columns


@pytest.mark.parametrize(("suffix", "kind"), CASES)
def test_bad_event_names_file_and_index_and_loads_nothing(tmp_path, events, kind, suffix):
    mats: list[object] = list(events)
    mats[3] = _bad(kind, events[3])
    path = tmp_path / f"broken{suffix}"
    if suffix == ".mat":
        scipy.io.savemat(path, {"ev": cell_array(mats)})  # type: ignore[arg-type]
    elif suffix == ".npy":
        np.save(path, object_array(mats), allow_pickle=True)  # type: ignore[arg-type]
    else:
        _write_tidy_unchecked(mats, path)  # type: ignore[arg-type]
    good = tmp_path / "good.npy"
    np.save(good, object_array(events[:2]), allow_pickle=True)
    with pytest.raises(EventDataError, match=rf"broken\{suffix}: event 3.*{BAD_KINDS[kind]}"):
        load_events([good, path])  # the good file before it must not come back half-loaded


def test_file_level_errors_name_the_file(tmp_path):
    with pytest.raises(EventDataError, match=r"nothere\.npy: no such file"):
        load_event_file(tmp_path / "nothere.npy")
    with pytest.raises(EventDataError, match=r"x\.txt: unknown event file type"):
        load_event_file(tmp_path / "x.txt")
    junk = tmp_path / "junk.mat"
    junk.write_bytes(b"not a mat file at all")
    with pytest.raises(EventDataError, match=r"junk\.mat: not a readable"):
        load_event_file(junk)
    empty = tmp_path / "empty.csv"
    empty.write_text(",".join(TIDY_COLUMNS) + "\n")
    with pytest.raises(EventDataError, match=r"empty\.csv: holds no events"):
        load_event_file(empty)


def test_write_tidy_refuses_invalid_events_and_leaves_nothing(tmp_path, events):
    bad = events[1].copy()
    bad[:, 2] *= -1
    target = tmp_path / "out.csv"
    with pytest.raises(EventDataError, match=r"out\.csv \(writing\): event 1"):
        write_tidy([events[0], bad], target)
    assert list(tmp_path.iterdir()) == []


def test_duplicates_are_removed_across_files(tmp_path, events):
    a, b = tmp_path / "a.npy", tmp_path / "b.csv"
    np.save(a, object_array(events[:3]), allow_pickle=True)
    write_tidy(events[2:], b)  # event 2 is in both
    es = load_events([a, b])
    assert len(es) == 5 and es.duplicates_removed == 1
    assert es.per_file == {str(a): 3, str(b): 3}
    assert es.hashes == [event_hash(m) for m in events]
    assert es.total_steps == sum(len(m) for m in events)


def test_event_identity_and_read_only_matrix(events):
    m = events[0].copy()
    e = Event(m, "x", 0)
    m[0, 0] = 999.0  # the caller's array changing does not change the event
    assert e.hash == event_hash(events[0])
    with pytest.raises(ValueError):
        e.matrix[0, 0] = 1.0
    assert e == Event(events[0], "x", 0) and len({e, Event(events[0], "x", 0)}) == 1
    assert e.steps == len(events[0])
    np.testing.assert_array_equal(e.relative_speed_mps, e.leader_speed_mps - e.follower_speed_mps)


def test_validate_accepts_a_good_event(events):
    out = validate_event(events[0].tolist(), "f", 0)
    assert out.dtype == np.float64 and out.shape == events[0].shape


@pytest.mark.ngsim
def test_shared_files_557_distinct_events_47_duplicates(ngsim_files, ngsim_events):
    per_file = {f.name: f.events for f in NGSIM_FILES}
    assert {p.rsplit("/", 1)[-1]: n for p, n in ngsim_events.per_file.items()} == per_file
    assert sum(per_file.values()) == 604
    assert len(ngsim_events) == DISTINCT_EVENTS == 557
    assert ngsim_events.duplicates_removed == 47
    assert len(set(ngsim_events.hashes)) == 557
    steps = [e.steps for e in ngsim_events]
    assert min(steps) >= 151 and max(steps) <= 560  # 15 s .. 56 s at 10 Hz (SOURCES.md)
    # the order does not matter for which events are distinct
    reverse = load_events(list(reversed(ngsim_files)))
    assert set(reverse.hashes) == set(ngsim_events.hashes) and reverse.duplicates_removed == 47


@pytest.mark.ngsim
def test_shared_mat_round_trips_through_the_tidy_table(tmp_path, ngsim_events):
    path = write_tidy(ngsim_events.events[:40], tmp_path / "ngsim.parquet")
    assert [e.hash for e in load_event_file(path)] == ngsim_events.hashes[:40]
