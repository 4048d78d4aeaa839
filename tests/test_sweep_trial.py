"""The sweep's adapter to the trainer (``train.sweep_trial``), without Ray: the three-way split,
validation metrics reported per evaluation, the test split scored once, and a trial folder that
is never trained twice."""

from __future__ import annotations

import json

import pytest
import torch

from train import ddpg, sweep_trial

torch.set_num_threads(1)
PARAMS = {"preset": "fast", "personality": "paper", "seed": 1, "episodes": 1, "evals_per_episode": 2, "n_envs": 4,
          "replay_size": 5000}


@pytest.fixture(scope="module")
def data(ngsim_files, tmp_path_factory):
    return sweep_trial.prepare_data(ngsim_files, 24, tmp_path_factory.mktemp("data") / "events.parquet")


def test_the_split_is_three_disjoint_parts_of_the_events(data, ngsim_events):
    parts = [{e.hash for e in part} for part in (data.train, data.validation, data.test)]
    assert all(parts) and not (parts[0] & parts[1] or parts[0] & parts[2] or parts[1] & parts[2])
    assert set().union(*parts) == {e.hash for e in list(ngsim_events)[:24]}
    # the shipped split's test events stay test events; validation comes out of its train part
    assert set(data.split.test) == parts[2] and set(data.split.train) == parts[0] | parts[1]


def test_a_trial_reports_validation_and_scores_test_once(data, tmp_path):
    reports: list[dict] = []
    run_dir = tmp_path / "trial_0000"
    final = sweep_trial.run_trial(PARAMS, data, run_dir, reports.append)
    assert [r["evaluation"] for r in reports] == [1, 2]
    assert final["status"] == "finished" and final["evaluations"] == 2 and final["seed"] == 1
    # val_* are the selected model's scores on the validation events, test_* on the test events
    actor = ddpg.load_actor(sweep_trial.export_inputs(run_dir)[0])
    val = ddpg.evaluate(actor, list(data.validation))
    test = ddpg.evaluate(actor, list(data.test))
    assert final["val_mean_step_reward"] == val["mean_step_reward"]
    assert final["test_mean_step_reward"] == test["mean_step_reward"] and final["collisions"] == test["collisions"]
    assert reports[-1]["val_mean_step_reward"] == final["val_mean_step_reward"]
    assert json.loads((run_dir / "config.json").read_text())["select_on"] == "validation"
    assert [p for p, _ in sweep_trial.history(run_dir)] == [0.5, 1.0]

    # the same trial again (Tune restarting it after a driver was killed): no training
    again = sweep_trial.run_trial(PARAMS, data, run_dir, reports.append)
    assert again == final and len(reports) == 2
    assert [a["event"] for a in sweep_trial.attempts(run_dir)] == ["start", "end", "already-finished"]

    # a trial of the same name with other parameters never resumes this one's folder
    other = sweep_trial.run_trial({**PARAMS, "seed": 2}, data, run_dir, reports.append)
    assert other["seed"] == 2 and [a["event"] for a in sweep_trial.attempts(run_dir)] == ["start", "end"]
    assert json.loads((tmp_path / "trial_0000.discarded-1" / sweep_trial.FINAL_FILE).read_text()) == final
