"""The population training loop on tiny real-data configs: a population equals its agents
trained alone, resume equals an uninterrupted run, and a short run learns."""

from __future__ import annotations

import csv
import dataclasses
import json

import numpy as np
import pytest
import torch

from runtime.contracts import ControllerBase
from runtime.scoring.metrics import score
from runtime.simulation import rollout
from train.rl import checkpoint
from train.rl import training_loop as loop
from train.rl.config import preset
from train.rl.ddpg import PopulationDDPG
from train.rl.population import Population

torch.set_num_threads(1)
pytestmark = pytest.mark.ngsim

SMALL = dict(episodes=1, evals_per_episode=2, n_envs=2, replay_size=2000)


def _split(ngsim_events, n_train=6, n_val=3, n_test=3) -> loop.SplitEvents:
    ev = list(ngsim_events)
    return loop.SplitEvents(ev[:n_train], ev[n_train:n_train + n_val], ev[n_train + n_val:n_train + n_val + n_test])


def _rows(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.bitexact
def test_a_population_equals_its_agents_trained_alone(ngsim_events, tmp_path):
    """Three agents (seeds, a personality, another learning rate) in one lockstep run give
    the same metrics rows and the same checkpoints as three runs of one agent each."""
    base = preset("fast", **SMALL)
    pop = Population((base, dataclasses.replace(base, seed=2, personality="relaxed"),
                      dataclasses.replace(base, seed=3, actor_lr=3e-4)), ("a", "b", "c"))
    events = _split(ngsim_events)
    together = loop.train(pop, events, tmp_path / "pop", progress=False)
    assert len(together.rows) == 3 * 2 and len(together.test) == 3
    for name in ("population.json", "metrics.csv", "timing.csv", "state.pt", "summary.json", "reward_curve.png"):
        assert (tmp_path / "pop" / name).stat().st_size > 0, name
    summary = json.loads((tmp_path / "pop" / "summary.json").read_text())
    assert set(summary["agents"]) == {"a", "b", "c"} and summary["agents"]["b"]["bar"] == "personality"
    for k, (cfg, name) in enumerate(zip(pop.configs, pop.names)):
        alone_dir = tmp_path / name
        alone = loop.train(Population((cfg,), (name,)), events, alone_dir, progress=False)
        agent_dir = tmp_path / "pop" / "agents" / name
        assert _rows(agent_dir / "metrics.csv") == _rows(alone_dir / "metrics.csv")
        assert alone.test[0] == together.test[k]
        for file in ("best.pt", "last.pt"):
            a, b = checkpoint.load_checkpoint(agent_dir / file), checkpoint.load_checkpoint(alone_dir / file)
            for key in ("actor", "critic"):
                for t in a[key]:
                    assert torch.equal(a[key][t], b[key][t]), (name, file, key, t)
        # the selected row carries the test metrics, scored once at the end
        best = [r for r in _rows(alone_dir / "metrics.csv") if r["best"] == "1"][-1]
        assert float(best["test_mean_step_reward"]) == pytest.approx(alone.test[0]["mean_step_reward"])
        assert best["val_mean_step_reward"] and best["test_headway_median_s"]


@pytest.mark.bitexact
def test_resume_after_ctrl_c_equals_an_uninterrupted_run(ngsim_events, tmp_path, monkeypatch):
    base = preset("td3", **{**SMALL, "episodes": 2})
    pop = Population((base, dataclasses.replace(base, seed=4, personality="aggressive")), ("x", "y"))
    events = _split(ngsim_events, 5, 2, 2)
    full = loop.train(pop, events, tmp_path / "full", progress=False)
    calls = {"n": 0}
    real_update = PopulationDDPG.update

    def interrupting_update(self, *args):
        calls["n"] += 1
        if calls["n"] == int(full.rows[-1]["updates"]) * 3 // 4:  # in the middle of episode 2
            raise KeyboardInterrupt
        return real_update(self, *args)

    monkeypatch.setattr(PopulationDDPG, "update", interrupting_update)
    cut = loop.train(pop, events, tmp_path / "cut", progress=False)
    monkeypatch.undo()
    assert cut.interrupted and cut.episodes_done == 1
    assert (tmp_path / "cut" / "agents" / "x" / "interrupted.pt").is_file()
    resumed = loop.train(pop, events, tmp_path / "cut", resume=True, progress=False)
    assert not resumed.interrupted and resumed.test == full.test
    assert (tmp_path / "cut" / "metrics.csv").read_text() == (tmp_path / "full" / "metrics.csv").read_text()
    for agent in pop.names:
        for name in ("last.pt", "best.pt"):
            a = checkpoint.load_checkpoint(tmp_path / "cut" / "agents" / agent / name)
            b = checkpoint.load_checkpoint(tmp_path / "full" / "agents" / agent / name)
            for t in a["actor"]:
                assert torch.equal(a["actor"][t], b["actor"][t]), (agent, name, t)


class _Random(ControllerBase):
    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs):
        return self.rng.uniform(-3, 3, len(obs))


def test_a_short_run_learns_and_its_checkpoint_is_the_scored_actor(ngsim_events, tmp_path):
    """One episode over 24 events, 4 in parallel: far better than a random policy; best.pt
    rebuilds the very actor whose test metrics the run reported."""
    cfg = preset("fast", episodes=1, evals_per_episode=2, n_envs=4, seed=3)
    events = _split(ngsim_events, 24, 6, 8)
    res = loop.train(Population((cfg,), ("seed3",)), events, tmp_path, progress=False)
    random_reward = score(rollout(_Random(0), events.test))["mean_step_reward"]
    print(f"short run: test reward {res.test[0]['mean_step_reward']:.3f}, random policy {random_reward:.3f}")
    assert res.test[0]["mean_step_reward"] > random_reward + 0.3
    actor = checkpoint.load_actor(tmp_path / "best.pt")  # one agent: the run folder is its folder
    m = score(rollout(checkpoint.actor_controller(actor), events.test), reward=cfg.eval_reward_config())
    assert m["mean_step_reward"] == pytest.approx(res.test[0]["mean_step_reward"], abs=1e-4)
    assert (tmp_path / "config.json").is_file() and not (tmp_path / "agents").exists()
