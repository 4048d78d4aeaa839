"""The training loop of Zhu et al. (2020), Algorithm 1, for a population of K agents in lockstep.

Every agent has its own seed, exploration noise, replay memory, reward (personality) and
hyperparameters; all of them step their own slots of one vectorised env and make one
gradient update per step, together (``train.rl.ddpg``). K = 1 is the paper's loop. The
comments of ``train`` use Algorithm 1's words.

Episodes: an agent's episode is as many environment steps as driving each training event
once (its slots draw events in their own random order and start the next order straight
away). Evaluations are evenly spaced in steps, so all agents are evaluated at the same
step; when no event ends early in a collision, an episode's end is exactly the end of an
order of events, as in the paper.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from tqdm.auto import tqdm

from runtime import constants as C
from runtime.data.events import event_hash
from runtime.data.split import Split
from runtime.plant import PlantConfig
from runtime.scoring.metrics import score
from runtime.scoring.quality import bar_for
from train.rl import replay_memory as R
from train.rl.checkpoint import CheckpointError
from train.rl.ddpg import PopulationDDPG
from train.rl.env import CarFollowingVectorEnv, Transitions
from train.rl.model_selection import ExploreStats, Selector
from train.rl.noise import OUNoise
from train.rl.population import Population
from train.rl.replay_memory import PopulationReplay
from train.rl.rng_streams import AgentStreams
from train.rl.run_folder import BEST_FILE, INTERRUPTED_FILE, LAST_FILE, STATE_FILE, RunFolder

STATE_FORMAT = 2


class SplitEvents(NamedTuple):
    train: list
    validation: list
    test: list


@dataclass
class TrainResult:
    rows: list[dict]
    selected: list[dict | None]
    """Per agent, its selected row of metrics.csv (with the test metrics, once scored)."""
    test: list[dict]
    """Per agent, the test metrics of its selected model (empty when interrupted)."""
    episodes_done: int
    interrupted: bool
    run_dir: Path


class Schedule:
    """Iterations of the lockstep loop (one step of every slot each), and where they evaluate."""

    def __init__(self, cfg, train_events: Sequence) -> None:
        steps = sum(len(e.matrix if hasattr(e, "matrix") else e) - 1 for e in train_events)
        self.per_episode = math.ceil(steps / cfg.n_envs)
        self.iterations = cfg.episodes * self.per_episode
        self.evals = cfg.evals_per_episode
        ends = [round(self.per_episode * (e + (j + 1) / self.evals))
                for e in range(cfg.episodes) for j in range(self.evals)]
        self.labels = {it - 1: {"episode": i // self.evals + 1, "eval": i % self.evals + 1}
                       for i, it in enumerate(ends)}

    def evaluation(self, it: int) -> dict | None:
        """{"episode", "eval"} when iteration ``it`` (0-based) is followed by an evaluation."""
        return self.labels.get(it)


def train(population: Population, events: SplitEvents, run_dir: str | Path, *, device: str = "cpu",
          resume: bool = False, progress: bool = True, split: Split | None = None, run_info: dict | None = None,
          on_eval: Callable[[list[dict], list[dict | None]], None] | None = None) -> TrainResult:
    """Train every agent of ``population`` on ``events.train``, select on ``events.validation``,
    score the selected models on ``events.test`` once; write the run folder (train.rl.run_folder:
    ``split`` is saved as its split.json, default: the events' own hashes; ``run_info`` goes
    into run.json). ``on_eval(rows, selected)`` is called after every evaluation with each
    agent's new row of metrics.csv and its selected row so far (what ``cf-sweep`` reports).

    Ctrl-C writes each agent's ``interrupted.pt`` and returns; ``resume=True`` continues from
    ``state.pt`` (the last finished episode) and gives the same results as an uninterrupted run.
    """
    cfg, k, n = population.configs[0], population.k, population.configs[0].n_envs
    run, schedule = RunFolder(run_dir, population), Schedule(cfg, events.train)
    streams = AgentStreams([c.seed for c in population.configs], _stream_shapes(population))
    # Randomly initialise critic Q and actor mu, their target networks Q' and mu', and the replay buffers D
    learner = PopulationDDPG(population.configs, device)
    replay = PopulationReplay(k, cfg.replay_size, device)
    noise = OUNoise(n, [c.ou_theta for c in population.configs], [c.ou_sigma_mps2 for c in population.configs],
                    cfg.ou_dt)
    envs = CarFollowingVectorEnv(events.train, k * n, [c.reward_config() for c in population.configs],
                                 orders=streams.permutation if cfg.shuffle_events else (lambda g, m: np.arange(m)),
                                 plant=PlantConfig(actuator_delay_s=cfg.train_actuator_delay_s,
                                                   actuator_lag_s=cfg.train_actuator_lag_s))
    selector, stats = Selector(population, learner, events.validation, events.test), ExploreStats(k)
    clock = {"start": 0, "loop_wall_s": 0.0, "eval_wall_s": 0.0, "timings": []}
    if resume:
        _restore(run.load_state(), learner, replay, noise, streams, envs, selector, stats, clock,
                 where=run.dir / STATE_FILE, iterations=schedule.iterations)
    else:
        run.write_start(split or _split_of(events), run_info or {})
        envs.reset()
    bar = tqdm(total=(schedule.iterations - clock["start"]) * k * n, disable=not progress, unit="step",
               dynamic_ncols=True, desc=f"{k} agent(s)")
    x, prev = learner.inputs(envs.observation(), envs.prev_accel_mps2)
    tick, it = time.perf_counter(), clock["start"]
    try:
        for it in range(clock["start"], schedule.iterations):
            # Select action a_t = mu(s_t | theta^mu) + N_t: policy plus exploration noise (random in warm-up)
            if it < cfg.warmup_steps:
                accel = streams.next("warmup")
            else:
                prev_t = _tensor(prev, learner, k, 1) if learner.delta else None
                accel = learner.act(_tensor(x, learner, k, 3), prev_t).view(k, n).cpu().numpy()
                accel = accel + noise.sample(streams.next("explore"))
            accel = np.clip(accel, C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)
            # Execute action a_t and observe reward r_t and the new state s_t+1
            t = envs.transitions(accel.reshape(-1))
            # Store transition (s_t, a_t, r_t, s_t+1) in D
            replay.add(_transition_rows(x, prev, accel, t, k, learner))
            noise.reset((t.terminated | t.truncated).reshape(k, n))  # a new event begins a new random process
            stats.add(t)
            x, prev = learner.inputs(envs.observation(), envs.prev_accel_mps2)
            if it >= cfg.warmup_steps and replay.size >= cfg.batch_size:
                uniforms = streams.next("replay")
                normals = _tensor(streams.next("target"), learner, k, cfg.batch_size) if learner.use_target_noise \
                    else None
                for u in range(cfg.updates_per_step):
                    # Sample a random minibatch of N transitions from D; set y_i, update critic, actor, targets
                    learner.update(replay.sample(uniforms[:, u]), None if normals is None else normals[:, u, :, None])
            if (it + 1) % 200 == 0:
                bar.update(200 * k * n)
            label = schedule.evaluation(it)
            if label is not None:
                clock["loop_wall_s"] += time.perf_counter() - tick
                episode_end = label["eval"] == schedule.evals
                _evaluate(label, it, run, selector, stats, learner, clock, bar, k, n, episode_end)
                if on_eval is not None:
                    on_eval(selector.rows[-k:], selector.best_row)
                if episode_end:  # the episode is finished: save everything to continue here
                    clock["start"] = it + 1
                    for j in range(k):
                        run.save_model(j, selector.checkpoint(j, selector.rows[-k + j]), LAST_FILE)
                    run.save_state(_state(learner, replay, noise, streams, envs, selector, stats, clock))
                tick = time.perf_counter()
    except KeyboardInterrupt:
        bar.close()
        for j in range(k):
            run.save_model(j, selector.checkpoint(j, selector.rows[-k + j] if selector.rows else None),
                           INTERRUPTED_FILE)
        return TrainResult(selector.rows, selector.best_row, [], clock["start"] // schedule.per_episode, True,
                           run.dir)
    bar.close()
    # Score each agent's selected model on the test split, once
    test = selector.score_test()
    run.write_tables(selector.rows, clock["timings"])
    run.write_summary(_summary(population, selector, test, events, clock, cfg.episodes))
    return TrainResult(selector.rows, selector.best_row, test, cfg.episodes, False, run.dir)


def _split_of(events: SplitEvents) -> Split:
    """The split that lists exactly these events (their content hashes)."""
    hashes = {name: tuple(event_hash(e.matrix if hasattr(e, "matrix") else e) for e in getattr(events, name))
              for name in SplitEvents._fields}
    return Split(hashes["train"], hashes["test"], -1, 0.0, hashes["validation"], 0.0)


def _evaluate(label: dict, it: int, run: RunFolder, selector: Selector, stats: ExploreStats,
              learner: PopulationDDPG, clock: dict, bar, k: int, n: int, episode_end: bool) -> None:
    """Score every agent on validation, keep the best models, write the tables (each agent's
    at the episode's end) and the figure."""
    t0 = time.perf_counter()
    env_steps = (it + 1) * n
    improved = selector.evaluate({**label, "env_steps": env_steps, "updates": learner.updates}, stats.take())
    for j in improved:
        run.save_model(j, selector.best_checkpoint(j), BEST_FILE)
    clock["eval_wall_s"] += time.perf_counter() - t0
    clock["timings"].append({**label, "env_steps": env_steps, "loop_wall_s": clock["loop_wall_s"],
                             "eval_wall_s": clock["eval_wall_s"],
                             "train_wall_s": clock["loop_wall_s"] + clock["eval_wall_s"],
                             "env_steps_per_s": env_steps * k / max(clock["loop_wall_s"], 1e-9)})
    run.write_tables(selector.rows, clock["timings"], agents=episode_end)
    run.plot(selector.rows)
    latest = selector.rows[-k:]
    bar.set_postfix(val_reward=f"{np.mean([r['val_mean_step_reward'] for r in latest]):.3f}",
                    jerk99=f"{max(r['val_jerk_abs_p99_mps3'] for r in latest):.2f}",
                    coll=sum(r["val_collisions"] for r in latest),
                    bar=f"{sum(r['passes_bar'] for r in selector.best_row if r)}/{k}")


def _stream_shapes(population: Population) -> dict[str, tuple[int, ...]]:
    cfg = population.configs[0]
    shapes = {"explore": (cfg.n_envs,), "replay": (cfg.updates_per_step, cfg.batch_size), "warmup": (cfg.n_envs,)}
    if any(c.target_noise_mps2 > 0 for c in population.configs):
        shapes["target"] = (cfg.updates_per_step, cfg.batch_size, 1)
    return shapes


def _tensor(x: np.ndarray, learner: PopulationDDPG, k: int, d: int) -> torch.Tensor:
    """K agents' numbers as a [K, -1, d] tensor on the learner's device, in its dtype."""
    return torch.from_numpy(np.ascontiguousarray(x)).to(learner.device, learner.dtype).view(k, -1, d)


def _transition_rows(x: np.ndarray, prev: np.ndarray, accel: np.ndarray, t: Transitions, k: int,
                     learner: PopulationDDPG) -> torch.Tensor:
    """[K, n, replay.COLS]: (x, a, a_prev, r, x', a realised, terminal) of every slot, scaled."""
    next_x, next_prev = learner.inputs(t.next_obs, t.accel_realised_mps2)
    column = lambda v: np.asarray(v, dtype=learner.np_dtype).reshape(-1, 1)  # noqa: E731
    rows = np.concatenate([x, column(accel.reshape(-1) / learner.accel_scale), column(prev), column(t.reward),
                           next_x, column(next_prev), column(t.terminated)], axis=1)
    return torch.from_numpy(rows).to(learner.device).view(k, -1, R.COLS)


def _summary(population: Population, selector: Selector, test: list[dict], events: SplitEvents, clock: dict,
             episodes: int) -> dict:
    agents = {}
    for name, cfg, row, m in zip(population.names, population.configs, selector.best_row, test):
        bar = bar_for(cfg.personality)
        agents[name] = {"personality": cfg.personality, "seed": cfg.seed, "bar": bar.name,
                        "passes_bar_on_test": bar.passes(m), "test": m, "selected": row}
    return {"agents": agents, "human_test": score(selector.human_test),
            "human_validation": score(selector.human_validation),
            "episodes_done": episodes, "loop_wall_s": clock["loop_wall_s"], "eval_wall_s": clock["eval_wall_s"],
            "events": {name: len(getattr(events, name)) for name in SplitEvents._fields}}


def _numpy_to_torch(tree):
    """numpy arrays as tensors, so that state.pt loads with ``weights_only=True``."""
    if isinstance(tree, np.ndarray):
        return torch.from_numpy(tree.copy())
    if isinstance(tree, dict):
        return {k: _numpy_to_torch(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_numpy_to_torch(v) for v in tree]
    return tree


def _torch_to_numpy(tree):
    if isinstance(tree, torch.Tensor):
        return tree.numpy()
    if isinstance(tree, dict):
        return {k: _torch_to_numpy(v) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_torch_to_numpy(v) for v in tree]
    return tree


def _state(learner, replay, noise, streams, envs, selector, stats, clock) -> dict:
    streams_state = streams.state_dict()
    return {"format": STATE_FORMAT, "learner": learner.state_dict(), "replay": replay.state_dict(),
            "selector": selector.state_dict(), "clock": dict(clock),
            "numpy": _numpy_to_torch({"noise": noise.state_dict(), "envs": envs.state_dict(),
                                      "stats": stats.state_dict(),
                                      "streams_buf": streams_state["buf"]}),
            "streams": json.dumps({"gens": streams_state["gens"], "pos": streams_state["pos"]})}


CLOCK_WALL_KEYS = ("loop_wall_s", "eval_wall_s")


def _check_like(value, template, at: str) -> None:
    """``value`` has ``template``'s structure: the same dict keys (a dict empty in the template,
    such as a fresh optimizer's state, may hold anything), tensors of the same shape and dtype
    (``replay/data``: any number of rows, checked by ``_check_clock_and_replay``), strings
    where strings are and numbers where numbers are. ValueError names the first difference."""
    if isinstance(template, dict):
        if not isinstance(value, dict):
            raise ValueError(f"{at or 'the state'} is a {type(value).__name__}, expected a dict")
        if not template:
            return
        missing = [k for k in template if k not in value]
        if missing:
            raise ValueError(f"missing key {f'{at}/{missing[0]}'.lstrip('/')}")
        for key, sub in template.items():
            _check_like(value[key], sub, f"{at}/{key}")
    elif isinstance(template, torch.Tensor):
        if not isinstance(value, torch.Tensor):
            raise ValueError(f"{at} is a {type(value).__name__}, expected a tensor")
        if value.dtype != template.dtype or (value.shape != template.shape and at != "/replay/data"):
            raise ValueError(f"{at} is {value.dtype} {tuple(value.shape)}, expected {template.dtype} "
                             f"{tuple(template.shape)}")
    elif isinstance(template, str) and not isinstance(value, str):
        raise ValueError(f"{at} is a {type(value).__name__}, expected a string")
    elif isinstance(template, (bool, int, float)) and (isinstance(value, (str, bytes)) or
                                                       not isinstance(value, (bool, int, float))):
        raise ValueError(f"{at} is {value!r}, expected a number")


def _check_clock_and_replay(state: dict, iterations: int, capacity: int) -> None:
    clock = state["clock"]
    start = clock["start"]
    if type(start) is not int or not 0 <= start <= iterations:
        raise ValueError(f"clock/start is {start!r}, expected a whole number of iterations within 0..{iterations}")
    for key in CLOCK_WALL_KEYS:
        if not (math.isfinite(clock[key]) and clock[key] >= 0):
            raise ValueError(f"clock/{key} is {clock[key]!r}, expected seconds >= 0")
    if not isinstance(clock["timings"], list):
        raise ValueError("clock/timings is not a list")
    replay = state["replay"]
    size, pos, data = replay["size"], replay["pos"], replay["data"]
    if not (type(size) is int and type(pos) is int and 0 <= size <= capacity and 0 <= pos < capacity
            and data.ndim == 3 and data.shape[1] == size):
        raise ValueError(f"replay/size {size!r}, replay/pos {pos!r} and replay/data {tuple(data.shape)} do not fit "
                         f"a replay of {capacity} rows")


def _restore(state: dict, learner, replay, noise, streams, envs, selector, stats, clock, *, where: Path,
             iterations: int) -> None:
    """Load ``state`` (of ``where``) into the fresh objects, after checking that it has their
    structure and that its clock lies within the schedule: a tampered or foreign state.pt is a
    CheckpointError (one line), never a traceback or a loop that runs for ever."""
    fresh = _state(learner, replay, noise, streams, envs, selector, stats, clock)
    try:
        _check_like(state, fresh, "")
        _check_clock_and_replay(state, iterations, replay.capacity)
        _load(state, learner, replay, noise, streams, envs, selector, stats, clock)
    except (ValueError, TypeError, KeyError, IndexError, RuntimeError) as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise CheckpointError(f"{where}: does not fit this run (tampered, or of another config): {first}") from None


def _load(state: dict, learner, replay, noise, streams, envs, selector, stats, clock) -> None:
    learner.load_state_dict(state["learner"])
    replay.load_state_dict(state["replay"])
    selector.load_state_dict(state["selector"])
    arrays = _torch_to_numpy(state["numpy"])
    noise.load_state_dict(arrays["noise"])
    envs.load_state_dict(arrays["envs"])
    stats.load_state_dict(arrays["stats"])
    streams.load_state_dict({**json.loads(state["streams"]), "buf": arrays["streams_buf"]})
    clock.update(state["clock"])
