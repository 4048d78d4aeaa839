"""The DDPG update of Zhu et al. (2020), Algorithm 1, for a population of K agents at once.

PyTorch does the learning: the losses are written once, autograd differentiates them and
``torch.optim.Adam`` steps the weights (CleanRL's ``ddpg_continuous_action.py`` is the
model). Each agent's networks are one slice of a ``train.rl.networks.BatchedMLP``, so one
batched matrix product serves all agents, and every loss is a sum over agents of that
agent's own mean: agent k's gradients are exactly those it would get alone (tested:
tests/train/rl/test_ddpg.py, batched = unbatched step for step, bit for bit, on oneMKL's reproducible
branch, which importing ``train`` selects: train/rl/numerics.py). Agents may differ in
every hyperparameter that does not change a tensor's shape (``train.rl.config.STRUCTURAL``);
agents with different learning rates get their own Adam parameter groups.

Per minibatch (comments below use Algorithm 1's words): set y_i = r_i + gamma
Q'(s_i+1, mu'(s_i+1)); update the critic by minimising mean (y_i - Q(s_i, a_i))^2; update
the actor by the sampled policy gradient; update the target networks softly with tau. A
collision (terminal) does not bootstrap; the end of an event does. The TD3 options (twin
critics, target-policy smoothing, a delayed actor) and the jerk options (a smoother controller) are
switches of ``train.rl.config.TrainConfig``.

The networks take scaled inputs, x = (s - obs_offset) / obs_scale and a / accel_scale
(``inputs``: applied once, where states enter the learner and the replay memory); the
exported ``train.rl.networks.Actor`` carries the same scaling in its buffers.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch.optim.adam import adam as functional_adam

from runtime import constants as C
from train.rl import closing_brake
from train.rl import replay_memory as R
from train.rl.config import TrainConfig
from train.rl.networks import OBS_DIM, Actor, BatchedMLP, Critic, mlp
from train.rl.string_penalty import StringPenalty
from train.rl.ttc_guard import excess_mps2, leader_accel_mps2


def actor_inputs(cfg: TrainConfig) -> int:
    """Inputs of the actor: the state, plus the previous acceleration for a "delta" action."""
    return OBS_DIM + (cfg.action == "delta")


def critic_inputs(cfg: TrainConfig) -> int:
    """Inputs of the critic: the state and the acceleration, plus the previous acceleration
    when it is to see the jerk (``critic_prev_accel``, or a "delta" action)."""
    return OBS_DIM + 1 + (cfg.action == "delta" or cfg.critic_prev_accel)


def init_bodies(cfg: TrainConfig) -> list:
    """torch's default initialisation of [actor, critic(, second critic)], seeded by the
    agent's seed (the same draws as ``Actor()`` then ``Critic()``); with a closing-speed brake, the actor's
    unit of it set afterwards (train/rl/closing_brake.py)."""
    torch.manual_seed(cfg.seed)
    bodies = [mlp(actor_inputs(cfg), cfg.hidden_units), mlp(critic_inputs(cfg), cfg.hidden_units)]
    if cfg.twin_critics:
        bodies.append(mlp(critic_inputs(cfg), cfg.hidden_units))
    if cfg.closing_brake_gain_per_s:
        closing_brake.set_brake(bodies[0], cfg.closing_brake_gain_per_s, cfg.closing_brake_free_mps, cfg.obs_offset,
                                cfg.obs_scale)
    return bodies


def lr_groups(values: Sequence[float]) -> tuple[list[int], list[float]]:
    """Runs of equal consecutive values: (run lengths, the value of each run)."""
    sizes: list[int] = []
    lrs: list[float] = []
    for v in values:
        if lrs and lrs[-1] == v:
            sizes[-1] += 1
        else:
            sizes.append(1)
            lrs.append(v)
    return sizes, lrs


class PopulationDDPG:
    """Actors, critics, their targets and optimisers of K agents, with one update rule."""

    def __init__(self, configs: Sequence[TrainConfig], device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32) -> None:
        self.configs = tuple(configs)
        cfg = self.configs[0]
        self.cfg, self.k, self.device, self.dtype = cfg, len(configs), torch.device(device), dtype
        self.twin, self.delta = cfg.twin_critics, cfg.action == "delta"
        self.critic_in = critic_inputs(cfg)
        # Randomly initialise critic Q(s, a | theta^Q) and actor mu(s | theta^mu), each agent from its seed
        bodies = [init_bodies(c) for c in self.configs]
        critic_cfgs = list(self.configs) * (2 if self.twin else 1)  # agent k's second critic is row K + k
        a_sizes, a_lrs = lr_groups([c.actor_lr for c in self.configs])
        c_sizes, c_lrs = lr_groups([c.critic_lr for c in critic_cfgs])
        critic_bodies = [b[1] for b in bodies] + ([b[2] for b in bodies] if self.twin else [])
        self.actor = BatchedMLP([b[0] for b in bodies], a_sizes, dtype, self.device)
        self.critic = BatchedMLP(critic_bodies, c_sizes, dtype, self.device)
        # Initialise target networks Q' and mu' with weights theta' <- theta
        self.actor_target = self.actor.flat().detach().clone()
        self.critic_target = self.critic.flat().detach().clone()
        self.actor_target_w, self.critic_target_w = self.actor.weights(self.actor_target), \
            self.critic.weights(self.critic_target)
        # The (first) critic as the actor's loss sees it, held fixed: views of its live weights
        # (rebuilt per update where the agents sit in several groups, whose concatenation is a copy)
        self._critic_fixed = self._fixed_critic() if len(self.critic.groups) == 1 else None
        # ... and the actor as the environment sees it (no gradient): views of its live weights
        self._actor_live = self.actor.weights(self.actor.flat().detach()) if len(self.actor.groups) == 1 else None
        self._train_views()
        self.actor_opt = torch.optim.Adam([{"params": [g], "lr": lr} for g, lr in zip(self.actor.groups, a_lrs)],
                                          fused=True)
        self.critic_opt = torch.optim.Adam([{"params": [g], "lr": lr} for g, lr in zip(self.critic.groups, c_lrs)],
                                           fused=True)

        def per_agent(values: Sequence[float], rows: int = 1, dims: int = 3) -> torch.Tensor:
            """A 0-dim tensor when every agent has the same value, else a tensor [K, 1(, 1)] that
            broadcasts. (Constants are tensors of the learner's dtype: a Python float in a torch
            operation costs a conversion of its own, as much as the operation on these tiny nets.)"""
            if len(set(values)) == 1:
                return torch.tensor(float(values[0]), dtype=dtype, device=self.device)
            return torch.tensor(list(values) * rows, dtype=dtype, device=self.device).view(-1, *[1] * (dims - 1))

        def const(value: float) -> torch.Tensor:
            return torch.tensor(value, dtype=dtype, device=self.device)

        field = lambda name: [getattr(c, name) for c in self.configs]  # noqa: E731
        # Inside the update every acceleration is in the networks' units, a / accel_scale
        self.accel_scale = float(cfg.accel_scale_mps2)
        scaled = lambda values: [v / self.accel_scale for v in values]  # noqa: E731
        self.gamma, self.delta_max = per_agent(field("gamma")), per_agent(scaled(field("delta_accel_max_mps2")))
        rows = 2 if self.twin else 1
        self.tau_actor, self.tau_critic = per_agent(field("tau"), 1, 2), per_agent(field("tau"), rows, 2)
        self.clip_actor = per_agent(field("grad_clip_norm"), 1, 2)
        self.clip_critic = per_agent(field("grad_clip_norm"), rows, 2)
        self.use_clip = any(c > 0 for c in field("grad_clip_norm"))
        # smooth_weight times the mean F_jerk of mu(s) -> mu(s'): ((mu(s') - mu(s)) / dt)^2 / 3600
        self.smooth = per_agent([w * self.accel_scale**2 / (C.DT_S**2 * C.JERK_BASE_M2PS6)
                                 for w in field("smooth_weight")])
        self.use_smooth = any(w > 0 for w in field("smooth_weight"))
        self.smooth_free = per_agent(scaled([j * C.DT_S for j in field("smooth_free_jerk_mps3")]))  # per step
        self.use_smooth_free = any(j > 0 for j in field("smooth_free_jerk_mps3"))
        self.target_noise, self.target_clip = per_agent(scaled(field("target_noise_mps2"))), \
            per_agent(scaled(field("target_noise_clip_mps2")))
        self.target_clip_neg = -self.target_clip
        self.use_target_noise = any(w > 0 for w in field("target_noise_mps2"))
        self.obs_offset = np.asarray(cfg.obs_offset, dtype=np.float64)
        self.obs_scale = np.asarray(cfg.obs_scale, dtype=np.float64)
        self.np_dtype = np.float32 if dtype == torch.float32 else np.float64
        self._one, self._inv_batch = const(1.0), const(1.0 / cfg.batch_size)
        self._accel_scale = const(self.accel_scale)
        self._accel_max, self._accel_min = const(C.ACCEL_MAX_MPS2 / self.accel_scale), \
            const(C.ACCEL_MIN_MPS2 / self.accel_scale)
        self._obs_offset_t = torch.tensor(self.obs_offset, dtype=dtype, device=self.device)
        self._obs_scale_t = torch.tensor(self.obs_scale, dtype=dtype, device=self.device)
        self.string = StringPenalty(field("string_weight"), cfg.string_delay_s, cfg.string_lag_s, dtype,
                                    self.device) if any(w > 0 for w in field("string_weight")) else None
        self.ttc_guard = per_agent(field("ttc_guard_weight"))
        self.use_ttc_guard = any(w > 0 for w in field("ttc_guard_weight"))
        self.ttc_guard_leader = per_agent([float(b) for b in field("ttc_guard_leader")])
        self.use_ttc_guard_leader = any(field("ttc_guard_leader"))
        self.ttc_guard_ttc = per_agent(field("ttc_guard_ttc_s"))
        # The closing-speed brake's unit takes no gradient (train/rl/closing_brake.py): a 0/1 mask per actor group
        self._actor_grad_masks = self._brake_masks() if any(field("closing_brake_gain_per_s")) else None
        self.updates = 0

    def _brake_masks(self) -> list[torch.Tensor]:
        """Per actor group [K_g, P]: 0 at the brake's entries of the agents that have one, else 1."""
        mask = torch.ones_like(self.actor.flat(), requires_grad=False)
        entries = self.actor.unit_entries(closing_brake.UNIT)
        for k, c in enumerate(self.configs):
            if c.closing_brake_gain_per_s:
                mask[k, entries] = 0.0
        return [mask[a:b].detach().clone() for a, b in self.actor.bounds]

    def _train_views(self) -> None:
        """Actor and critic as the losses train them: views of the leaves, built once (a view's
        backward saves no tensor, so one view serves every update; agents in several groups are
        concatenated per update). Rebuilt after the leaves are overwritten (``load_state_dict``)."""
        self._actor_w = self.actor.weights() if len(self.actor.groups) == 1 else None
        self._critic_w = self.critic.weights() if len(self.critic.groups) == 1 else None

    # --- the networks as functions of the scaled state ---------------------------------------
    def inputs(self, obs: np.ndarray, accel_mps2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled network inputs, in the learner's dtype: x = (obs - obs_offset) / obs_scale and
        a / accel_scale."""
        x = ((np.asarray(obs, dtype=np.float64) - self.obs_offset) / self.obs_scale).astype(self.np_dtype)
        return x, (np.asarray(accel_mps2, dtype=np.float64) / self.accel_scale).astype(self.np_dtype)

    def _mu(self, x: torch.Tensor, prev: torch.Tensor, weights: Sequence[torch.Tensor] | None = None
            ) -> torch.Tensor:
        """mu(s) / accel_scale [K, B, 1] for scaled states x [K, B, 3] and previous accelerations
        prev [K, B, 1] (scaled; used by a "delta" actor only)."""
        weights = self.actor.weights() if weights is None else weights
        if not self.delta:
            return torch.tanh(self.actor.forward(x, weights)) * self._accel_max
        u = torch.tanh(self.actor.forward(torch.cat([x, prev], -1), weights))
        return torch.clamp(prev + self.delta_max * u, self._accel_min, self._accel_max)

    def policy(self, x: torch.Tensor, prev: torch.Tensor, weights: Sequence[torch.Tensor] | None = None
               ) -> torch.Tensor:
        """mu(s) in m/s^2 [K, B, 1] (see ``_mu``)."""
        return self._mu(x, prev, weights) * self._accel_scale

    def physical_policy(self, weights: Sequence[torch.Tensor] | None = None):
        """mu as a function of physical states [K, M, 3] (m, m/s, m/s) to m/s^2 [K, M, 1] (an
        "accel" actor), differentiable in ``weights`` (default: the online actor)."""
        return lambda obs: self.policy(self._physical_inputs(obs), None, weights)

    def _physical_inputs(self, obs: torch.Tensor) -> torch.Tensor:
        """The network inputs x = (obs - obs_offset) / obs_scale of physical states, as tensors."""
        return (obs - self._obs_offset_t) / self._obs_scale_t

    def _physical_states(self, x: torch.Tensor) -> torch.Tensor:
        """Physical states obs = x * obs_scale + obs_offset of network inputs (``_physical_inputs`` inverted)."""
        return x * self._obs_scale_t + self._obs_offset_t

    def physical_jacobian(self, weights: Sequence[torch.Tensor] | None = None):
        """d mu / d state of an "accel" actor at physical states [K, M, 3], exactly: the one-hidden-layer
        network's a = a_max tanh(u), u = w2 . relu(w1 x + b1) + b2 with x the scaled state, so
        da/ds_i = a_max (1 - tanh^2 u) sum_j w2_j [hidden j active] w1_ij / obs_scale_i, differentiable in
        ``weights`` (default: the online actor). [K, M, 3] in (1/s^2, 1/s, 1/s)."""
        def jacobian(obs: torch.Tensor) -> torch.Tensor:
            w1, b1, w2, b2 = self.actor.weights() if weights is None else weights
            pre = torch.baddbmm(b1, self._physical_inputs(obs), w1)
            u = torch.baddbmm(b2, torch.relu(pre), w2)[..., :1]
            du_dx = torch.bmm((pre > 0).to(pre.dtype) * w2[:, None, :, 0], w1.transpose(1, 2))
            return self._accel_max * self._accel_scale * (1.0 - torch.tanh(u).square()) * du_dx / self._obs_scale_t
        return jacobian

    def _q(self, x: torch.Tensor, accel: torch.Tensor, prev: torch.Tensor, weights) -> torch.Tensor:
        """Q(s, a) (a scaled) of the critic(s) in ``weights``; twin critics: both, stacked
        (``weights`` of 2K rows get the inputs twice)."""
        xa = torch.cat([x, accel, prev] if self.critic_in > OBS_DIM + 1 else [x, accel], -1)
        return self.critic.forward(torch.cat([xa, xa]) if len(weights[0]) > self.k else xa, weights)

    def _fixed_critic(self) -> tuple[torch.Tensor, ...]:
        return self.critic.weights(self.critic.flat().detach()[: self.k])

    @torch.no_grad()
    def act(self, x: torch.Tensor, prev: torch.Tensor | None) -> torch.Tensor:
        """The deterministic policy mu(s) [K, n, 1] in m/s^2 (exploration noise is added by the
        caller); ``prev`` (scaled previous accelerations) is needed by a "delta" actor only."""
        return self.policy(x, prev, self._actor_live)

    # --- one gradient update of every agent (Algorithm 1) -----------------------------------
    def update(self, batch: torch.Tensor, target_normals: torch.Tensor | None = None) -> None:
        """One update of critic, actor and targets from a minibatch [K, B, replay.COLS];
        ``target_normals`` [K, B, 1] are the agents' draws for target-policy smoothing."""
        x, prev, next_x, next_prev = batch[..., R.X], batch[..., R.PREV_ACCEL], batch[..., R.NEXT_X], \
            batch[..., R.NEXT_PREV_ACCEL]
        k, n = self.k, batch.shape[1]
        with torch.no_grad():
            # Set y_i = r_i + gamma Q'(s_i+1, mu'(s_i+1 | theta^mu') | theta^Q'); a collision does not bootstrap
            next_accel = self._mu(next_x, next_prev, self.actor_target_w)
            if self.use_target_noise:
                noise = torch.clamp(target_normals * self.target_noise, self.target_clip_neg, self.target_clip)
                next_accel = torch.clamp(next_accel + noise, self._accel_min, self._accel_max)
            q_next = self._q(next_x, next_accel, next_prev, self.critic_target_w)
            if self.twin:
                q_next = torch.minimum(q_next[:k], q_next[k:])
            y = batch[..., R.REWARD] + self.gamma * (self._one - batch[..., R.TERMINAL]) * q_next
            if self.twin:
                y = torch.cat([y, y])
        # Update the critic by minimising L = 1/N sum_i (y_i - Q(s_i, a_i | theta^Q))^2
        xa = batch[..., : self.critic_in]
        q = self.critic.forward(torch.cat([xa, xa]) if self.twin else xa, self._critic_w or self.critic.weights())
        _zero_grad(self.critic)
        (F.mse_loss(q, y, reduction="sum") * self._inv_batch).backward()  # the sum of each agent's mean
        if self.use_clip:
            _clip_per_agent(self.critic, self.clip_critic)
        adam_step(self.critic_opt)
        self.updates += 1
        if self.updates % self.cfg.policy_delay:
            return
        # Update the actor policy using the sampled policy gradient: maximise Q(s_i, mu(s_i))
        actor_w = self._actor_w or self.actor.weights()
        both = self._mu(torch.cat([x, next_x], 1), torch.cat([prev, next_prev], 1), actor_w) if self.use_smooth \
            else self._mu(x, prev, actor_w)
        mu = both[:, :n]
        critic = self._critic_fixed if self._critic_fixed is not None else self._fixed_critic()
        q_mu = self._q(x, mu, prev, critic).sum()
        actor_loss = -q_mu
        if self.use_smooth:
            change = both[:, n:] - mu
            if self.use_smooth_free:  # only the jerk above the free part is charged
                change = torch.relu(change.abs() - self.smooth_free)
            actor_loss = (self.smooth * change.square()).sum() + actor_loss
        if self.use_ttc_guard:  # braking where the TTC falls under the guard's horizon (train/rl/ttc_guard.py)
            obs = self._physical_states(x)
            leader = leader_accel_mps2(obs, self._physical_states(next_x)) * self.ttc_guard_leader \
                if self.use_ttc_guard_leader else 0.0
            excess = excess_mps2(obs[..., :1], obs[..., 2:3], mu * self._accel_scale, leader, self.ttc_guard_ttc)
            actor_loss = (self.ttc_guard * excess).sum() + actor_loss
        actor_loss = actor_loss * self._inv_batch
        if self.string is not None:  # the car-to-car gain of mu's linearisation (train/rl/string_penalty.py)
            actor_loss = actor_loss + self.string.loss(self.physical_policy(actor_w), self.physical_jacobian(actor_w),
                                                       self.updates)
        _zero_grad(self.actor)
        actor_loss.backward()
        if self._actor_grad_masks is not None:
            for leaf, mask in zip(self.actor.groups, self._actor_grad_masks):
                leaf.grad.mul_(mask)
        if self.use_clip:
            _clip_per_agent(self.actor, self.clip_actor)
        adam_step(self.actor_opt)
        # Update the target networks: theta' <- tau theta + (1 - tau) theta'
        with torch.no_grad():
            self.actor_target.lerp_(self.actor.flat(), self.tau_actor)
            self.critic_target.lerp_(self.critic.flat(), self.tau_critic)

    # --- the weights of one agent, and resume --------------------------------------------------
    def actor_module(self, k: int, actor_flat: torch.Tensor | None = None) -> Actor:
        """Agent k's actor (the learner's, or its row of ``actor_flat``) as
        ``train.rl.networks.Actor`` (float32, CPU; the exported model)."""
        cfg = self.configs[k]
        if self.delta:
            raise ValueError("an actor with action 'delta' has 4 inputs: it is no train.rl.networks.Actor")
        actor = Actor(cfg.hidden_units, obs_offset=list(cfg.obs_offset), obs_scale=list(cfg.obs_scale))
        actor.body.load_state_dict(self.actor.body_state(self.actor.flat() if actor_flat is None else actor_flat, k))
        return actor.eval()

    def agent_state(self, k: int, actor_flat: torch.Tensor | None = None) -> dict:
        """Agent k's networks for a checkpoint: ``actor`` / ``critic`` as the state_dicts of
        ``Actor`` / ``Critic`` where those fit the shape, and the bodies' state_dicts."""
        cfg = self.configs[k]
        actor_flat = self.actor.flat() if actor_flat is None else actor_flat
        critic_flat = self.critic.flat()
        out: dict = {"actor_body": self.actor.body_state(actor_flat, k)}
        if not self.delta:
            out["actor"] = self.actor_module(k, actor_flat).state_dict()
        critics = [self.critic.body_state(critic_flat, k)]
        if self.twin:
            critics.append(self.critic.body_state(critic_flat, self.k + k))
        if self.critic_in == OBS_DIM + 1:
            critic = Critic(cfg.hidden_units, list(cfg.obs_offset), list(cfg.obs_scale), cfg.accel_scale_mps2)
            critic.body.load_state_dict(critics[0])
            out["critic"] = critic.state_dict()
        out["critic_bodies"] = critics
        return out

    def state_dict(self) -> dict:
        return {"actor": self.actor.flat().detach().cpu().clone(), "critic": self.critic.flat().detach().cpu().clone(),
                "actor_target": self.actor_target.cpu().clone(), "critic_target": self.critic_target.cpu().clone(),
                "actor_opt": copy.deepcopy(self.actor_opt.state_dict()),
                "critic_opt": copy.deepcopy(self.critic_opt.state_dict()), "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_(state["actor"].to(self.device))
        self.critic.load_(state["critic"].to(self.device))
        self._train_views()
        with torch.no_grad():
            self.actor_target.copy_(state["actor_target"])
            self.critic_target.copy_(state["critic_target"])
        for name in ("actor_opt", "critic_opt"):
            getattr(self, name).load_state_dict(state[name])
            _check_adam_state(getattr(self, name), name)
        self.updates = int(state["updates"])


def _check_adam_state(opt: torch.optim.Adam, name: str) -> None:
    """The moments Adam loaded fit the weights they step: ``exp_avg`` and ``exp_avg_sq`` of each
    parameter's shape and dtype, ``step`` a finite count >= 0 (``Optimizer.load_state_dict``
    takes any tensors, and a wrong one would fail steps later, mid-training). ValueError names it."""
    for g, group in enumerate(opt.param_groups):
        for param in group["params"]:
            st = opt.state.get(param)
            if not st:
                continue
            for key in ("exp_avg", "exp_avg_sq"):
                moment = st.get(key)
                fits = isinstance(moment, torch.Tensor) and moment.shape == param.shape
                if not (fits and moment.dtype == param.dtype):
                    got = (f"{moment.dtype} {tuple(moment.shape)}" if isinstance(moment, torch.Tensor)
                           else type(moment).__name__)
                    raise ValueError(f"learner/{name}/state/{g}/{key} is {got}, expected {param.dtype} "
                                     f"{tuple(param.shape)}")
            step = st.get("step")
            try:
                count = float(step)  # a one-element tensor or a number; anything else is no count
            except (TypeError, ValueError, RuntimeError):
                count = math.nan
            if not (math.isfinite(count) and count >= 0):
                raise ValueError(f"learner/{name}/state/{g}/step is {step!r}, expected a count >= 0")


def adam_step(opt: torch.optim.Adam) -> None:
    """``opt.step()``, through ``torch.optim.adam.adam``, torch.optim's functional Adam, on the
    optimizer's own state: the same fused kernel and state, without the per-call profiler and
    hook bookkeeping of ``Optimizer.step``, which on networks this small costs ten times the
    kernel (tests/train/rl/test_ddpg.py checks the two bit for bit). The first step, which creates the
    state, is ``opt.step()`` itself."""
    group0 = opt.param_groups[0]
    if not opt.state.get(group0["params"][0]):
        opt.step()
        return
    for group in opt.param_groups:
        params = [p for p in group["params"] if p.grad is not None]
        states = [opt.state[p] for p in params]
        beta1, beta2 = group["betas"]
        functional_adam(params, [p.grad for p in params], [st["exp_avg"] for st in states],
                        [st["exp_avg_sq"] for st in states], [], [st["step"] for st in states],
                        fused=group["fused"], amsgrad=False, beta1=beta1, beta2=beta2, lr=group["lr"],
                        weight_decay=group["weight_decay"], eps=group["eps"], maximize=False)


def _zero_grad(net: BatchedMLP) -> None:
    """``optimizer.zero_grad()`` (set_to_none) for the leaves of ``net``, without its
    profiler bookkeeping, which costs as much as the rest of a tiny network's step."""
    for leaf in net.groups:
        leaf.grad = None


def _clip_per_agent(net: BatchedMLP, max_norm: torch.Tensor) -> None:
    """torch.nn.utils.clip_grad_norm_ for each agent's network on its own (0: no clipping)."""
    for leaf, (a, b) in zip(net.groups, net.bounds):
        g = leaf.grad
        limit = max_norm if max_norm.dim() == 0 else max_norm[a:b]
        coef = (limit / (torch.linalg.vector_norm(g, dim=1, keepdim=True) + 1e-6)).clamp_(max=1.0)
        g.mul_(torch.where(limit > 0, coef, 1.0))
