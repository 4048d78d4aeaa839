"""`cf-train` in-process: help generated from the config, a tiny population run, its run
folder, resume, and clear errors."""

from __future__ import annotations

import csv
import dataclasses
import json
import re

import pytest
import torch

from runtime.data.events import write_tidy
from train.rl import checkpoint, cli
from train.rl.config import PRESETS, STRUCTURAL, TrainConfig, field_docs

torch.set_num_threads(1)


def _help(capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    return " ".join(capsys.readouterr().out.split())


def test_help_is_generated_from_the_config_docstrings(capsys):
    """Every TrainConfig field is an option whose help is the field's docstring and the presets'
    values, so the help cannot drift from train/rl/config.py."""
    text = _help(capsys)
    fields = dataclasses.fields(TrainConfig)
    assert set(field_docs()) == {f.name for f in fields}
    for f in fields:
        flag = "--" + f.name.replace("_", "-")
        assert flag in text, flag
        doc = " ".join(field_docs()[f.name].split())
        assert doc in text, f.name
        value = getattr(PRESETS["paper"], f.name)
        shown = " ".join(map(str, value)) if isinstance(value, tuple) else str(value)
        assert re.search(re.escape(doc) + r" \[[^]]*paper " + re.escape(shown), text), f.name
    for name in STRUCTURAL:
        assert re.search(re.escape(" ".join(field_docs()[name].split())) + r" \[one value for all agents", text)
    for opt in ("--preset", "--out", "--events", "--split", "--device", "--resume", "--no-progress"):
        assert opt in text
    # a value that differs between presets is named with its preset
    assert "fast 0.0001" in text and "td3 True" in text


def test_missing_event_file_is_one_clear_line(tmp_path, capsys):
    rc = cli.main(["--out", str(tmp_path / "run"), "--events", str(tmp_path / "nope.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nope.csv" in err[0]


def test_an_out_that_is_a_file_is_one_clear_line(tmp_path, capsys):
    (tmp_path / "taken").write_text("not a folder")
    assert cli.main(["--out", str(tmp_path / "taken"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.strip() == f"cf-train: error: --out: {tmp_path / 'taken'}: is not a folder"


def test_resume_without_a_run_is_refused(tmp_path, capsys):
    rc = cli.main(["--out", str(tmp_path / "empty"), "--resume"])
    assert rc == 2 and "nothing to resume" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "message"), [
    (["--episodes", "0"], "episodes"),
    (["--personality", "sporty"], "personality must be one of"),
    (["--preset", "fast", "--select-on", "test"], "paper's protocol"),
    (["--actor-lr", "-1"], "learning rates must be > 0"),
])
def test_bad_values_are_one_clear_line(tmp_path, capsys, args, message):
    rc = cli.main(["--out", str(tmp_path / "r"), *args])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err


def test_a_structural_field_takes_one_value(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--out", str(tmp_path / "r"), "--n-envs", "1", "2"])
    assert exc.value.code == 2


@pytest.mark.ngsim
def test_tiny_population_run_then_resume(ngsim_events, tmp_path, capsys):
    events_file = write_tidy(list(ngsim_events)[:14], tmp_path / "events.csv")
    out = tmp_path / "run"
    args = ["--preset", "fast", "--out", str(out), "--events", str(events_file), "--episodes", "1", "--n-envs", "2",
            "--evals-per-episode", "2", "--replay-size", "2000", "--seed", "7", "8", "--personality", "paper",
            "standard", "--no-progress"]
    assert cli.main(args) == 0
    population = json.loads((out / "population.json").read_text())
    names = [a["name"] for a in population["agents"]]
    assert names == ["paper-seed7", "paper-seed8", "standard-seed7", "standard-seed8"]
    cfg = json.loads((out / "agents" / "standard-seed8" / "config.json").read_text())
    assert cfg["seed"] == 8 and cfg["personality"] == "standard" and cfg["obs_scale"] == [10.0, 5.0, 1.0]
    split = json.loads((out / "split.json").read_text())
    # the shipped NGSIM split covers these events; the run's split.json lists just the 14 used
    assert set(split["train"]) | set(split["validation"]) | set(split["test"]) == \
        {e.hash for e in list(ngsim_events)[:14]}
    assert json.loads((out / "run.json").read_text())["event_files"] == [str(events_file.resolve())]
    err = capsys.readouterr().err
    assert "test split" in err and "humans" in err and "default bar:" in err and "personality bar:" in err
    assert re.search(r"standard-seed8 .* personality (met|NOT met)", err)
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["agents"]) == set(names) and summary["human_test"]["collisions"] == 0
    # the run folder refuses a second fresh run, and resumes to more episodes
    assert cli.main(args) == 2
    assert "already holds a run" in capsys.readouterr().err
    assert cli.main(["--out", str(out), "--resume", "--episodes", "2", "--no-progress"]) == 0
    with open(out / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["agent"], r["episode"], r["eval"]) for r in rows[:4]] == [(n, "1", "1") for n in names]
    assert len(rows) == 4 * 2 * 2 and all(r["val_events"] == rows[0]["val_events"] for r in rows)
    assert json.loads((out / "agents" / "paper-seed7" / "config.json").read_text())["episodes"] == 2
    ckpt = torch.load(out / "agents" / "paper-seed7" / "best.pt", weights_only=True)
    assert set(ckpt) >= {"actor", "critic", "config", "episode", "metrics", "agent"}
    assert set(ckpt["actor"]) == {"obs_offset", "obs_scale", "body.0.weight", "body.0.bias", "body.2.weight",
                                  "body.2.bias"}
    actor = checkpoint.load_actor(out / "agents" / "paper-seed7" / "best.pt")
    assert torch.equal(actor.obs_offset, torch.tensor([15.0, 9.0, 0.0]))
    # a torn state.pt is one line naming it, never a traceback
    (out / "state.pt").write_bytes((out / "state.pt").read_bytes()[:1000])
    capsys.readouterr()
    assert cli.main(["--out", str(out), "--resume", "--episodes", "3", "--no-progress"]) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert last.startswith("cf-train: error: ") and "state.pt" in last and "Traceback" not in err


def test_several_presets_make_one_population_when_their_shapes_agree(tmp_path, capsys):
    from train.rl.config import preset
    from train.rl.population import Population

    pop = Population.grid({"fast": preset("fast"), "long-horizon": preset("long-horizon")}, {"seed": [1, 2]})
    assert pop.names == ("fast-seed1", "fast-seed2", "long-horizon-seed1", "long-horizon-seed2")
    assert pop.presets == ("fast", "fast", "long-horizon", "long-horizon") and pop.configs[2].gamma == 0.995
    assert Population.from_json(pop.to_json()) == pop
    rc = cli.main(["--preset", "fast", "td3", "--out", str(tmp_path / "r")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "twin_critics must be the same for every agent" in err[0]
