"""DDPG of Zhu et al. (2020), Algorithm 1, for the paper's tiny networks.

The networks are ``train.networks.Actor`` / ``Critic`` (torch modules: initialisation,
checkpoints, export). The maths of training runs on their weights copied into flat
numpy vectors, with the forward and backward passes derived by hand and torch-identical
Adam: for a 3-30-1 MLP and a batch of 32, torch autograd spends nearly all of its time
in per-operation overhead, and these few dozen numpy calls are several times faster
(``cf-bench train``). ``tests/test_ddpg.py`` checks every hand-written gradient and the
Adam step against torch.autograd / torch.optim.Adam.

Algorithm 1, per environment step (comments below use its words):
    choose a_t = mu(s_t) + N_t; implement a_t; save (s_t, a_t, r_t, s_t+1) into D;
    sample a minibatch; set y_i = r_i + gamma Q'(s_i+1, mu'(s_i+1)); update the critic by
    minimising mean (y_i - Q(s_i, a_i))^2; update the actor by the sampled policy
    gradient; update the target networks softly with tau.
A collision (terminated) does not bootstrap; the end of an event (truncated) does.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from runtime import constants as C
from runtime.atomic import atomic_path, write_text_atomic
from runtime.contracts import ControllerBase
from runtime.metrics import METRIC_KEYS, score
from runtime.reward import RewardConfig
from runtime.simulation import Trajectories, rollout
from train import checkpoint
from train.config import QUALITY_BAR, TrainConfig, selection_score, to_dict
from train.env import VecCarFollowingEnv
from train.networks import OBS_DIM, Actor, Critic
from train.noise import OUNoise
from train.replay import NEXT_OBS, OBS, OBS_ACCEL, REWARD, ROW, TERMINAL, ReplayBuffer


class FlatMLP:
    """in -> hidden ReLU -> 1, all parameters in one flat float64 vector.

    ``w1`` (in, hidden), ``b1`` (hidden,), ``w2`` (hidden, 1), ``b2`` (1,) are views into
    ``flat``, so Adam, gradient clipping and the soft target update are one vector
    operation each. ``w1`` / ``w2`` are the transposes of torch's ``Linear.weight``.
    """

    def __init__(self, n_in: int, hidden: int, flat: np.ndarray | None = None) -> None:
        self.n_in, self.hidden = n_in, hidden
        size = n_in * hidden + hidden + hidden + 1
        self.flat = np.zeros(size, dtype=np.float64) if flat is None else flat
        if self.flat.shape != (size,):
            raise ValueError(f"flat parameter vector of shape {self.flat.shape}, expected ({size},)")
        a, b, c = n_in * hidden, n_in * hidden + hidden, n_in * hidden + 2 * hidden
        self.w1 = self.flat[:a].reshape(n_in, hidden)
        self.b1 = self.flat[a:b]
        self.w2 = self.flat[b:c].reshape(hidden, 1)
        self.b2 = self.flat[c:]

    def zeros_like(self) -> FlatMLP:
        return FlatMLP(self.n_in, self.hidden)

    def copy(self) -> FlatMLP:
        return FlatMLP(self.n_in, self.hidden, self.flat.copy())

    def load_torch(self, body: torch.nn.Sequential) -> None:
        """Copy the weights of a Linear-ReLU-Linear ``body``."""
        with torch.no_grad():
            self.w1[:] = body[0].weight.double().numpy().T
            self.b1[:] = body[0].bias.double().numpy()
            self.w2[:] = body[2].weight.double().numpy().T
            self.b2[:] = body[2].bias.double().numpy()

    def store_torch(self, body: torch.nn.Sequential) -> None:
        """Write these weights into a Linear-ReLU-Linear ``body``."""
        with torch.no_grad():
            body[0].weight.copy_(torch.from_numpy(self.w1.T.copy()))
            body[0].bias.copy_(torch.from_numpy(self.b1.copy()))
            body[2].weight.copy_(torch.from_numpy(self.w2.T.copy()))
            body[2].bias.copy_(torch.from_numpy(self.b2.copy()))


class Adam:
    """torch.optim.Adam (no weight decay, no amsgrad) on one flat parameter vector."""

    def __init__(self, params: np.ndarray, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params, self.lr, self.eps = params, lr, eps
        self.beta1, self.beta2 = betas
        self.m = np.zeros_like(params)
        self.v = np.zeros_like(params)
        self.step_count = 0
        self._tmp = np.zeros_like(params)

    def step(self, grad: np.ndarray) -> None:
        self.step_count += 1
        b1, b2, tmp = self.beta1, self.beta2, self._tmp
        self.m *= b1
        np.multiply(grad, 1.0 - b1, out=tmp)
        self.m += tmp
        self.v *= b2
        np.multiply(grad, grad, out=tmp)
        tmp *= 1.0 - b2
        self.v += tmp
        step_size = self.lr / (1.0 - b1**self.step_count)
        # denom = sqrt(v) / sqrt(1 - beta2^t) + eps, as torch computes it
        np.sqrt(self.v, out=tmp)
        tmp *= 1.0 / math.sqrt(1.0 - b2**self.step_count)
        tmp += self.eps
        np.divide(self.m, tmp, out=tmp)
        tmp *= step_size
        self.params -= tmp

    def state_dict(self) -> dict:
        return {"m": torch.from_numpy(self.m.copy()), "v": torch.from_numpy(self.v.copy()), "step": self.step_count}

    def load_state_dict(self, state: dict) -> None:
        self.m[:] = state["m"].numpy()
        self.v[:] = state["v"].numpy()
        self.step_count = int(state["step"])


def clip_grad_norm(grad: np.ndarray, max_norm: float) -> float:
    """torch.nn.utils.clip_grad_norm_ on one flat gradient; returns the norm before clipping."""
    norm = math.sqrt(float(np.dot(grad, grad)))
    if max_norm > 0.0:
        coef = max_norm / (norm + 1e-6)
        if coef < 1.0:
            grad *= coef
    return norm


# --- hand-derived passes (checked against autograd in tests/test_ddpg.py) ----------------

def actor_forward(net: FlatMLP, x: np.ndarray, bound: float = C.ACCEL_MAX_MPS2) -> np.ndarray:
    """mu(x) = bound * tanh(relu(x W1 + b1) W2 + b2) for scaled observations x (B, 3)."""
    h = x @ net.w1
    h += net.b1
    np.maximum(h, 0.0, out=h)
    z = h @ net.w2
    z += net.b2
    np.tanh(z, out=z)
    z *= bound
    return z


def critic_forward(net: FlatMLP, x: np.ndarray, a_scaled: np.ndarray) -> np.ndarray:
    """Q(x, a) for scaled observations x (B, 3) and scaled accelerations (B, 1).

    The first layer is split into its observation and acceleration rows instead of
    concatenating [x, a] (one fewer copy per call).
    """
    h = x @ net.w1[:OBS_DIM]
    h += a_scaled * net.w1[OBS_DIM]
    h += net.b1
    np.maximum(h, 0.0, out=h)
    q = h @ net.w2
    q += net.b2
    return q


def _forward(net: FlatMLP, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hidden pre-activation, hidden activation and (linear) output of ``net`` at x, kept for backprop."""
    pre = x @ net.w1
    pre += net.b1
    h = np.maximum(pre, 0.0)
    out = h @ net.w2
    out += net.b2
    return pre, h, out


