"""The DDPG hyperparameters in one typed config, with named presets.

``paper`` is Table I and section "Exploration Noise of Action" of Zhu et al. (2020)
exactly. Every other preset is a list of deviations from ``paper``, each with its reason
(README "Deviations from the paper"). Units are SI; the source of each default is in
its docstring.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (CleanRL ``Args`` style)."""

    # --- Table I ---------------------------------------------------------------------
    actor_lr: float = 1e-3
    """Adam learning rate of the actor. Table I: 0.001."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic. Table I: 0.001."""
    gamma: float = 0.99
    """Discount factor of the Q-learning target y = r + gamma Q'(s', mu'(s')). Table I: 0.99."""
    batch_size: int = 32
    """Transitions per minibatch gradient update. Table I: 32."""
    replay_size: int = 7000
    """Capacity of the replay memory D (a preallocated ring buffer). Table I: 7000."""
    tau: float = 1e-3
    """Soft target update rate, theta' <- tau theta + (1 - tau) theta'. Table I: 0.001."""
    # --- Exploration noise (section "Exploration Noise of Action") --------------------
    ou_theta: float = 0.15
    """Ornstein-Uhlenbeck mean reversion per step. Paper: 0.15."""
    ou_sigma_mps2: float = 0.2
    """Ornstein-Uhlenbeck noise scale, in m/s^2 (added to the actor's acceleration). Paper: 0.2."""
    ou_dt: float = 1.0
    """OU time increment per environment step (Lillicrap et al.'s implementation uses 1).
    The paper does not state it."""
    # --- Algorithm 1 and section "Training the DDPG Velocity Control Model" ----------
    hidden_units: int = 30
    """Hidden ReLU units of actor and critic. Paper, "Network Architecture": 30."""
    episodes: int = 60
    """One episode = every training event driven once. Paper: 60."""
    updates_per_step: int = 1
    """Gradient updates (critic, actor, targets) per environment step of the vector env.
    Algorithm 1: one per time step."""
    n_envs: int = 1
    """Events driven in parallel (slots of the vectorised env); each finished slot loads the
    next event of the episode. Paper: 1 (events one after another)."""
    evals_per_episode: int = 1
    """Deterministic-policy evaluations per episode (the last one at the episode's end).
    Paper: after each episode."""
    select_on: str = "test"
    """Split on which the best model is chosen: "test" (the paper: "the RL agent generated the
    maximum average step reward on testing data was selected") or "train"."""
    select_metric: str = "reward"
    """How the best model is chosen: "reward" (the paper: highest mean step reward) or
    "quality" (first the quality-bar constraints, jerk included, then the reward)."""
    # --- Deviations (0 / identity / off in ``paper``) ----------------------------------
    obs_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Subtracted from (spacing_m, follower_speed_mps, relative_speed_mps) inside actor and
    critic. Paper: raw values (0)."""
    obs_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Divides the offset observation inside actor and critic. Paper: raw values (1)."""
    accel_scale_mps2: float = 1.0
    """Divides the acceleration at the critic's input. Paper: raw value (1)."""
    warmup_steps: int = 0
    """Environment steps with uniformly random actions (and no updates) before learning.
    Paper: none."""
    grad_clip_norm: float = 0.0
    """Global L2 norm gradients are clipped to per network (0: no clipping). Paper: none."""
    collision_penalty: float = 0.0
    """Extra negative reward at a collision step, training only. Paper: none (0)."""
    jerk_weight: float = 1.0
    """Weight w3 of F_jerk in the training reward (evaluation always uses the paper's 1).
    Paper: 1."""
    smooth_weight: float = 0.0
    """Weight of a policy-smoothness term added to the actor loss: smooth_weight times the mean
    F_jerk, ((mu(s') - mu(s)) / dt)^2 / 3600, over the replayed steps s -> s'. The paper's
    reward charges jerk against the previous acceleration, which is not in the state, so the
    critic cannot attribute it; this term charges the actor directly (CAPS-style temporal
    smoothness, Mysore et al. 2021). Paper: none (0)."""
    shuffle_events: bool = True
    """Drive the training events in a fresh seeded random order each episode (the paper says
    "sequentially" and does not give the order)."""
    seed: int = 1
    """Seeds network initialisation (torch), replay sampling, noise and event order (numpy)."""


PAPER = TrainConfig()

# Scale of the NGSIM observations (training split: spacing 13.9 +- 7.2 m, speed 8.7 +- 2.7
# m/s, relative speed 0.03 +- 0.96 m/s): rounded constants, so they are not data-dependent.
_OBS_OFFSET = (15.0, 9.0, 0.0)
_OBS_SCALE = (10.0, 5.0, 1.0)

