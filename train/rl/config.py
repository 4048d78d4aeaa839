"""The DDPG hyperparameters of one agent in one typed config, with named presets.

``paper`` is Table I and section "Exploration Noise of Action" of Zhu et al. (2020)
exactly. Every other preset is a list of deviations, each with its reason (docs/deviations
list). Units are SI; the source of each default is in its docstring, and ``cf-train
--help`` is generated from these docstrings (``field_docs``).

A population is a tuple of configs trained in lockstep (``train.rl.population``): they may
differ in every field except the ``STRUCTURAL`` ones, which fix the shape of the tensors
and the schedule that all agents share.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
from dataclasses import dataclass
from functools import cache
from typing import Any

from runtime.controllers.acc import CLOSING_BRAKE_FREE_MPS
from runtime.scoring.reward import PERSONALITIES, RewardConfig, personality_reward


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides the training of one agent (CleanRL ``Args`` style)."""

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
    """Capacity of the replay memory D of each agent (a preallocated ring buffer). Table I: 7000."""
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
    """Training length in episodes; one episode is as many environment steps as driving every
    training event once. Paper: 60."""
    updates_per_step: int = 1
    """Gradient updates (critic, actor, targets) per step of the agent's env slots.
    Algorithm 1: one per time step."""
    n_envs: int = 1
    """Events each agent drives in parallel (its slots of the vectorised env); a finished slot
    loads the agent's next event. Paper: 1 (events one after another)."""
    evals_per_episode: int = 1
    """Deterministic-policy evaluations per episode, evenly spaced in environment steps.
    Paper: after each episode."""
    select_on: str = "validation"
    """Split on which the best model is chosen: "validation" (test stays unseen until it is
    scored once, at the end) or "test", the paper's protocol ("the RL agent generated the
    maximum average step reward on testing data was selected"), offered by `cf-train` only
    with the paper preset."""
    select_metric: str = "reward"
    """How the best model is chosen: "reward" (the paper: highest mean step reward),
    "quality" (first the bounds of the agent's quality bar, runtime.scoring.quality, then reward) or
    "margin" (first the bounds, then the most room inside the closest one)."""
    # --- The reward (runtime/scoring/reward.py) -------------------------------------------------
    personality: str = "paper"
    """Driving personality of the training reward: "paper" (the paper's headway feature,
    mode 1.26 s) or relaxed / standard / aggressive (openpilot's 1.75 / 1.45 / 1.25 s target
    gaps as the lognormal's mode, sigma unchanged). Also picks the agent's quality bar."""
    ttc_weight: float = 1.0
    """Weight w1 of F_TTC in the training reward (evaluation always uses the paper's 1).
    Paper: 1."""
    jerk_weight: float = 1.0
    """Weight w3 of F_jerk in the training reward (evaluation always uses the paper's 1).
    Paper: 1."""
    collision_penalty: float = 0.0
    """Extra negative reward at a collision step, training only. Paper: none (0)."""
    # --- Deviations (0 / identity / off in ``paper``) ----------------------------------
    obs_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Subtracted from (spacing_m, follower_speed_mps, relative_speed_mps) inside actor and
    critic. Paper: raw values (0)."""
    obs_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Divides the offset observation inside actor and critic. Paper: raw values (1)."""
    accel_scale_mps2: float = 1.0
    """Divides accelerations at the networks' inputs. Paper: raw value (1)."""
    warmup_steps: int = 0
    """Environment steps per slot with uniformly random actions (and no updates) before
    learning. Paper: none."""
    grad_clip_norm: float = 0.0
    """Global L2 norm each network's gradient is clipped to (0: no clipping). Paper: none."""
    smooth_weight: float = 0.0
    """Weight of a policy-smoothness term added to the actor loss: smooth_weight times the mean
    F_jerk, ((mu(s') - mu(s)) / dt)^2 / 3600, over the replayed steps s -> s' (CAPS-style
    temporal smoothness, Mysore et al. 2021). Paper: none (0)."""
    smooth_free_jerk_mps3: float = 0.0
    """Jerk the smoothness term leaves free, in m/s^3: it charges only the part of
    |mu(s') - mu(s)| / dt above this (a hinge), so quick reactions up to it cost nothing.
    0: every change is charged."""
    critic_prev_accel: bool = False
    """The critic also sees the previous (realised) acceleration. The reward's jerk term is
    charged against it, so with it in the critic's input the jerk becomes a real objective
    that the critic can attribute to the action; the actor still sees only the state.
    Paper: off."""
    action: str = "accel"
    """What the actor outputs: "accel", the acceleration (the paper, and the ONNX contract), or
    "delta", a change of acceleration of at most delta_accel_max_mps2 per step (the actor then
    also sees the previous acceleration: a smoother action by construction, not shippable
    under the [N, 3] -> accel contract)."""
    delta_accel_max_mps2: float = 0.3
    """Largest change of acceleration per step with action "delta", in m/s^2 (0.3 per 0.1 s
    bounds the jerk at 3 m/s^3)."""
    twin_critics: bool = False
    """TD3 (Fujimoto et al. 2018): two critics, the target takes the smaller of their values.
    Paper: one critic."""
    target_noise_mps2: float = 0.0
    """TD3's target-policy smoothing: Gaussian noise of this sigma (m/s^2) added to mu'(s')
    in the target, clipped at target_noise_clip_mps2. Paper: none (0)."""
    target_noise_clip_mps2: float = 0.5
    """Clip of the target-policy smoothing noise, in m/s^2."""
    policy_delay: int = 1
    """Critic updates per actor and target update (TD3: 2). Paper: 1."""
    shuffle_events: bool = True
    """Drive the training events in a fresh seeded random order each episode (the paper says
    "sequentially" and does not give the order)."""
    train_actuator_delay_s: float = 0.0
    """The training car's actuator delay in seconds (runtime.plant; the policy acts on its
    readings, the command acts this much later). Paper: 0, the ideal plant."""
    train_actuator_lag_s: float = 0.0
    """The training car's first-order actuator lag in seconds, after the delay. Paper: 0."""
    string_weight: float = 0.0
    """Weight of the string-stability term of the actor's loss (train/rl/string_penalty.py): the
    mean over probe states near the policy's equilibria of relu(peak over frequency of |Gamma| - 1),
    |Gamma| the car-to-car speed gain of the policy's linearisation behind the string car's
    delay and lag. Paper: none (0)."""
    string_delay_s: float = 0.2
    """Actuator delay of the car the string term assumes, in seconds (whole periods; cf-platoon's
    default)."""
    string_lag_s: float = 0.3
    """First-order actuator lag of the car the string term assumes, in seconds (cf-platoon's default)."""
    ttc_guard_weight: float = 0.0
    """Weight of the TTC guard of the actor's loss (train/rl/ttc_guard.py): the mean over the minibatch of
    relu(mu(s) - a_req) at the replayed states closing in with a TTC in (0, ttc_guard_ttc_s], a_req = -c^2 / g
    (g the gap, c the closing speed; see ttc_guard_leader) the braking that stops the TTC from falling.
    Paper: none (0)."""
    ttc_guard_leader: bool = False
    """The TTC guard's braking needed takes the leader's acceleration over the replayed transition, a_l - c^2 / g,
    instead of -c^2 / g (a leader at constant speed)."""
    ttc_guard_ttc_s: float = 7.0
    """The TTC under which the TTC guard charges, in seconds (the paper's F_TTC threshold by default)."""
    closing_brake_gain_per_s: float = 0.0
    """Gain of the actor's closing-speed brake (train/rl/closing_brake.py): one of its hidden units set, and never
    trained, so that it brakes this many m/s^2 more per m/s of closing speed beyond closing_brake_free_mps (before
    the tanh bends it). Paper: none (0)."""
    closing_brake_free_mps: float = CLOSING_BRAKE_FREE_MPS
    """The closing speed up to which the closing-speed brake is silent, in m/s (above the string term's probes)."""
    seed: int = 1
    """Seeds the agent's network initialisation (torch) and its own random streams (numpy):
    noise, replay sampling, event order."""

    def __post_init__(self) -> None:
        checks = (
            (self.personality in PERSONALITIES, f"personality must be one of {', '.join(PERSONALITIES)}"),
            (self.select_on in ("validation", "test"), "select_on must be 'validation' or 'test'"),
            (self.select_metric in ("reward", "quality", "margin"),
             "select_metric must be 'reward', 'quality' or 'margin'"),
            (self.action in ("accel", "delta"), "action must be 'accel' or 'delta'"),
            (min(self.batch_size, self.replay_size, self.hidden_units, self.episodes, self.updates_per_step,
                 self.n_envs, self.evals_per_episode, self.policy_delay) >= 1,
             "batch_size, replay_size, hidden_units, episodes, updates_per_step, n_envs, evals_per_episode and "
             "policy_delay must be >= 1"),
            (self.actor_lr > 0 and self.critic_lr > 0, "learning rates must be > 0"),
            (0.0 <= self.gamma <= 1.0 and 0.0 < self.tau <= 1.0, "gamma must be in [0, 1] and tau in (0, 1]"),
            (min(self.warmup_steps, self.grad_clip_norm, self.smooth_weight, self.target_noise_mps2,
                 self.ou_sigma_mps2, self.smooth_free_jerk_mps3) >= 0,
             "warmup_steps, grad_clip_norm, smooth_weight, smooth_free_jerk_mps3, target_noise_mps2 and "
             "ou_sigma_mps2 must be >= 0"),
            (self.accel_scale_mps2 > 0 and all(s > 0 for s in self.obs_scale) and self.delta_accel_max_mps2 > 0,
             "accel_scale_mps2, obs_scale and delta_accel_max_mps2 must be > 0"),
            (self.seed >= 0, "seed must be >= 0"),
            (min(self.train_actuator_delay_s, self.train_actuator_lag_s, self.string_weight, self.string_delay_s,
                 self.string_lag_s, self.ttc_guard_weight, self.closing_brake_gain_per_s,
                 self.closing_brake_free_mps) >= 0 and self.ttc_guard_ttc_s > 0,
             "train_actuator_delay_s, train_actuator_lag_s, string_weight, string_delay_s, string_lag_s, "
             "ttc_guard_weight, closing_brake_gain_per_s and closing_brake_free_mps must be >= 0, and "
             "ttc_guard_ttc_s > 0"),
            (self.closing_brake_gain_per_s == 0 or self.action == "accel",
             "closing_brake_gain_per_s needs action 'accel'"),
            (self.string_weight == 0 or self.action == "accel", "string_weight needs action 'accel'"),
        )
        for ok, message in checks:
            if not ok:
                raise ValueError(f"TrainConfig: {message}")

    def reward_config(self) -> RewardConfig:
        """The training reward: the personality's headway mode, this config's TTC and jerk
        weights and collision penalty."""
        return personality_reward(self.personality, w_ttc=self.ttc_weight, w_jerk=self.jerk_weight,
                                  collision_penalty=self.collision_penalty)

    def eval_reward_config(self) -> RewardConfig:
        """The reward the agent is scored with: its personality, the paper's weights."""
        return personality_reward(self.personality)