def critic_grad(net: FlatMLP, xa: np.ndarray, y: np.ndarray, grad: FlatMLP) -> float:
    """Gradient of L = mean (y - Q(xa))^2 into ``grad``; xa (B, 4) is [scaled obs, scaled accel]."""
    pre, h, q = _forward(net, xa)
    diff = q - y
    dq = diff * (2.0 / len(y))  # dL/dq (B, 1)
    np.matmul(h.T, dq, out=grad.w2)
    grad.b2[0] = dq.sum()
    dh = dq * net.w2[:, 0]  # (B, hidden)
    dh *= pre > 0.0
    np.matmul(xa.T, dh, out=grad.w1)
    np.sum(dh, axis=0, out=grad.b1)
    return float(np.dot(diff[:, 0], diff[:, 0])) / len(y)


def _actor_pre(actor: FlatMLP, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hidden pre-activation, hidden activation and tanh output of the actor at x."""
    pre, h, z = _forward(actor, x)
    return pre, h, np.tanh(z)


def _actor_backward(actor: FlatMLP, x: np.ndarray, pre: np.ndarray, h: np.ndarray, dz: np.ndarray,
                    grad: FlatMLP, accumulate: bool) -> None:
    """Back-propagate dLoss/dz (B, 1) at the actor's output pre-tanh into ``grad``."""
    dh = dz * actor.w2[:, 0]
    dh *= pre > 0.0
    if accumulate:
        grad.w2 += h.T @ dz
        grad.b2[0] += dz.sum()
        grad.w1 += x.T @ dh
        grad.b1 += dh.sum(axis=0)
    else:
        np.matmul(h.T, dz, out=grad.w2)
        grad.b2[0] = dz.sum()
        np.matmul(x.T, dh, out=grad.w1)
        np.sum(dh, axis=0, out=grad.b1)


def actor_grad(actor: FlatMLP, critic: FlatMLP, x: np.ndarray, accel_scale: float, grad: FlatMLP,
               bound: float = C.ACCEL_MAX_MPS2, x_next: np.ndarray | None = None, smooth_coef: float = 0.0
               ) -> float:
    """Gradient of the actor loss into ``grad``: the sampled policy gradient -mean Q(x, mu(x)),
    plus, when ``smooth_coef`` > 0, ``smooth_coef * mean((mu(x_next) - mu(x))^2)``."""
    pre_a, h_a, t = _actor_pre(actor, x)
    a_scaled = t * (bound / accel_scale)
    pre_c = x @ critic.w1[:OBS_DIM]
    pre_c += a_scaled * critic.w1[OBS_DIM]
    pre_c += critic.b1
    h_c = np.maximum(pre_c, 0.0)
    q = h_c @ critic.w2
    n = len(x)
    loss = -(float(q.sum()) + n * float(critic.b2[0])) / n
    # dLoss/dQ = -1/B; back through the critic to its acceleration input, then to mu
    dh_c = (pre_c > 0.0) * (critic.w2[:, 0] * (-1.0 / n))
    dmu = dh_c @ critic.w1[OBS_DIM][:, None]  # (B, 1): dLoss/d(a_scaled)
    dmu *= 1.0 / accel_scale
    if smooth_coef > 0.0 and x_next is not None:
        pre_n, h_n, t_n = _actor_pre(actor, x_next)
        diff = (t_n - t) * bound  # mu(s') - mu(s), m/s^2
        loss += smooth_coef * float(np.dot(diff[:, 0], diff[:, 0])) / n
        d_diff = diff * (2.0 * smooth_coef / n)
        dmu -= d_diff
        dz_n = d_diff * bound
        dz_n *= 1.0 - t_n * t_n
    dz = dmu * bound
    dz *= 1.0 - t * t
    _actor_backward(actor, x, pre_a, h_a, dz, grad, accumulate=False)
    if smooth_coef > 0.0 and x_next is not None:
        _actor_backward(actor, x_next, pre_n, h_n, dz_n, grad, accumulate=True)
    return loss


class DDPGLearner:
    """Actor, critic, their targets and optimisers, on flat numpy weights."""

    def __init__(self, cfg: TrainConfig, actor: Actor, critic: Critic) -> None:
        self.cfg = cfg
        h = cfg.hidden_units
        self.actor, self.critic = FlatMLP(OBS_DIM, h), FlatMLP(OBS_DIM + 1, h)
        self.actor.load_torch(actor.body)
        self.critic.load_torch(critic.body)
        # "Initialize target networks with weights theta' <- theta"
        self.actor_target, self.critic_target = self.actor.copy(), self.critic.copy()
        self.actor_opt = Adam(self.actor.flat, cfg.actor_lr)
        self.critic_opt = Adam(self.critic.flat, cfg.critic_lr)
        self._g_actor, self._g_critic = self.actor.zeros_like(), self.critic.zeros_like()
        self.accel_scale = float(cfg.accel_scale_mps2)
        offset = np.asarray(cfg.obs_offset, dtype=np.float64)
        inv_scale = 1.0 / np.asarray(cfg.obs_scale, dtype=np.float64)
        self.obs_offset, self.obs_inv_scale = offset, inv_scale
        self._offset4 = np.append(offset, 0.0)
        self._inv_scale4 = np.append(inv_scale, 1.0 / self.accel_scale)
        # smooth_weight * mean F_jerk of the step s -> s' under the actor: ((mu(s') - mu(s)) / dt)^2 / 3600
        self.smooth_coef = cfg.smooth_weight / (C.DT_S**2 * C.JERK_BASE_M2PS6)
        self.updates = 0

    def scale_obs(self, obs: np.ndarray) -> np.ndarray:
        return (obs - self.obs_offset) * self.obs_inv_scale

    def act(self, obs: np.ndarray) -> np.ndarray:
        """Deterministic policy mu(s) in m/s^2 for raw observations (N, 3): (N,)."""
        return actor_forward(self.actor, self.scale_obs(obs))[:, 0]

    def update(self, batch: np.ndarray) -> tuple[float, float]:
        """One gradient update of critic, actor and targets from a minibatch of replay rows."""
        cfg = self.cfg
        xa = (batch[:, OBS_ACCEL] - self._offset4) * self._inv_scale4
        x_next = (batch[:, NEXT_OBS] - self.obs_offset) * self.obs_inv_scale
        # Set y_i = r_i + gamma Q'(s_i+1, mu'(s_i+1)); no bootstrap after a collision
        a_next = actor_forward(self.actor_target, x_next)
        a_next *= 1.0 / self.accel_scale
        q_next = critic_forward(self.critic_target, x_next, a_next)
        q_next *= 1.0 - batch[:, TERMINAL]
        q_next *= cfg.gamma
        q_next += batch[:, REWARD]
        # Update critic by minimising L = 1/N sum (y_i - Q(s_i, a_i))^2
        critic_loss = critic_grad(self.critic, xa, q_next, self._g_critic)
        clip_grad_norm(self._g_critic.flat, cfg.grad_clip_norm)
        self.critic_opt.step(self._g_critic.flat)
        # Update actor by the sampled policy gradient (through the updated critic)
        actor_loss = actor_grad(self.actor, self.critic, xa[:, :OBS_DIM], self.accel_scale, self._g_actor,
                                x_next=x_next, smooth_coef=self.smooth_coef)
        clip_grad_norm(self._g_actor.flat, cfg.grad_clip_norm)
        self.actor_opt.step(self._g_actor.flat)
        # Update target networks: theta' = tau theta + (1 - tau) theta'
        for net, target, tmp in ((self.critic, self.critic_target, self._g_critic.flat),
                                 (self.actor, self.actor_target, self._g_actor.flat)):
            np.subtract(net.flat, target.flat, out=tmp)  # the gradient buffers are free again here
            tmp *= cfg.tau
            target.flat += tmp
        self.updates += 1
        return critic_loss, actor_loss

    # --- torch side: checkpoints and export -----------------------------------------
    def torch_actor(self) -> Actor:
        actor = make_actor(self.cfg)
        self.actor.store_torch(actor.body)
        return actor.eval()

    def torch_critic(self) -> Critic:
        critic = make_critic(self.cfg)
        self.critic.store_torch(critic.body)
        return critic.eval()

    def state_dict(self) -> dict:
        return {
            "actor": torch.from_numpy(self.actor.flat.copy()),
            "critic": torch.from_numpy(self.critic.flat.copy()),
            "actor_target": torch.from_numpy(self.actor_target.flat.copy()),
            "critic_target": torch.from_numpy(self.critic_target.flat.copy()),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "updates": self.updates,
        }

    def load_state_dict(self, state: dict) -> None:
        for name in ("actor", "critic", "actor_target", "critic_target"):
            getattr(self, name).flat[:] = state[name].numpy()
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.updates = int(state["updates"])


def make_actor(cfg: TrainConfig) -> Actor:
    return Actor(cfg.hidden_units, obs_offset=list(cfg.obs_offset), obs_scale=list(cfg.obs_scale))


def make_critic(cfg: TrainConfig) -> Critic:
    return Critic(cfg.hidden_units, obs_offset=list(cfg.obs_offset), obs_scale=list(cfg.obs_scale),
                  accel_scale=cfg.accel_scale_mps2)


def init_networks(cfg: TrainConfig) -> tuple[Actor, Critic]:
    """torch's default initialisation of actor and critic, seeded by ``cfg.seed``."""
    torch.manual_seed(cfg.seed)
    return make_actor(cfg), make_critic(cfg)


class TorchActorController(ControllerBase):
    """A torch ``Actor`` as a ``runtime.contracts.Controller``, for ``rollout``/``score``."""

    name = "ddpg"

    def __init__(self, actor: Actor) -> None:
        self.actor = actor.eval()

    def act(self, obs: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            accel = self.actor(torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32)))
        return accel[:, 0].double().numpy()


