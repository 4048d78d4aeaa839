"""The sweep's adapter to the trainer (``train.sweep.trial``), without Ray: the three-way split,
validation metrics reported per evaluation, the test split scored once, and a trial folder that
is never trained twice."""

from __future__ import annotations

import json

import pytest
import torch

from runtime.scoring.metrics import score
from runtime.simulation import rollout
from train.rl import checkpoint
from train.sweep import trial as sweep_trial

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
    # the shipped 60/15/25 split's parts, as cf-train uses them
    assert (set(data.split.train), set(data.split.validation), set(data.split.test)) == tuple(parts)


def test_a_trial_reports_validation_and_scores_test_once(data, tmp_path):
    reports: list[dict] = []
    run_dir = tmp_path / "trial_0000"
    final = sweep_trial.run_trial(PARAMS, data, run_dir, reports.append)
    assert [r["evaluation"] for r in reports] == [1, 2]
    assert final["status"] == "finished" and final["evaluations"] == 2 and final["seed"] == 1
    # val_* are the selected model's scores on the validation events, test_* on the test events
    policy = checkpoint.actor_controller(checkpoint.load_actor(sweep_trial.export_inputs(run_dir)[0]))
    val = score(rollout(policy, list(data.validation)))
    test = score(rollout(policy, list(data.test)))
    assert final["val_mean_step_reward"] == pytest.approx(val["mean_step_reward"], abs=1e-4)
    assert final["test_mean_step_reward"] == pytest.approx(test["mean_step_reward"], abs=1e-4)
    assert final["collisions"] == test["collisions"]
    assert reports[-1]["val_mean_step_reward"] == final["val_mean_step_reward"]
    assert json.loads((run_dir / sweep_trial.TRAINER_DIR / "config.json").read_text())["select_on"] == "validation"
    assert [p for p, _ in sweep_trial.history(run_dir)] == [0.5, 1.0]

    # the same trial again (Tune restarting it after a driver was killed): no training
    again = sweep_trial.run_trial(PARAMS, data, run_dir, reports.append)
    assert again == final and len(reports) == 2
    assert [a["event"] for a in sweep_trial.attempts(run_dir)] == ["start", "end", "already-finished"]

    # a trial of the same name with other parameters never resumes this one's folder
    other = sweep_trial.run_trial({**PARAMS, "seed": 2}, data, run_dir, reports.append)
    assert other["seed"] == 2 and [a["event"] for a in sweep_trial.attempts(run_dir)] == ["start", "end"]
    assert json.loads((tmp_path / "trial_0000.discarded-1" / sweep_trial.FINAL_FILE).read_text()) == final


def test_a_personality_trial_trains_and_is_chosen_with_that_personality():
    cfg = sweep_trial.build_config({**PARAMS, "personality": "relaxed"})
    assert cfg.personality == "relaxed" and cfg.select_on == "validation"
    assert set(sweep_trial.personalities()) == {"paper", "relaxed", "standard", "aggressive"}
    # the relaxed bar reads the target-gap figures: a model far from 1.75 s ranks below one at it
    at = {"val_mean_step_reward": 0.4, "val_collisions": 0, "val_min_ttc_below_5s_share": 0.05,
          "val_headway_1_2s_share": 0.9, "val_jerk_abs_p99_mps3": 2.0, "val_headway_median_s": 1.75,
          "val_headway_within_0_5s_of_target_share": 0.95, "val_target_gap_s": 1.75}
    far = {**at, "val_headway_median_s": 1.30, "val_headway_within_0_5s_of_target_share": 0.5,
           "val_mean_step_reward": 0.6}
    assert sweep_trial.selection_score(at, "relaxed") > sweep_trial.selection_score(far, "relaxed")
    assert sweep_trial.selection_score(far, "paper") > sweep_trial.selection_score(at, "paper")
