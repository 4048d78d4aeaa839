"""`cf-train` in-process: a tiny run, its run folder, resume, and clear errors."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from runtime.data.events import write_tidy
from train import cli, ddpg

torch.set_num_threads(1)


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--preset", "--out", "--events", "--split", "--seed", "--episodes", "--n-envs", "--resume"):
        assert opt in text


def test_missing_event_file_is_one_clear_line(tmp_path, capsys):
    rc = cli.main(["--out", str(tmp_path / "run"), "--events", str(tmp_path / "nope.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nope.csv" in err[0]


def test_resume_without_a_run_is_refused(tmp_path, capsys):
    rc = cli.main(["--out", str(tmp_path / "empty"), "--resume"])
    assert rc == 2 and "nothing to resume" in capsys.readouterr().err


def test_bad_episodes_is_refused(tmp_path, capsys):
    rc = cli.main(["--out", str(tmp_path / "r"), "--episodes", "0"])
    assert rc == 2 and "--episodes" in capsys.readouterr().err


@pytest.mark.ngsim
def test_tiny_cli_run_then_resume(ngsim_events, tmp_path, capsys):
    events_file = write_tidy(list(ngsim_events)[:20], tmp_path / "events.csv")
    out = tmp_path / "run"
    args = ["--preset", "fast", "--out", str(out), "--events", str(events_file), "--episodes", "1", "--n-envs", "4",
            "--seed", "7", "--no-progress"]
    assert cli.main(args) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["seed"] == 7 and cfg["n_envs"] == 4 and cfg["obs_scale"] == [10.0, 5.0, 1.0]
    split = json.loads((out / "split.json").read_text())
    # the shipped NGSIM split covers these events; the run's split.json lists just the 20 used
    assert set(split["train"]) | set(split["test"]) == {e.hash for e in list(ngsim_events)[:20]}
    assert json.loads((out / "run.json").read_text())["event_files"] == [str(events_file.resolve())]
    err = capsys.readouterr().err
    assert "selected" in err and "humans" in err and "|jerk| p99" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["human_test"]["collisions"] == 0 and summary["best"]["episode"] == 1
    # the run folder refuses a second fresh run, and resumes to more episodes
    assert cli.main(args) == 2
    assert cli.main(["--out", str(out), "--resume", "--episodes", "2", "--no-progress"]) == 0
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["episode"], r["eval"]) for r in rows] == [(str(e), str(k)) for e in (1, 2) for k in range(1, 9)]
    n_test = sum(e.hash in set(split["test"]) for e in list(ngsim_events)[:20])
    assert all(int(r["test_events"]) == n_test for r in rows)
    ckpt = torch.load(out / "best.pt", weights_only=True)
    assert set(ckpt) >= {"actor", "critic", "config", "episode", "metrics"}
    assert set(ckpt["actor"]) == {"obs_offset", "obs_scale", "body.0.weight", "body.0.bias", "body.2.weight",
                                  "body.2.bias"}
    actor = ddpg.load_actor(out / "best.pt")
    assert torch.equal(actor.obs_offset, torch.tensor([15.0, 9.0, 0.0]))
