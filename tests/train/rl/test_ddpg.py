"""The population DDPG update: a K = 1 agent against the same steps written in plain torch
(nn.Module + torch.optim, the CleanRL way), and K agents batched against each agent alone,
step for step and bit for bit."""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest
import torch

from train.rl import replay_memory as R
from train.rl.config import preset
from train.rl.ddpg import PopulationDDPG, adam_step, init_bodies, lr_groups
from train.rl.networks import Actor, Critic

torch.set_num_threads(1)


def _raw_batch(rng: np.random.Generator, k: int, n: int = 32) -> dict[str, np.ndarray]:
    """Transitions in SI units, shaped like the NGSIM states: spacing, speed, relative speed."""
    def obs():
        return np.stack([rng.uniform(3, 40, (k, n)), rng.uniform(3, 15, (k, n)), rng.normal(0, 1, (k, n))], -1)

    return {"obs": obs(), "accel": rng.uniform(-3, 3, (k, n)), "prev": rng.uniform(-3, 3, (k, n)),
            "reward": rng.normal(0.5, 0.3, (k, n)), "next_obs": obs(), "next_prev": rng.uniform(-3, 3, (k, n)),
            "terminal": (rng.random((k, n)) < 0.05).astype(float)}


def _rows(learner: PopulationDDPG, b: dict[str, np.ndarray]) -> torch.Tensor:
    """The replay rows of a raw batch, scaled by the learner (what the trainer stores)."""
    k, n = b["accel"].shape
    rows = np.zeros((k, n, R.COLS), dtype=learner.np_dtype)
    rows[..., R.X], rows[..., R.PREV_ACCEL.start] = learner.inputs(b["obs"], b["prev"])
    rows[..., R.NEXT_X], rows[..., R.NEXT_PREV_ACCEL.start] = learner.inputs(b["next_obs"], b["next_prev"])
    rows[..., R.ACCEL.start] = b["accel"] / learner.accel_scale
    rows[..., R.REWARD.start], rows[..., R.TERMINAL.start] = b["reward"], b["terminal"]
    return torch.from_numpy(rows)


