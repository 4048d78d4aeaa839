"""A resumed run folder is checked before it is used: a tampered ``state.pt`` (a key missing, a
weight or one of Adam's moments of the wrong shape, a step count that is NaN, a clock that is a
string, or negative and so would run for ever) and a ``population.json`` asking for a 1e12-row
replay are each refused by cf-train in one line with exit 2, never a traceback or an allocation."""

from __future__ import annotations

import json

import pytest
import torch

from train.rl import checkpoint
from train.rl import training_loop as loop
from train.rl.cli import main as cf_train
from train.rl.config import preset
from train.rl.population import Population

pytestmark = pytest.mark.ngsim


@pytest.fixture(scope="module")
def finished_run(ngsim_events, tmp_path_factory):
    """A one-episode run folder (its state.pt at the end of the episode)."""
    ev = list(ngsim_events)
    events = loop.SplitEvents(ev[:3], ev[3:5], ev[5:7])
    pop = Population((preset("paper", episodes=1, evals_per_episode=1, n_envs=2, replay_size=500),), ("a",))
    out = tmp_path_factory.mktemp("run") / "run"
    loop.train(pop, events, out, progress=False)
    return pop, events, out


def _copy(run, to):
    """The run folder's own files (state.pt, population.json, ...) copied to ``to``."""
    to.mkdir()
    for f in run.iterdir():
        if f.is_file():
            (to / f.name).write_bytes(f.read_bytes())
    return to


def _first_tensor_key(tree: dict) -> tuple[dict, str] | None:
    for key, value in tree.items():
        if isinstance(value, torch.Tensor):
            return tree, key
        if isinstance(value, dict) and value:
            found = _first_tensor_key(value)
            if found:
                return found
    return None


def _tamper_missing(state):
    del state["selector"]


def _tamper_shape(state):
    tree, key = _first_tensor_key(state["learner"])
    tree[key] = torch.zeros(1, dtype=tree[key].dtype)


def _tamper_moment(state):
    moments = state["learner"]["critic_opt"]["state"]
    assert moments, "the run made no update: the test needs Adam's moments"
    moments[0]["exp_avg_sq"] = torch.zeros(3)


def _tamper_step(state):
    state["learner"]["actor_opt"]["state"][0]["step"] = torch.tensor(float("nan"))


def _tamper_string_clock(state):
    state["clock"]["start"] = "3"


def _tamper_negative_clock(state):
    state["clock"]["start"] = -10**18


@pytest.mark.parametrize("tamper, words", [(_tamper_missing, "missing key selector"),
                                            (_tamper_shape, "expected torch.float32"),
                                            (_tamper_moment, r"critic_opt/state/0/exp_avg_sq is .* \(3,\), expected"),
                                            (_tamper_step, "actor_opt/state/0/step"),
                                            (_tamper_string_clock, "expected a number"),
                                            (_tamper_negative_clock, "clock/start")])
def test_a_tampered_state_is_one_line(finished_run, tmp_path, tamper, words):
    pop, events, out = finished_run
    run = _copy(out, tmp_path / "copy")
    state = checkpoint.load_checkpoint(run / "state.pt")
    tamper(state)
    checkpoint.save_atomic(state, run / "state.pt")
    with pytest.raises(checkpoint.CheckpointError, match=words):
        loop.train(pop, events, run, resume=True, progress=False)


def test_cf_train_refuses_a_population_asking_for_a_huge_replay(finished_run, tmp_path, capsys):
    run = _copy(finished_run[2], tmp_path / "copy")
    body = json.loads((run / "population.json").read_text())
    body["agents"][0]["config"]["replay_size"] = 10**12
    (run / "population.json").write_text(json.dumps(body))
    assert cf_train(["--out", str(run), "--resume", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "replay memories need" in err[0] and "over the limit" in err[0]