STRUCTURAL: tuple[str, ...] = (
    "batch_size", "replay_size", "hidden_units", "episodes", "updates_per_step", "n_envs", "evals_per_episode",
    "select_on", "obs_offset", "obs_scale", "accel_scale_mps2", "warmup_steps", "critic_prev_accel", "action",
    "twin_critics", "policy_delay", "shuffle_events", "train_actuator_delay_s", "train_actuator_lag_s",
    "string_delay_s", "string_lag_s",
)
"""Fields every agent of a population shares: they fix tensor shapes and the common schedule."""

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
    # F_jerk at 5 m/s^3 is 0.007, too small against F_headway ~0.65 to shape the policy;
    # training with w3 = 10 makes jerk count (evaluation keeps w3 = 1).
    jerk_weight=10.0,
    # ... but the reward's jerk is against the previous acceleration, which the state does
    # not hold, so the critic cannot pin it on an action. Charging the actor directly for
    # the jerk between replayed steps s -> s' keeps |jerk| p99 low.
    smooth_weight=30.0,
    # Evaluating eight times an episode (cheap: all events of all agents batched) finds a
    # good policy sooner; selecting on the quality bar keeps jerk a hard objective.
    evals_per_episode=8,
    select_metric="quality",
    episodes=3,
)
"""The first shipped recipe, kept as the baseline that each way to a smoother controller below is measured against."""

