"""`cf-data info|split|convert|extract` run in-process on the real shared NGSIM files."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from runtime.data.cli import main
from runtime.data.events import load_events
from runtime.data.split import DEFAULT_SPLIT_FILE, load_split

try:  # the raw-table fixture lives with the extraction tests (tests/ is on sys.path under pytest)
    from tests.runtime.data.test_extract import EXPECTED, raw_rows, write_csv
except ImportError:  # tests/ made a package
    from tests.runtime.data.test_extract import EXPECTED, raw_rows, write_csv


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_info_on_the_shared_data(capsys, ngsim_files):
    rc, out, err = run(capsys, "info", "--events", *map(str, ngsim_files))
    assert rc == 0, err
    assert "events: 557 distinct" in out
    assert "duplicates removed: 47" in out
    assert re.search(r"testSet\.mat: 403 events", out) and re.search(r"val_NGSIM\.npy: 201 events", out)
    assert "split: 334 train / 84 validation / 139 test (seed 0" in out
    steps = sum(e.steps for e in load_events(ngsim_files))
    assert f"steps: {steps} " in out
    assert re.search(r"duration: 15\.1 \.\. \d+\.\d s", out)


def test_info_defaults_to_the_data_folder(capsys, ngsim_files, monkeypatch):
    monkeypatch.setenv("CF_DATA_DIR", str(ngsim_files[0].parent))
    rc, out, _ = run(capsys, "info")
    assert rc == 0 and "events: 557 distinct" in out


def test_missing_default_data_is_one_clear_error(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("CF_DATA_DIR", str(tmp_path))
    rc, out, err = run(capsys, "info")
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "cf-data download" in err and str(tmp_path) in err


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_convert_round_trips(capsys, tmp_path, ngsim_files, ngsim_events, suffix):
    out_file = tmp_path / f"events{suffix}"
    rc, out, err = run(capsys, "convert", *map(str, ngsim_files), "--out", str(out_file))
    assert rc == 0, err
    assert "wrote 557 events" in out and "47 duplicates removed" in out
    back = load_events([out_file])
    assert len(back) == len(ngsim_events) and back.duplicates_removed == 0
    assert back.hashes == ngsim_events.hashes  # same values, bit for bit, same order
    for a, b in zip(back, ngsim_events):
        np.testing.assert_array_equal(a.matrix, b.matrix)
    assert [p.name for p in tmp_path.iterdir()] == [out_file.name]  # no temp file left


def test_split_writes_a_loadable_file(capsys, tmp_path, ngsim_files, ngsim_events):
    out_file = tmp_path / "split.json"
    rc, out, err = run(capsys, "split", "--events", *map(str, ngsim_files), "--seed", "0", "--out", str(out_file))
    assert rc == 0, err
    split = load_split(out_file)
    assert (len(split.train), len(split.validation), len(split.test)) == (334, 84, 139)
    assert set(split.train) | set(split.validation) | set(split.test) == set(ngsim_events.hashes)
    assert json.loads(out_file.read_text())["seed"] == 0
    assert split.sha256 == load_split(DEFAULT_SPLIT_FILE).sha256  # seed 0 remakes the shipped split
    # a different seed gives a different split of the same sizes, reported by info --split
    other = tmp_path / "split7.json"
    assert run(capsys, "split", "--events", *map(str, ngsim_files), "--seed", "7", "--out", str(other))[0] == 0
    assert set(load_split(other).train) != set(split.train)
    rc, out, _ = run(capsys, "info", "--events", *map(str, ngsim_files), "--split", str(other))
    assert rc == 0 and "split: 334 train / 84 validation / 139 test (seed 7" in out


def test_extract_writes_the_tidy_table(capsys, tmp_path):
    raw = write_csv(tmp_path / "raw.csv", raw_rows())
    out_file = tmp_path / "events.parquet"
    rc, out, err = run(capsys, "extract", str(raw), "--out", str(out_file))
    assert rc == 0, err
    assert f"wrote {len(EXPECTED)} events" in out
    back = load_events([out_file])
    assert sorted(e.steps for e in back) == sorted(n for *_, n in EXPECTED)
    rc, out, err = run(capsys, "extract", str(raw), "--out", str(tmp_path / "none.csv"), "--min-duration-s", "60")
    assert rc == 2 and "no car-following events longer than 60 s" in err
    assert not (tmp_path / "none.csv").exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["info", "--events", "{tmp}/missing.npy"], "missing.npy: no such file"),
        (["info", "--events", "{tmp}/events.txt"], "events.txt: unknown event file type"),
        (["convert", "{tmp}/missing.mat", "--out", "{tmp}/x.csv"], "missing.mat: no such file"),
        (["convert", "{tmp}/missing.mat", "--out", "{tmp}/x.json"], "--out {tmp}/x.json: the tidy table is written as"),
        (["extract", "{tmp}/raw.txt", "--out", "{tmp}/x.csv"], "raw.txt: no such file"),
        (["split", "--events", "{tmp}/missing.csv", "--out", "{tmp}/s.json"], "missing.csv: no such file"),
    ],
)
def test_bad_input_is_one_line_exit_2(capsys, tmp_path, argv, message):
    (tmp_path / "events.txt").write_text("not events\n")
    rc, out, err = run(capsys, *[a.format(tmp=tmp_path) for a in argv])
    assert rc == 2
    assert err.count("\n") == 1 and err.startswith(f"cf-data {argv[0]}: error: ")
    assert message.format(tmp=tmp_path) in err
    assert not (tmp_path / "x.csv").exists() and not (tmp_path / "s.json").exists()


def test_usage_errors_and_help(capsys):
    assert main([]) == 2
    assert main(["convert", "a.npy"]) == 2  # --out is required
    assert "--out" in capsys.readouterr().err
    assert main(["convert", "--help"]) == 0
    assert "must not be committed" in capsys.readouterr().out