class _PlainDDPG:
    """The same algorithm, written the CleanRL way on one agent's torch modules (float64)."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        bodies = init_bodies(cfg)
        scale = dict(obs_offset=list(cfg.obs_offset), obs_scale=list(cfg.obs_scale))
        self.actor = Actor(cfg.hidden_units, **scale).double()
        self.actor.body.load_state_dict(bodies[0].state_dict())
        self.critics = []
        for body in bodies[1:]:
            critic = Critic(cfg.hidden_units, accel_scale=cfg.accel_scale_mps2, **scale).double()
            critic.body.load_state_dict(body.state_dict())
            self.critics.append(critic)
        self.actor_t, self.critics_t = copy.deepcopy(self.actor), copy.deepcopy(self.critics)
        self.opt_a = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr)
        self.opt_c = torch.optim.Adam([p for c in self.critics for p in c.parameters()], lr=cfg.critic_lr)
        self.updates = 0

    def update(self, b: dict[str, np.ndarray], normals: np.ndarray) -> None:
        cfg = self.cfg
        t = {k: torch.from_numpy(np.asarray(v, dtype=np.float64)) for k, v in b.items()}
        s, a, r, s2, d = t["obs"][0], t["accel"][0, :, None], t["reward"][0, :, None], t["next_obs"][0], \
            t["terminal"][0, :, None]
        with torch.no_grad():
            a2 = self.actor_t(s2)
            if cfg.target_noise_mps2 > 0:
                noise = (torch.from_numpy(normals[0]) * cfg.target_noise_mps2).clamp(-cfg.target_noise_clip_mps2,
                                                                                      cfg.target_noise_clip_mps2)
                a2 = (a2 + noise).clamp(-3.0, 3.0)
            q2 = torch.min(torch.stack([c(s2, a2) for c in self.critics_t]), dim=0).values
            y = r + cfg.gamma * (1 - d) * q2
        loss = sum(((c(s, a) - y) ** 2).mean() for c in self.critics)
        self.opt_c.zero_grad()
        loss.backward()
        if cfg.grad_clip_norm:
            for c in self.critics:
                torch.nn.utils.clip_grad_norm_(c.parameters(), cfg.grad_clip_norm)
        self.opt_c.step()
        self.updates += 1
        if self.updates % cfg.policy_delay:
            return
        mu = self.actor(s)
        loss_a = -self.critics[0](s, mu).mean()
        if cfg.smooth_weight:
            jerk = torch.relu(((self.actor(s2) - mu) / 0.1).abs() - cfg.smooth_free_jerk_mps3)
            loss_a = loss_a + cfg.smooth_weight * (jerk ** 2 / 3600.0).mean()
        if cfg.ttc_guard_weight:  # closing in with a TTC of at most 7 s: brake at least c^2 / g
            gap, closing = s[:, :1], torch.relu(-s[:, 2:3])
            inside = (closing > 0) & (gap <= cfg.ttc_guard_ttc_s * closing)
            leader = ((s2[:, 1:2] + s2[:, 2:3]) - (s[:, 1:2] + s[:, 2:3])) / 0.1 if cfg.ttc_guard_leader else 0.0
            charge = torch.where(inside, torch.relu(mu - leader + closing ** 2 / gap), torch.zeros_like(mu))
            loss_a = loss_a + cfg.ttc_guard_weight * charge.mean()
        self.opt_a.zero_grad()
        loss_a.backward()
        if cfg.closing_brake_gain_per_s:  # the brake's unit 0 is never trained
            body = self.actor.body
            body[0].weight.grad[0], body[0].bias.grad[0], body[2].weight.grad[0, 0] = 0.0, 0.0, 0.0
        if cfg.grad_clip_norm:
            torch.nn.utils.clip_grad_norm_(self.actor.parameters(), cfg.grad_clip_norm)
        self.opt_a.step()
        with torch.no_grad():
            for net, tgt in [(self.actor, self.actor_t)] + list(zip(self.critics, self.critics_t)):
                for p, pt in zip(net.parameters(), tgt.parameters()):
                    pt.lerp_(p, cfg.tau)


VARIANTS = {"fast-hinge": dict(smooth_free_jerk_mps3=1.0), "fast-ttc-guard": dict(ttc_guard_weight=10.0),
            "fast-ttc-guard-leader": dict(ttc_guard_weight=10.0, ttc_guard_leader=True, ttc_guard_ttc_s=12.0),
            "fast-closing-brake": dict(closing_brake_gain_per_s=2.0, grad_clip_norm=0.5)}


@pytest.mark.parametrize("name", ["paper", "fast", "td3", *VARIANTS])
def test_one_agent_is_plain_torch_ddpg(name):
    """20 updates of the batched learner (K = 1, float64) equal the same updates on Actor /
    Critic modules with torch.optim.Adam and clip_grad_norm_, to rounding."""
    cfg = preset("fast", seed=4, **VARIANTS[name]) if name in VARIANTS else preset(name, seed=4)
    ours, plain = PopulationDDPG([cfg], dtype=torch.float64), _PlainDDPG(cfg)
    rng = np.random.default_rng(1)
    for _ in range(20):
        b = _raw_batch(rng, 1)
        normals = rng.standard_normal((1, 32, 1))
        ours.update(_rows(ours, b), torch.from_numpy(normals))
        plain.update(b, normals)
    state = ours.agent_state(0)
    for key, value in plain.actor.state_dict().items():
        torch.testing.assert_close(state["actor"][key].double(), value, rtol=1e-6, atol=1e-6)
    for body, critic in zip(state["critic_bodies"], plain.critics):
        for key, value in critic.body.state_dict().items():
            torch.testing.assert_close(body[key].double(), value, rtol=1e-6, atol=1e-6)
    # and the float64 weights themselves, to 1e-10
    got = ours.actor.weights()
    torch.testing.assert_close(got[0][0].t(), plain.actor.body[0].weight, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(got[2][0, :, 0], plain.actor.body[2].weight[0], rtol=1e-10, atol=1e-12)


@pytest.mark.bitexact
@pytest.mark.parametrize("name", ["paper", "fast", "td3", "jerk-critic", "delta-accel", "long-horizon",
                                  "string-stable"])
def test_batched_equals_unbatched_step_for_step(name):
    """Three agents with different seeds, personalities, learning rates (two Adam groups),
    gamma, tau, clipping, smoothing, TTC guard and string terms and a closing brake, trained together, are bit for
    bit the same at every step as each trained alone."""
    base = preset(name, seed=1)
    # with the string term, seeds whose first actors amplify (the term charged from the first update)
    seeds, string = ((5, 4, 1), {"string_weight": 3.0}) if base.string_weight else ((1, 2, 3), {})
    base = dataclasses.replace(base, seed=seeds[0])
    cfgs = [base,
            dataclasses.replace(base, seed=seeds[1], personality="relaxed", gamma=0.98, tau=0.01, smooth_weight=5.0,
                                grad_clip_norm=0.5, ttc_guard_weight=10.0, **string),
            dataclasses.replace(base, seed=seeds[2], actor_lr=3e-4, critic_lr=2e-3, smooth_free_jerk_mps3=1.5,
                                ttc_guard_weight=5.0, ttc_guard_leader=True,
                                closing_brake_gain_per_s=0.0 if base.action == "delta" else 2.0)]
    pop = PopulationDDPG(cfgs)
    alone = [PopulationDDPG([c]) for c in cfgs]
    assert len(pop.actor.groups) == 2 and len(alone[0].actor.groups) == 1
    rng = np.random.default_rng(0)
    for step in range(60):
        b = _rows(pop, _raw_batch(rng, 3))
        normals = torch.from_numpy(rng.standard_normal((3, 32, 1)).astype(np.float32))
        pop.update(b, normals)
        for k, agent in enumerate(alone):
            agent.update(b[k:k + 1], normals[k:k + 1])
            for net in ("actor", "critic"):
                assert torch.equal(getattr(pop, net).flat()[k], getattr(agent, net).flat()[0]), (step, k, net)
                assert torch.equal(getattr(pop, f"{net}_target")[k], getattr(agent, f"{net}_target")[0])
    x = torch.from_numpy(pop.inputs(_raw_batch(rng, 3)["obs"], np.zeros((3, 32)))[0])
    acts = pop.act(x, torch.zeros(3, 32, 1))
    for k, agent in enumerate(alone):
        assert torch.equal(acts[k], agent.act(x[k:k + 1], torch.zeros(1, 32, 1))[0])


def test_inert_output_column_and_padding_stay_zero():
    cfg = preset("fast", seed=2)
    ddpg = PopulationDDPG([cfg, dataclasses.replace(cfg, seed=3)])
    rng = np.random.default_rng(2)
    for _ in range(30):
        ddpg.update(_rows(ddpg, _raw_batch(rng, 2)))
    for net in (ddpg.actor, ddpg.critic):
        w1, b1, w2, b2 = net.weights()
        assert torch.all(w2[..., 1] == 0) and torch.all(b2[..., 1] == 0)
        assert torch.all(net.flat()[:, sum(net.sizes[:-1]):] == 0)
        assert net.flat().shape[1] % net.ALIGN == 0


def test_checkpoint_state_rebuilds_the_actor():
    cfg = preset("fast", seed=5)
    ddpg = PopulationDDPG([cfg])
    rng = np.random.default_rng(5)
    for _ in range(5):
        ddpg.update(_rows(ddpg, _raw_batch(rng, 1)))
    state = ddpg.agent_state(0)
    actor = Actor(30)
    actor.load_state_dict(state["actor"])
    obs = rng.uniform(3, 30, (7, 3)).astype(np.float32)
    x, prev = ddpg.inputs(obs, np.zeros(7))
    ours = ddpg.act(torch.from_numpy(x)[None], torch.from_numpy(prev)[None, :, None])[0, :, 0]
    with torch.no_grad():
        theirs = actor(torch.from_numpy(obs))[:, 0]
    torch.testing.assert_close(ours, theirs, rtol=1e-5, atol=1e-5)
    assert set(state) >= {"actor", "critic", "actor_body", "critic_bodies"}
    delta = PopulationDDPG([preset("delta-accel")])
    assert "actor" not in delta.agent_state(0)  # 4 inputs: not the shipped contract
    with pytest.raises(ValueError, match="4 inputs"):
        delta.actor_module(0)


@pytest.mark.bitexact
def test_resume_state_round_trips():
    cfg = preset("td3", seed=6)
    cfgs = [cfg, dataclasses.replace(cfg, seed=7)]
    a, b = PopulationDDPG(cfgs), PopulationDDPG(cfgs)
    rng = np.random.default_rng(6)
    for _ in range(9):
        a.update(_rows(a, _raw_batch(rng, 2)), torch.randn(2, 32, 1))
    b.load_state_dict(a.state_dict())
    batch, normals = _rows(a, _raw_batch(rng, 2)), torch.randn(2, 32, 1)
    a.update(batch, normals)
    b.update(batch, normals)
    assert torch.equal(a.actor.flat(), b.actor.flat()) and torch.equal(a.critic_target, b.critic_target)
    assert a.updates == b.updates == 10


@pytest.mark.bitexact
def test_adam_step_is_the_optimizers_step_bit_for_bit():
    """The lean step (torch.optim's functional Adam on the optimizer's state) is Adam.step()."""
    torch.manual_seed(0)
    a = [torch.randn(3, 192, requires_grad=True), torch.randn(2, 192, requires_grad=True)]
    b = [p.detach().clone().requires_grad_(True) for p in a]
    opts = [torch.optim.Adam([{"params": [p], "lr": lr} for p, lr in zip(ps, (1e-3, 3e-4))], fused=True)
            for ps in (a, b)]
    for _ in range(5):
        grads = [torch.randn_like(p) for p in a]
        for ps in (a, b):
            for p, g in zip(ps, grads):
                p.grad = g.clone()
        opts[0].step()
        adam_step(opts[1])
    for p, q in zip(a, b):
        assert torch.equal(p, q)
    for sa, sb in zip(opts[0].state.values(), opts[1].state.values()):
        assert all(torch.equal(sa[k], sb[k]) for k in ("exp_avg", "exp_avg_sq", "step"))


def test_lr_groups_are_runs_of_equal_values():
    assert lr_groups([1e-3, 1e-3, 3e-4, 1e-3]) == ([2, 1, 1], [1e-3, 3e-4, 1e-3])
