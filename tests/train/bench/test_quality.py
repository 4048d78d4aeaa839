"""`cf-bench quality` runs end to end: candidates against their bars, the goal against the
classical controllers (on a few test events, with untrained checkpoints)."""

from __future__ import annotations

import json

import pytest
import torch

from train.bench import quality as bench_quality
from train.rl.checkpoint import CHECKPOINT_FORMAT, save_atomic
from train.rl.config import preset, to_dict
from train.rl.ddpg import PopulationDDPG

torch.set_num_threads(1)


@pytest.mark.ngsim
def test_candidates_are_held_to_their_bars_and_the_goal(ngsim_files, tmp_path, capsys):
    paths = []
    for name, personality in (("default-seed1", "paper"), ("relaxed-seed1", "relaxed")):
        cfg = preset("default", personality=personality)
        path = tmp_path / name / "best.pt"
        path.parent.mkdir()
        save_atomic({"format": CHECKPOINT_FORMAT, **PopulationDDPG([cfg]).agent_state(0), "config": to_dict(cfg),
                     "agent": name}, path)
        paths.append(str(path))
    out = tmp_path / "q.json"
    assert bench_quality.main(["--checkpoints", *paths, "--max-events", "12", "--json", str(out)]) == 0
    body = json.loads(out.read_text())
    assert body["events"] == 12 and set(body["classical"]) == {"idm", "idm-calibrated", "acc", "mpc", "human"}
    default, relaxed = body["candidates"]["default-seed1"], body["candidates"]["relaxed-seed1"]
    assert default["bar"] == "default" and relaxed["bar"] == "personality"
    assert relaxed["metrics"]["target_gap_s"] == 1.75 and "goal_met" not in relaxed
    assert set(default["dominates"]) == {"idm", "idm-calibrated", "acc", "mpc"}
    assert body["goal_met"] is False and default["goal_misses"]  # an untrained actor is far from the goal
    text = capsys.readouterr().out
    assert "default-seed1: default bar NOT met; goal not met" in text and "relaxed-seed1: personality bar" in text
    assert bench_quality.main(["--max-events", "0"]) == 2