FAST = dataclasses.replace(
    PAPER,
    # Raw spacing (up to 90 m) saturates ReLUs and lets the first layer dominate by units;
    # scaling inside the nets (buffers, so the exported ONNX graph carries it) conditions
    # the problem without changing what the policy sees.
    obs_offset=_OBS_OFFSET,
    obs_scale=_OBS_SCALE,
    accel_scale_mps2=3.0,
    # The paper run is unstable after it first reaches a good policy (test reward and jerk
    # swing from episode to episode): a smaller actor step and clipped gradients damp that.
    actor_lr=1e-4,
    grad_clip_norm=1.0,
    # 7000 transitions are 7 % of one episode (the last ~30 events): the critic forgets
    # the rest and the policy chases the latest events. 100k holds a whole episode.
    replay_size=100_000,
    # F_jerk at the bar's 5 m/s^3 is 0.007, too small against F_headway ~0.65 to shape
    # the policy; training with w3 = 10 makes jerk count (evaluation keeps w3 = 1).
    jerk_weight=10.0,
    # ... but the reward's jerk is against the previous acceleration, which the state does
    # not hold, so the critic cannot pin it on an action. Charging the actor directly for
    # the jerk between replayed steps s -> s' keeps |jerk| p99 below the bar throughout.
    smooth_weight=30.0,
    # Evaluating eight times an episode (cheap: all events batched) finds a good policy
    # sooner; selecting on the quality bar, on the training events, keeps jerk a hard
    # objective and leaves the test split unseen by the selection.
    evals_per_episode=8,
    select_on="train",
    select_metric="quality",
    episodes=3,
)

PRESETS: dict[str, TrainConfig] = {"paper": PAPER, "fast": FAST}


def preset(name: str, **overrides: Any) -> TrainConfig:
    """A named preset with some fields replaced."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose from {', '.join(sorted(PRESETS))}")
    return dataclasses.replace(PRESETS[name], **overrides)


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(body: dict[str, Any]) -> TrainConfig:
    names = {f.name: f for f in dataclasses.fields(TrainConfig)}
    unknown = set(body) - set(names)
    if unknown:
        raise ValueError(f"unknown config field(s): {', '.join(sorted(unknown))}")
    kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in body.items()}
    return TrainConfig(**kwargs)


def dumps(cfg: TrainConfig) -> str:
    return json.dumps(to_dict(cfg), indent=1, sort_keys=True) + "\n"



@dataclass(frozen=True)
class QualityBar:
    """The project's quality bar on the test split for the deterministic policy (issue 3).

    The paper reports 8 % of events with minimum TTC < 5 s, headways mostly within 1-2 s,
    jerk within about +-5 m/s^3 and a converged reward of about 0.64.
    """

    max_collisions: int = 0
    max_min_ttc_below_5s_share: float = 0.10
    min_headway_1_2s_share: float = 0.90
    max_jerk_abs_p99_mps3: float = 5.0
    min_mean_step_reward: float = 0.60

    def violations(self, m: dict[str, Any]) -> dict[str, float]:
        """How far each bar is missed (0 where met), in units of the bar's own scale."""
        return {
            "collisions": max(0.0, float(m["collisions"]) - self.max_collisions),
            "min_ttc_below_5s_share": max(0.0, m["min_ttc_below_5s_share"] - self.max_min_ttc_below_5s_share) * 10,
            "headway_1_2s_share": max(0.0, self.min_headway_1_2s_share - m["headway_1_2s_share"]) * 10,
            "jerk_abs_p99_mps3": max(0.0, m["jerk_abs_p99_mps3"] - self.max_jerk_abs_p99_mps3) / 5,
            "mean_step_reward": max(0.0, self.min_mean_step_reward - m["mean_step_reward"]) * 10,
        }

    def passes(self, m: dict[str, Any]) -> bool:
        return not any(self.violations(m).values())


QUALITY_BAR = QualityBar()


def selection_score(m: dict[str, Any], metric: str, bar: QualityBar = QUALITY_BAR) -> float:
    """Higher is better. "reward": the paper's mean step reward. "quality": every model that
    meets the bar ranks above every model that does not (then by reward); failing models
    rank by how far they miss, so jerk cannot be traded for reward."""
    reward = float(m["mean_step_reward"])
    if metric == "reward":
        return reward if math.isfinite(reward) else -math.inf
    if metric != "quality":
        raise ValueError(f"unknown select_metric {metric!r}")
    miss = sum(bar.violations(m).values())
    if not math.isfinite(miss) or not math.isfinite(reward):
        return -math.inf
    return reward if miss == 0 else reward - 1.0 - miss