def random_policy_accel(rng: np.random.Generator, n: int) -> np.ndarray:
    """Uniform accelerations in the paper's bounds (warm-up, and the tests' random baseline)."""
    return rng.uniform(C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2, n)


# --- the training loop (Algorithm 1) -----------------------------------------------------

STATE_FILE, BEST_FILE, LAST_FILE, INTERRUPTED_FILE = "state.pt", "best.pt", "last.pt", "interrupted.pt"
METRICS_FILE, TIMING_FILE, CURVE_FILE = "metrics.csv", "timing.csv", "reward_curve.png"
SUMMARY_FILE = "summary.json"
"""The selected model's row of metrics.csv beside the human drivers' scores of both splits."""
CHECKPOINT_FORMAT = 1


def save_atomic(obj: object, path: Path) -> Path:
    """torch.save through runtime.atomic: a crash at any point leaves either the old file or
    the new one, never a torn one."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        torch.save(obj, fh)
    return path


def load_checkpoint(path: str | Path) -> dict:
    """A checkpoint written by the trainer (plain state_dicts: safe ``weights_only`` load);
    ``train.checkpoint.CheckpointError`` names the file when it is missing or unreadable."""
    return checkpoint.load_checkpoint(path)


def load_actor(path: str | Path) -> Actor:
    """The torch Actor of a best.pt / last.pt checkpoint (``train.checkpoint.load_actor``)."""
    return checkpoint.load_actor(path)


def evaluate(actor: Actor, events: Sequence, human: Trajectories | None = None) -> dict:
    """Quality metrics of the deterministic actor: the same rollout and score as the humans'."""
    return score(rollout(TorchActorController(actor), events), human)


