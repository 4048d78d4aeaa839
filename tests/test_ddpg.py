"""The hand-written DDPG maths against torch, and the trainer on tiny real-data configs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from runtime.contracts import ControllerBase
from runtime.metrics import score
from runtime.simulation import rollout
from train import ddpg
from train.config import PAPER, preset
from train.ddpg import (
    Adam,
    DDPGLearner,
    FlatMLP,
    actor_forward,
    actor_grad,
    clip_grad_norm,
    critic_forward,
    critic_grad,
    init_networks,
    load_checkpoint,
    save_atomic,
)

torch.set_num_threads(1)


def _torch_pair(seed: int = 0, hidden: int = 30):
    cfg = dataclasses.replace(PAPER, seed=seed, hidden_units=hidden, obs_offset=(15.0, 9.0, 0.0),
                              obs_scale=(10.0, 5.0, 1.0), accel_scale_mps2=3.0)
    actor, critic = init_networks(cfg)
    return cfg, actor.double(), critic.double()


def _batch(rng: np.random.Generator, n: int = 32) -> np.ndarray:
    x = rng.normal(size=(n, 3))
    a = rng.uniform(-1, 1, size=(n, 1))
    return x, a


def test_forward_matches_torch():
    cfg, actor, critic = _torch_pair()
    fa, fc = FlatMLP(3, 30), FlatMLP(4, 30)
    fa.load_torch(actor.body)
    fc.load_torch(critic.body)
    x, a = _batch(np.random.default_rng(0))
    with torch.no_grad():
        mu_t = torch.tanh(actor.body(torch.from_numpy(x))) * 3.0
        q_t = critic.body(torch.cat([torch.from_numpy(x), torch.from_numpy(a)], 1))
    np.testing.assert_allclose(actor_forward(fa, x), mu_t.numpy(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(critic_forward(fc, x, a), q_t.numpy(), rtol=1e-12, atol=1e-12)


def test_critic_gradient_matches_autograd():
    cfg, actor, critic = _torch_pair(1)
    fc = FlatMLP(4, 30)
    fc.load_torch(critic.body)
    rng = np.random.default_rng(1)
    x, a = _batch(rng)
    xa = np.concatenate([x, a], 1)
    y = rng.normal(size=(32, 1))
    grad = fc.zeros_like()
    loss = critic_grad(fc, xa, y, grad)
    q = critic.body(torch.from_numpy(xa))
    loss_t = ((torch.from_numpy(y) - q) ** 2).mean()
    loss_t.backward()
    assert loss == pytest.approx(loss_t.item(), rel=1e-12)
    _assert_grad_is_autograds(grad, critic.body)


def _assert_grad_is_autograds(grad, body):
    """The hand-derived gradient of a FlatMLP equals torch's for the same two-layer body."""
    first, second = body[0], body[2]
    np.testing.assert_allclose(grad.w1, first.weight.grad.numpy().T, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(grad.b1, first.bias.grad.numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(grad.w2, second.weight.grad.numpy().T, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(grad.b2, second.bias.grad.numpy(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize(("accel_scale", "smooth"), [(1.0, 0.0), (3.0, 0.0), (3.0, 0.7)])
def test_actor_gradient_matches_autograd(accel_scale, smooth):
    cfg, actor, critic = _torch_pair(2)
    fa, fc = FlatMLP(3, 30), FlatMLP(4, 30)
    fa.load_torch(actor.body)
    fc.load_torch(critic.body)
    rng = np.random.default_rng(2)
    x, _ = _batch(rng)
    x_next = x + rng.normal(0, 0.3, x.shape)
    grad = fa.zeros_like()
    loss = actor_grad(fa, fc, x, accel_scale, grad, x_next=x_next, smooth_coef=smooth)
    xt = torch.from_numpy(x)
    mu = torch.tanh(actor.body(xt)) * 3.0
    mu_next = torch.tanh(actor.body(torch.from_numpy(x_next))) * 3.0
    loss_t = -critic.body(torch.cat([xt, mu / accel_scale], 1)).mean() + smooth * ((mu_next - mu) ** 2).mean()
    loss_t.backward()
    assert loss == pytest.approx(loss_t.item(), rel=1e-12)
    _assert_grad_is_autograds(grad, actor.body)


def test_adam_and_clipping_match_torch():
    rng = np.random.default_rng(3)
    p0 = rng.normal(size=50)
    ours = p0.copy()
    opt = Adam(ours, lr=1e-3)
    pt = torch.nn.Parameter(torch.from_numpy(p0.copy()))
    opt_t = torch.optim.Adam([pt], lr=1e-3)
    for _ in range(20):
        g = rng.normal(size=50) * 5
        pt.grad = torch.from_numpy(g.copy())
        norm_t = torch.nn.utils.clip_grad_norm_([pt], 1.0)
        assert clip_grad_norm(g, 1.0) == pytest.approx(norm_t.item(), rel=1e-12)
        np.testing.assert_allclose(g, pt.grad.numpy(), rtol=1e-12)
        opt.step(g)
        opt_t.step()
        np.testing.assert_allclose(ours, pt.detach().numpy(), rtol=1e-12, atol=1e-15)
    assert not np.allclose(ours, p0)


def test_learner_update_matches_a_torch_ddpg_step():
    """One full update (target, critic, actor, soft targets) equals the same step in torch."""
    cfg = dataclasses.replace(preset("fast"), grad_clip_norm=0.5, actor_lr=3e-4, smooth_weight=2.0)
    actor, critic = init_networks(cfg)
    learner = DDPGLearner(cfg, actor, critic)
    actor, critic = actor.double(), critic.double()
    actor_tg = ddpg.make_actor(cfg).double()
    critic_tg = ddpg.make_critic(cfg).double()
    actor_tg.load_state_dict(actor.state_dict())
    critic_tg.load_state_dict(critic.state_dict())
    opt_a = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
    opt_c = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
    rng = np.random.default_rng(4)
    for _ in range(3):
        batch = np.column_stack([rng.uniform(5, 40, 32), rng.uniform(0, 20, 32), rng.normal(0, 1, 32),
                                 rng.uniform(-3, 3, 32), rng.normal(0.5, 0.1, 32), rng.uniform(5, 40, 32),
                                 rng.uniform(0, 20, 32), rng.normal(0, 1, 32), rng.random(32) < 0.2])
        learner.update(batch)
        b = torch.from_numpy(batch)
        s, a, r, s2, term = b[:, 0:3], b[:, 3:4], b[:, 4:5], b[:, 5:8], b[:, 8:9]
        with torch.no_grad():
            y = r + cfg.gamma * (1 - term) * critic_tg(s2, actor_tg(s2))
        loss_c = ((y - critic(s, a)) ** 2).mean()
        opt_c.zero_grad()
        loss_c.backward()
        torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg.grad_clip_norm)
        opt_c.step()
        smooth_coef = cfg.smooth_weight / (0.1**2 * 3600.0)
        loss_a = -critic(s, actor(s)).mean() + smooth_coef * ((actor(s2) - actor(s)) ** 2).mean()
        opt_a.zero_grad()
        loss_a.backward()
        torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg.grad_clip_norm)
        opt_a.step()
        with torch.no_grad():
            for net, tg in ((actor, actor_tg), (critic, critic_tg)):
                for p, pt in zip(net.parameters(), tg.parameters()):
                    pt.mul_(1 - cfg.tau).add_(cfg.tau * p)
    for ours, theirs in ((learner.actor, actor), (learner.critic, critic), (learner.actor_target, actor_tg),
                         (learner.critic_target, critic_tg)):
        check = FlatMLP(ours.n_in, ours.hidden)
        check.load_torch(theirs.body)
        np.testing.assert_allclose(ours.flat, check.flat, rtol=1e-9, atol=1e-12)


def test_atomic_checkpoint_survives_a_crash_mid_write(tmp_path, monkeypatch):
    path = tmp_path / "best.pt"
    save_atomic({"actor": {"w": torch.ones(3)}, "episode": 1}, path)

    def torn_save(obj, fh, *args, **kwargs):
        fh.write(b"PK\x03\x04 half a zip")  # what a kill mid-write leaves behind
        raise OSError("simulated crash: disk full")

    monkeypatch.setattr(torch, "save", torn_save)
    with pytest.raises(OSError, match="simulated crash"):
        save_atomic({"actor": {"w": torch.zeros(3)}, "episode": 2}, path)
    monkeypatch.undo()
    old = load_checkpoint(path)
    assert old["episode"] == 1 and torch.equal(old["actor"]["w"], torch.ones(3))
    assert [p.name for p in tmp_path.iterdir()] == ["best.pt"]  # no temp file left behind


class _Random(ControllerBase):
    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, obs):
        return self.rng.uniform(-3, 3, len(obs))


def _tiny(ngsim_events, n_train=24, n_test=12):
    events = list(ngsim_events)
    return events[:n_train], events[n_train:n_train + n_test]


# Tiny but real: 24 training events, 4 in parallel, two episodes (about 11k updates).
TINY = dict(episodes=2, evals_per_episode=1, n_envs=4, seed=3, select_on="test", select_metric="reward",
            replay_size=7000, jerk_weight=1.0)


@pytest.mark.ngsim
def test_tiny_training_beats_a_random_policy(ngsim_events, tmp_path):
    tr, te = _tiny(ngsim_events)
    res = ddpg.train(preset("fast", **TINY), tr, te, tmp_path, progress=False)
    random_reward = score(rollout(_Random(0), te))["mean_step_reward"]
    best = res.best
    print(f"tiny run: test reward {best['test_mean_step_reward']:.3f}, random policy {random_reward:.3f}")
    assert best["test_mean_step_reward"] > random_reward + 0.3, (best["test_mean_step_reward"], random_reward)
    # best.pt is a plain state_dict checkpoint that rebuilds the scored actor
    actor = ddpg.load_actor(tmp_path / "best.pt")
    m = ddpg.evaluate(actor, te)
    assert m["mean_step_reward"] == pytest.approx(best["test_mean_step_reward"], abs=1e-12)
    for name in ("metrics.csv", "timing.csv", "reward_curve.png", "last.pt", "state.pt"):
        assert (tmp_path / name).stat().st_size > 0


@pytest.mark.ngsim
def test_resume_after_ctrl_c_equals_an_uninterrupted_run(ngsim_events, tmp_path, monkeypatch):
    tr, te = _tiny(ngsim_events, 16, 8)
    cfg = preset("fast", **{**TINY, "episodes": 3})
    full = ddpg.train(cfg, tr, te, tmp_path / "full", progress=False)

    calls = {"n": 0}
    real_update = DDPGLearner.update

    def interrupting_update(self, batch):
        calls["n"] += 1
        if calls["n"] == int(full.rows[0]["updates"]) + 500:  # in the middle of episode 2
            raise KeyboardInterrupt
        return real_update(self, batch)

    monkeypatch.setattr(DDPGLearner, "update", interrupting_update)
    cut = ddpg.train(cfg, tr, te, tmp_path / "cut", progress=False)
    monkeypatch.undo()
    assert cut.interrupted and cut.episodes_done == 1
    assert (tmp_path / "cut" / "interrupted.pt").is_file()
    resumed = ddpg.train(cfg, tr, te, tmp_path / "cut", resume=True, progress=False)
    assert not resumed.interrupted
    assert (tmp_path / "cut" / "metrics.csv").read_text() == (tmp_path / "full" / "metrics.csv").read_text()
    for name in ("last.pt", "best.pt"):
        a, b = load_checkpoint(tmp_path / "cut" / name), load_checkpoint(tmp_path / "full" / name)
        for k in a["actor"]:
            assert torch.equal(a["actor"][k], b["actor"][k]), (name, k)


@pytest.mark.ngsim
def test_same_seed_same_metrics(ngsim_events, tmp_path):
    tr, te = _tiny(ngsim_events, 12, 6)
    cfg = preset("paper", episodes=1, seed=5)
    ddpg.train(cfg, tr, te, tmp_path / "a", progress=False)
    ddpg.train(cfg, tr, te, tmp_path / "b", progress=False)
    text = (tmp_path / "a" / "metrics.csv").read_text()
    assert text == (tmp_path / "b" / "metrics.csv").read_text()
    ddpg.train(dataclasses.replace(cfg, seed=6), tr, te, tmp_path / "c", progress=False)
    assert text != (tmp_path / "c" / "metrics.csv").read_text()