# --- The ways to a smoother controller, each one change to ``fast`` ---------------------------
JERK_CRITIC = dataclasses.replace(FAST, critic_prev_accel=True)
"""The jerk term as a real objective: the critic sees the previous acceleration."""
DELTA_ACCEL = dataclasses.replace(FAST, action="delta", smooth_weight=0.0)
"""A smoother action: the actor outputs a bounded change of acceleration (not shippable)."""
LONG_HORIZON = dataclasses.replace(FAST, gamma=0.995)
"""A longer horizon: gamma 0.995, 20 s instead of 10 s at 10 Hz."""
TD3 = dataclasses.replace(FAST, twin_critics=True, target_noise_mps2=0.6, target_noise_clip_mps2=1.5,
                          policy_delay=2)
"""TD3: twin critics, target-policy smoothing (0.2 x 3 m/s^2, clipped at 0.5 x 3) and a
delayed actor (Fujimoto et al. 2018's defaults on the [-3, 3] m/s^2 scale)."""

DEFAULT = dataclasses.replace(
    FAST,
    # The bar asks |jerk| p99 <= 3 m/s^3 (fast: 3.4-3.8): a 10x stronger smoothness term and
    # jerk weight 30 in the training reward reach it ...
    smooth_weight=300.0,
    jerk_weight=30.0,
    # ... but a smoother policy reacts later to a braking leader, and more events dip below
    # a minimum TTC of 5 s. Leaving the first 1 m/s^3 of jerk free of the smoothness term
    # keeps the quick small reactions, and weighting F_TTC 10x in training (evaluation keeps
    # the paper's 1) makes the policy keep its distance when closing in.
    smooth_free_jerk_mps3=1.0,
    ttc_weight=10.0,
    # Validation scores are kinder than the unseen test split's (docs/training.md): choose
    # the model with the most room inside the bar, and train a 4th episode for it.
    select_metric="margin",
    episodes=4,
)
"""The shipped recipe: ``fast`` with the changes above, each measured in docs/training.md."""