@dataclass
class TrainResult:
    rows: list[dict]
    best: dict | None
    episodes_done: int
    interrupted: bool
    run_dir: Path


def _rows_to_csv(rows: list[dict], keys: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(keys), lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items()})
    return buf.getvalue()


METRIC_ROW_KEYS: tuple[str, ...] = (
    "episode", "eval", "env_steps", "updates",
    "explore_mean_step_reward", "explore_mean_f_ttc", "explore_mean_f_headway", "explore_mean_f_jerk",
    "explore_collisions",
    *(f"train_{k}" for k in METRIC_KEYS if k not in ("events", "spacing_rmse_m")),
    *(f"test_{k}" for k in METRIC_KEYS if k != "spacing_rmse_m"), "test_spacing_rmse_m",
    "test_passes_quality_bar", "selection_score", "best",
)
TIMING_KEYS: tuple[str, ...] = ("episode", "eval", "env_steps", "train_wall_s", "eval_wall_s", "env_steps_per_s")


def train(cfg: TrainConfig, train_events: Sequence, test_events: Sequence, run_dir: str | Path, *,
          resume: bool = False, progress: bool = True, on_eval=None) -> TrainResult:
    """Train DDPG on ``train_events``; evaluate on both splits; write the run folder.

    Writes (atomically) ``metrics.csv`` (one row per evaluation; ``eval`` counts within the
    episode), ``timing.csv`` (wall times, kept apart so metrics.csv is reproducible),
    ``best.pt`` / ``last.pt`` (actor + critic state_dicts and the config), ``state.pt``
    (everything needed to resume at the last finished episode) and the reward curve.
    Ctrl-C writes ``interrupted.pt`` (current weights) and returns; ``resume=True``
    continues from ``state.pt`` and gives the same results as an uninterrupted run.
    """
    from train.figures import plot_reward_curve_rows  # matplotlib only when a run is written

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    train_events, test_events = list(train_events), list(test_events)
    n_train = len(train_events)
    n_envs = min(cfg.n_envs, n_train)

    # Initialize critic, actor, their targets and the replay buffer D
    actor_t, critic_t = init_networks(cfg)
    learner = DDPGLearner(cfg, actor_t, critic_t)
    replay = ReplayBuffer(cfg.replay_size)
    noise = OUNoise(n_envs, cfg.ou_theta, cfg.ou_sigma_mps2, cfg.ou_dt)
    rng = np.random.default_rng(cfg.seed)
    venv = VecCarFollowingEnv(train_events, n_envs,
                              RewardConfig(collision_penalty=cfg.collision_penalty, w_jerk=cfg.jerk_weight))
    human_test = Trajectories.human(test_events)
    rows: list[dict] = []
    timings: list[dict] = []
    best_score, best_row = -math.inf, None
    start_episode, env_steps, wall_before = 0, 0, 0.0

    if resume:
        state_path = run_dir / STATE_FILE
        if not state_path.is_file():
            raise FileNotFoundError(f"{state_path}: no saved state to resume from")
        st = load_checkpoint(state_path)
        learner.load_state_dict(st["learner"])
        replay.load_state_dict({**st["replay"], "data": st["replay"]["data"].numpy()})
        noise.load_state_dict({"x": st["noise"].numpy()})
        rng.bit_generator.state = json.loads(st["rng"])
        rows, timings = list(st["rows"]), list(st["timings"])
        best_score, best_row = float(st["best_score"]), st["best_row"]
        start_episode, env_steps, wall_before = int(st["episodes_done"]), int(st["env_steps"]), float(st["wall_s"])

    steps_per_episode = int(sum(len(e.matrix if hasattr(e, "matrix") else e) - 1 for e in train_events))
    eval_after = [int(round(n_train * (k + 1) / cfg.evals_per_episode)) for k in range(cfg.evals_per_episode)]
    row_buf = np.zeros(ROW)
    acc = np.zeros((4, n_envs))  # per-slot sums of reward, F_TTC, F_headway, F_jerk
    warm = cfg.warmup_steps
    batch_size, updates_per_step = cfg.batch_size, cfg.updates_per_step
    t_run = time.perf_counter()
    episode = saved_episodes = start_episode
    bar = tqdm(total=(cfg.episodes - start_episode) * steps_per_episode, disable=not progress, unit="step",
               dynamic_ncols=True, desc=f"episode {episode + 1}/{cfg.episodes}")

    def run_eval(episode: int, k: int, explore: dict) -> None:
        nonlocal best_score, best_row
        t0 = time.perf_counter()
        actor = learner.torch_actor()
        m_train = evaluate(actor, train_events)
        m_test = evaluate(actor, test_events, human_test)
        row = {"episode": episode + 1, "eval": k + 1, "env_steps": env_steps, "updates": learner.updates, **explore}
        row.update({f"train_{key}": m_train[key] for key in METRIC_KEYS if key not in ("events", "spacing_rmse_m")})
        row.update({f"test_{key}": m_test[key] for key in METRIC_KEYS})
        row["test_passes_quality_bar"] = int(QUALITY_BAR.passes(m_test))
        sel = selection_score(m_test if cfg.select_on == "test" else m_train, cfg.select_metric)
        row["selection_score"] = sel
        row["best"] = int(sel > best_score)
        if sel > best_score:
            best_score, best_row = sel, row
            save_atomic(_model_checkpoint(learner, cfg, row), run_dir / BEST_FILE)
        rows.append(row)
        train_wall = wall_before + time.perf_counter() - t_run
        timings.append({"episode": episode + 1, "eval": k + 1, "env_steps": env_steps, "train_wall_s": train_wall,
                        "eval_wall_s": time.perf_counter() - t0, "env_steps_per_s": env_steps / max(train_wall, 1e-9)})
        write_text_atomic(run_dir / METRICS_FILE, _rows_to_csv(rows, METRIC_ROW_KEYS))
        write_text_atomic(run_dir / TIMING_FILE, _rows_to_csv(timings, TIMING_KEYS))
        bar.set_postfix(explore=f"{explore['explore_mean_step_reward']:.3f}",
                        train=f"{m_train['mean_step_reward']:.3f}",
                        test=f"{m_test['mean_step_reward']:.3f}", jerk99=f"{m_test['jerk_abs_p99_mps3']:.1f}",
                        coll=m_test["collisions"], best=f"{best_score:.3f}")
        if on_eval is not None:
            on_eval(row)

    try:
        for episode in range(start_episode, cfg.episodes):
            bar.set_description(f"episode {episode + 1}/{cfg.episodes}")
            # "Observe initial car-following state" of each event, in this episode's order
            order = rng.permutation(n_train) if cfg.shuffle_events else np.arange(n_train)
            obs = venv.start(order)
            noise.reset()
            acc[:] = 0.0
            ep_steps = ep_collisions = finished = k_eval = 0
            since_bar = 0
            while not venv.done:
                # Choose a_t = mu(s_t) + N_t (uniform random during warm-up)
                if env_steps < warm:
                    accel = random_policy_accel(rng, n_envs)
                else:
                    accel = learner.act(obs)
                    accel += noise.sample(rng)
                np.clip(accel, C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2, out=accel)
                # Implement a_t and transfer to s_t+1 by the kinematic point-mass model
                next_obs, reward, terminated, truncated, stepped, terms = venv.step(accel)
                # Save transition (s_t, a_t, r_t, s_t+1) into D
                if n_envs == 1:
                    row_buf[OBS] = obs[0]
                    row_buf[3] = accel[0]
                    row_buf[4] = reward[0]
                    row_buf[NEXT_OBS] = next_obs[0]
                    row_buf[8] = terminated[0]
                    replay.add_one(row_buf)
                    n_stepped = 1
                else:
                    idx = np.flatnonzero(stepped)
                    replay.add(obs[idx], accel[idx], reward[idx], next_obs[idx], terminated[idx])
                    n_stepped = len(idx)
                env_steps += n_stepped
                ep_steps += n_stepped
                since_bar += n_stepped
                acc[0] += reward
                acc[1] += terms.f_ttc
                acc[2] += terms.f_headway
                acc[3] += terms.f_jerk
                ended = terminated | truncated
                if ended.any():
                    noise.reset(ended)
                    finished += int(ended.sum())
                    ep_collisions += int(terminated.sum())
                # Sample minibatches from D; update critic, actor and target networks
                if env_steps >= warm and replay.size >= batch_size:
                    for _ in range(updates_per_step):
                        learner.update(replay.sample(rng, batch_size))
                obs = venv.obs
                if since_bar >= 2000:
                    bar.update(since_bar)
                    since_bar = 0
                while k_eval < cfg.evals_per_episode - 1 and finished >= eval_after[k_eval]:
                    run_eval(episode, k_eval, _explore_stats(acc, ep_steps, ep_collisions))
                    k_eval += 1
            bar.update(since_bar)
            run_eval(episode, cfg.evals_per_episode - 1, _explore_stats(acc, ep_steps, ep_collisions))
            # The episode is finished: everything needed to continue from here, atomically
            save_atomic(_model_checkpoint(learner, cfg, rows[-1]), run_dir / LAST_FILE)
            save_atomic({
                "format": CHECKPOINT_FORMAT, "config": to_dict(cfg), "episodes_done": episode + 1,
                "env_steps": env_steps, "learner": learner.state_dict(),
                "replay": {**{k: v for k, v in replay.state_dict().items() if k != "data"},
                           "data": torch.from_numpy(replay.state_dict()["data"])},
                "noise": torch.from_numpy(noise.x.copy()), "rng": json.dumps(rng.bit_generator.state),
                "rows": rows, "timings": timings, "best_score": best_score, "best_row": best_row,
                "wall_s": wall_before + time.perf_counter() - t_run,
            }, run_dir / STATE_FILE)
            saved_episodes = episode + 1
            plot_reward_curve_rows(rows, run_dir / CURVE_FILE)
    except KeyboardInterrupt:
        bar.close()
        save_atomic(_model_checkpoint(learner, cfg, rows[-1] if rows else {}), run_dir / INTERRUPTED_FILE)
        return TrainResult(rows, best_row, saved_episodes, True, run_dir)
    bar.close()
    write_text_atomic(run_dir / SUMMARY_FILE, json.dumps({
        "best": best_row, "human_test": score(human_test), "human_train": score(Trajectories.human(train_events)),
        "episodes_done": cfg.episodes, "train_wall_s": wall_before + time.perf_counter() - t_run,
    }, indent=1) + "\n")
    return TrainResult(rows, best_row, cfg.episodes, False, run_dir)


def _explore_stats(acc: np.ndarray, steps: int, collisions: int) -> dict:
    means = acc.sum(axis=1) / max(steps, 1)
    return {"explore_mean_step_reward": float(means[0]), "explore_mean_f_ttc": float(means[1]),
            "explore_mean_f_headway": float(means[2]), "explore_mean_f_jerk": float(means[3]),
            "explore_collisions": int(collisions)}


def _model_checkpoint(learner: DDPGLearner, cfg: TrainConfig, row: dict) -> dict:
    """best.pt / last.pt: {"actor", "critic" (state_dicts), "config", "episode", "metrics"}."""
    return {
        "format": CHECKPOINT_FORMAT,
        "actor": learner.torch_actor().state_dict(),
        "critic": learner.torch_critic().state_dict(),
        "config": to_dict(cfg),
        "episode": int(row.get("episode", 0)),
        "eval": int(row.get("eval", 0)),
        "metrics": {k: v for k, v in row.items() if isinstance(v, (int, float))},
    }
