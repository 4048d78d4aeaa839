"""`cf-sweep` refuses a bad sweep file or option with one line naming the key, exit 2, before Ray starts."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import pytest

try:
    import yaml
except ImportError:
    from tests.conftest import skip_or_fail_in_ci

    skip_or_fail_in_ci("PyYAML (the sweep extra) is not installed", allow_module_level=True)

from train.sweep import cli as sweep_cli  # noqa: E402

from train.sweep import config as sweep_config

from train.sweep import tune as sweep_tune

TINY = Path(__file__).resolve().parents[3] / "examples" / "sweep-tiny.yaml"


@pytest.fixture
def tiny() -> dict:
    return yaml.safe_load(TINY.read_text())


@pytest.fixture(autouse=True)
def ray_must_not_start(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("Ray was started for a bad sweep")

    monkeypatch.setattr(sweep_tune, "start_ray", refuse)


def _refused(tmp_path, capsys, body, *extra: str) -> str:
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(body if isinstance(body, str) else yaml.safe_dump(body))
    rc = sweep_cli.main(["--config", str(cfg), "--out", str(tmp_path / "out"), *extra])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert not (tmp_path / "out").exists()
    return err[0]


def _with(body: dict, path: str, value) -> dict:
    body = copy.deepcopy(body)
    *parents, last = path.split(".")
    node = body
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
    return body


@pytest.mark.parametrize("path, value, key, words", [
    ("learning_rate", 0.1, "learning_rate", "unknown key"),
    ("space.actor_lrr", [1e-4], "space.actor_lrr", "unknown key"),
    ("space.actor_lr", {"uniform": [1e-3]}, "space.actor_lr", "[low, high]"),
    ("space.actor_lr", {"loguniform": [1e-3, 1e-4]}, "space.actor_lr", "low < high"),
    ("space.actor_lr", {"loguniform": [0.0, 1e-3]}, "space.actor_lr", "low > 0"),
    ("space.actor_lr", {"normal": [0, 1]}, "space.actor_lr", "unknown form"),
    ("space.actor_lr", {"uniform": [1e-5, 1e-3]}, "space.actor_lr", "cannot be gridded"),
    ("space.batch_size", [32, "x"], "space.batch_size[1]", "integer"),
    ("space.actor_lr", [], "space.actor_lr", "at least one value"),
    ("space.actor_lr", 0.001, "space.actor_lr", "must be a list"),
    ("space.personality", ["calm"], "space.personality[0]", "not available"),
    ("space.preset", ["fastest"], "space.preset[0]", "unknown preset"),
    ("fixed.select_on", "train", "fixed.select_on", "validation"),
    ("fixed.episodes", 0.5, "fixed.episodes", "integer"),
    ("fixed.actor_lr", 1e-3, "fixed.actor_lr", "also swept"),
    ("search.algorithm", "bayes", "search.algorithm", "unknown algorithm"),
    ("search.scheduler", "pbt", "search.scheduler", "unknown scheduler"),
    ("search.num_samples", 0, "search.num_samples", ">= 1"),
    ("resources.gpus_per_trial", 1.5, "resources.gpus_per_trial", "fraction"),
    ("max_events", 2, "max_events", ">= 5"),
    ("events", ["missing.csv"], "events", "no such event file"),
])
def test_a_bad_key_is_one_line_naming_it(tmp_path, capsys, tiny, path, value, key, words):
    line = _refused(tmp_path, capsys, _with(tiny, path, value))
    assert line.startswith("cf-sweep: error: ") and f"{key}: " in line and words in line, line


def test_ranges_under_random_search_are_accepted_and_mapped_to_tune(tiny):
    body = _with(_with(tiny, "search.algorithm", "random"), "space.actor_lr", {"loguniform": [1e-5, 1e-3]})
    body["space"]["batch_size"] = {"choice": [32, 64]}
    body["space"]["seed"] = {"grid": [1, 2, 3]}
    body["search"]["num_samples"] = 2
    cfg = sweep_config.parse(body, TINY.parent)
    assert cfg.swept_hyperparameters == ("actor_lr", "batch_size")
    assert [p.kind for p in cfg.space] == ["grid", "loguniform", "list", "choice"]
    assert sweep_tune.expected_trials(cfg) == 6  # the seeds' grid times 2 samples


def test_invalid_yaml_names_the_file(tmp_path, capsys):
    line = _refused(tmp_path, capsys, "space: [unclosed\n")
    assert "sweep.yaml" in line and "YAML" in line


def test_missing_config_file_names_it(tmp_path, capsys):
    rc = sweep_cli.main(["--config", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nope.yaml" in err[0]


@pytest.mark.parametrize("extra, key", [
    (["--max-concurrent", "0"], "--max-concurrent"),
    (["--cpus-per-trial", "0"], "--cpus-per-trial"),
    (["--address", "auto", "--num-cpus", "2"], "--num-cpus"),
    (["--object-store-mb", "10"], "--object-store-mb"),
])
def test_bad_options_name_the_option(tmp_path, capsys, tiny, extra, key):
    line = _refused(tmp_path, capsys, tiny, *extra)
    assert f"{key}: " in line, line


def test_a_folder_holding_another_sweep_is_refused(tmp_path, capsys, tiny):
    cfg = tmp_path / "sweep.yaml"
    cfg.write_text(yaml.safe_dump(tiny))
    out = tmp_path / "out"
    out.mkdir()
    other = sweep_config.parse(_with(tiny, "fixed.episodes", 3), TINY.parent)
    (out / sweep_cli.SWEEP_FILE).write_text(json.dumps({"config": other.canonical}))
    rc = sweep_cli.main(["--config", str(cfg), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "another sweep" in err[0] and "fixed" in err[0], err


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        sweep_cli.main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--config", "--out", "--address", "--max-concurrent", "--cpus-per-trial", "--gpus-per-trial",
                "--num-cpus", "--object-store-mb", "--no-progress"):
        assert opt in text