STRING_STABLE = dataclasses.replace(
    DEFAULT,
    # Nothing in the paper's reward sees what a car passes on to the one behind it: the default recipe's
    # models amplify a 6 mph dip 1.5-2.1 times over eight cars with a 0.2 s delay and a 0.3 s lag. The
    # string term charges the car-to-car gain of the policy's own linearisation above 1 (train/rl/string_penalty.py);
    # its hinge is linear, an exact penalty: weights 30-1000 all hold the gain at 1 (docs/string-stability.md)
    string_weight=30.0,
    # ... and a policy held to it reacts more gently near its equilibrium, so more events dip below a
    # minimum TTC of 5 s (0.101-0.137 for the short time gaps): a heavier TTC term in training keeps some distance.
    ttc_weight=30.0,
)
"""The string-stable recipe (docs/string-stability.md): ``default`` with the string term. Its models earn the
platoon certificate; it trains the shipped relaxed model (9 of 10 new seeds meet the bar), but its models with
the short time gaps (the paper's reward, standard, aggressive) miss the minimum-TTC bar on the test split."""

PRESETS: dict[str, TrainConfig] = {
    "paper": PAPER, "fast": FAST, "default": DEFAULT, "string-stable": STRING_STABLE, "jerk-critic": JERK_CRITIC,
    "delta-accel": DELTA_ACCEL, "long-horizon": LONG_HORIZON, "td3": TD3,
}


def preset(name: str, **overrides: Any) -> TrainConfig:
    """A named preset with some fields replaced."""
    if name not in PRESETS:
        raise KeyError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)}")
    return dataclasses.replace(PRESETS[name], **overrides)


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    return dataclasses.asdict(cfg)


def from_dict(body: dict[str, Any]) -> TrainConfig:
    names = {f.name for f in dataclasses.fields(TrainConfig)}
    unknown = set(body) - names
    if unknown:
        raise ValueError(f"unknown config field(s): {', '.join(sorted(unknown))}")
    return TrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in body.items()})


def dumps(cfg: TrainConfig) -> str:
    return json.dumps(to_dict(cfg), indent=1, sort_keys=True) + "\n"


@cache
def field_docs() -> dict[str, str]:
    """Each field's docstring (the string literal under it), read from this module's source:
    what ``cf-train --help`` prints, so the help cannot drift from the config."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(TrainConfig)))
    body = tree.body[0].body
    docs: dict[str, str] = {}
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant):
            docs[node.target.id] = " ".join(str(after.value.value).split())
    return docs
