"""The actor's closing-speed brake (train/rl/closing_brake.py): the unit brakes only beyond its free closing speed,
in physical units whatever the input scaling, training never moves it, and the exported ONNX graph carries it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from train.export.graph import build_model, contract_metadata
from train.export.weights import ActorWeights
from train.rl import closing_brake
from train.rl import replay_memory as R
from train.rl.config import preset
from train.rl.ddpg import PopulationDDPG, init_bodies
from train.rl.networks import Actor

torch.set_num_threads(1)

RELATIVE_MPS = np.array([1.0, 0.0, -1.0, -1.2, -1.5, -2.2, -3.2])


def _states(relative_mps: np.ndarray) -> np.ndarray:
    return np.stack([np.full_like(relative_mps, 20.0), np.full_like(relative_mps, 10.0), relative_mps], 1)


@pytest.mark.parametrize("name", ["paper", "fast"])  # raw SI inputs, and inputs scaled inside the network
def test_the_unit_alone_brakes_beyond_the_free_closing_speed(name):
    cfg = dataclasses.replace(preset(name), closing_brake_gain_per_s=2.0, closing_brake_free_mps=1.2)
    actor = Actor(cfg.hidden_units, obs_offset=list(cfg.obs_offset), obs_scale=list(cfg.obs_scale)).double()
    with torch.no_grad():
        for p in actor.body.parameters():
            p.zero_()
    closing_brake.set_brake(actor.body, 2.0, 1.2, cfg.obs_offset, cfg.obs_scale)
    got = actor(torch.from_numpy(_states(RELATIVE_MPS))).detach().numpy()[:, 0]
    beyond = np.maximum(-(RELATIVE_MPS + 1.2), 0.0)  # closing speed beyond 1.2 m/s
    np.testing.assert_allclose(got, 3.0 * np.tanh(-2.0 * beyond / 3.0), atol=1e-12)
    assert (got[:4] == 0).all() and got[4] == pytest.approx(-0.6, abs=0.02)  # about 2 m/s^2 per m/s at first


def test_training_never_moves_the_brake_and_the_onnx_graph_carries_it():
    """40 updates with the string term: every other weight moves, the brake's stay bit for bit; the agent
    without a brake in the same population has no such unit; onnxruntime runs the trained actor as torch does."""
    import onnxruntime as ort

    base = preset("string-stable", seed=3)
    cfgs = [dataclasses.replace(base, closing_brake_gain_per_s=2.0), base]
    learner = PopulationDDPG(cfgs)
    entries = learner.actor.unit_entries(closing_brake.UNIT)
    before = learner.actor.flat().detach().clone()
    assert before[0, entries].tolist() != before[1, entries].tolist()
    rng = np.random.default_rng(3)
    for _ in range(40):
        obs = np.stack([rng.uniform(3, 40, (2, 32)), rng.uniform(3, 15, (2, 32)), rng.normal(-1, 1.5, (2, 32))], -1)
        rows = np.zeros((2, 32, R.COLS), dtype=learner.np_dtype)
        rows[..., R.X], rows[..., R.PREV_ACCEL.start] = learner.inputs(obs, rng.uniform(-3, 3, (2, 32)))
        rows[..., R.NEXT_X], rows[..., R.NEXT_PREV_ACCEL.start] = learner.inputs(obs[:, ::-1], np.zeros((2, 32)))
        rows[..., R.ACCEL.start] = rng.uniform(-1, 1, (2, 32))
        rows[..., R.REWARD.start] = rng.normal(0.5, 0.3, (2, 32))
        learner.update(torch.from_numpy(rows))
    after = learner.actor.flat().detach()
    assert torch.equal(after[0, entries], before[0, entries])
    assert torch.equal(learner.actor_target[0, entries], before[0, entries])
    moved = torch.ones(after.shape[1], dtype=torch.bool)
    moved[entries] = False
    moved[learner.actor.sizes[0] + learner.actor.sizes[1]:] = False  # w2's inert column, b2, padding: checked below
    assert (after[0, moved] != before[0, moved]).float().mean() > 0.95
    assert not torch.equal(after[1, entries], before[1, entries])  # the agent without a brake trains that unit
    actor = learner.actor_module(0)
    assert torch.equal(actor.body[2].weight[0, closing_brake.UNIT], torch.tensor(-2.0 / 3.0))
    model = build_model(ActorWeights.from_actor(actor), contract_metadata())
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    states = _states(RELATIVE_MPS).astype(np.float32)
    onnx_out = session.run(None, {session.get_inputs()[0].name: states})[0][:, 0]
    np.testing.assert_allclose(onnx_out, actor(torch.from_numpy(states)).detach().numpy()[:, 0], atol=1e-5)


def test_init_sets_the_brake_after_the_seeded_draws_and_config_refuses_bad_values():
    cfg = preset("fast", seed=7)
    plain, braked = init_bodies(cfg)[0], init_bodies(dataclasses.replace(cfg, closing_brake_gain_per_s=1.0))[0]
    unit = closing_brake.UNIT
    others = [j for j in range(cfg.hidden_units) if j != unit]
    assert torch.equal(plain[0].weight[others], braked[0].weight[others])  # the same seeded draws elsewhere
    assert braked[0].weight[unit].tolist() == [0.0, 0.0, -1.0] and braked[0].bias[unit].item() == pytest.approx(-1.2)
    with pytest.raises(ValueError, match="closing_brake_gain_per_s"):
        dataclasses.replace(cfg, closing_brake_gain_per_s=-1.0)
    with pytest.raises(ValueError, match="closing_brake_gain_per_s needs action 'accel'"):
        dataclasses.replace(preset("delta-accel"), closing_brake_gain_per_s=1.0)
