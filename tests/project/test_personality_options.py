"""`--personality` of cf-eval and cf-runtime: the personality's scoring, its shipped model,
and clear errors."""

from __future__ import annotations

import json

import pytest

from runtime import cli as runtime_cli
from runtime.controllers.onnx_policy import OnnxPolicy, default_model_path, personality_model_path
from runtime.data.events import write_tidy
from runtime.scoring.reward import PERSONALITY_TARGET_GAP_S
from train.evaluation import cli as eval_cli

pytestmark = pytest.mark.ngsim


@pytest.fixture(scope="module")
def events_file(ngsim_events, tmp_path_factory):
    path = tmp_path_factory.mktemp("events") / "few.csv"
    write_tidy([ngsim_events[i] for i in (3, 90, 400)], path)
    return path


def test_cf_eval_scores_every_controller_for_the_personality(events_file, tmp_path):
    plain, relaxed = tmp_path / "plain.json", tmp_path / "relaxed.json"
    base = ["--events", str(events_file), "--controllers", "ddpg,acc,human", "--no-progress"]
    assert eval_cli.main([*base, "--json", str(plain)]) == 0
    assert eval_cli.main([*base, "--personality", "relaxed", "--json", str(relaxed)]) == 0
    a, b = json.loads(plain.read_text()), json.loads(relaxed.read_text())
    for name in ("ddpg", "acc", "human"):
        assert "headway_median_s" in a["controllers"][name] and "target_gap_s" not in a["controllers"][name]
        m = b["controllers"][name]
        assert m["target_gap_s"] == 1.75 and 0.0 <= m["headway_within_0_5s_of_target_share"] <= 1.0
    assert b["personality"] == "relaxed" and "personality" not in a
    # the humans drove what they drove; only the reward's headway mode moved
    assert a["controllers"]["human"]["headway_median_s"] == b["controllers"]["human"]["headway_median_s"]
    assert a["controllers"]["human"]["mean_step_reward"] != b["controllers"]["human"]["mean_step_reward"]
    # ddpg ran the relaxed model: it keeps a longer gap than the default model
    assert b["controllers"]["ddpg"]["headway_median_s"] > a["controllers"]["ddpg"]["headway_median_s"] + 0.2


@pytest.mark.parametrize("name", list(PERSONALITY_TARGET_GAP_S))
def test_each_personality_ships_a_model_of_the_runtime_contract(name):
    path = personality_model_path(name)
    assert path.name == f"ddpg_{name}.onnx" and path.parent == default_model_path().parent
    policy = OnnxPolicy(path)  # the runtime's load-time checks: [N, 3] -> [N, 1] in [-3, 3]
    assert json.loads(policy.metadata["training_config"])["personality"] == name
    assert personality_model_path("paper") == default_model_path()


def test_cf_runtime_drives_the_personality_model(events_file, tmp_path, capsys):
    out = tmp_path / "rt.json"
    assert runtime_cli.main(["--source", "replay", "--events", str(events_file), "--event", "0", "--personality",
                             "aggressive", "--no-rerun", "--no-progress", "--json", str(out)]) == 0
    model = json.dumps(json.loads(out.read_text())["model"])
    assert OnnxPolicy(personality_model_path("aggressive")).model_sha256 in model
    capsys.readouterr()
    rc = runtime_cli.main(["--source", "replay", "--events", str(events_file), "--personality", "relaxed",
                           "--controller", "idm", "--no-rerun"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--personality" in err[0]
