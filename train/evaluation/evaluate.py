"""Score controllers and the human drivers alike, closed loop on the same events.

Every controller drives every event closed loop through ``runtime.simulation.rollout``
(the training kinematics, all events at once, deterministic), under the runtime's safety
envelope unless it is off (``runtime.safety.envelope``; the same rule as the supervisor's), and is
scored by ``runtime.scoring.metrics.score``, the module that also scores the humans (their recorded
trajectories, ``Trajectories.human``). ``Evaluation.as_json`` is exactly
``{"events": N, "envelope": {...}, "plant": {...}, "controllers": {name: {METRIC: value}}}``
with the keys of ``EVAL_KEYS`` per controller.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from runtime.contracts import Controller, ControllerBase
from runtime.data.events import EventSet
from runtime.plant import PlantConfig
from runtime.safety.envelope import EnvelopeConfig, envelope_summary
from runtime.scoring.metrics import TARGET_GAP_KEYS, score
from runtime.scoring.reward import RewardConfig, personality_reward, scoring_target_gap_s
from runtime.simulation import Trajectories, rollout

PROGRESS_LABEL = "eval"
"""The progress bar's label."""
HUMAN = "human"
DEFAULT_CONTROLLERS = ("ddpg", "idm", "idm-calibrated", "acc", "mpc", HUMAN)
CLASSICAL = ("idm", "idm-calibrated", "acc", "mpc")
EVAL_KEYS: tuple[str, ...] = (
    "events", "steps", "collisions", "min_ttc_below_5s_share", "headway_1_2s_share", "headway_p1_s",
    "headway_median_s", "headway_p99_s", "jerk_abs_p99_mps3", "mean_step_reward", "mean_speed_ratio",
    "spacing_rmse_m", "envelope_intervention_share",
)
"""The metric keys of the JSON, per controller (scripts read them; runtime.scoring.metrics defines them, but
``envelope_intervention_share``: the share of steps in which the safety envelope changed the command;
null for the humans and with the envelope off); with a personality, ``runtime.scoring.metrics.TARGET_GAP_KEYS``
follow."""


class EvaluationError(ValueError):
    """A controller that cannot be evaluated (an unknown name, a model that does not load or does
    not fit the events); the commands print it as one line."""


class StepProgress(ControllerBase):
    """Counts the steps of a rollout on a progress bar; passes everything else through."""

    def __init__(self, inner: Controller, bar) -> None:
        self.inner, self.bar, self.name = inner, bar, getattr(inner, "name", "controller")

    def reset(self, n: int) -> None:
        self.inner.reset(n)

    def act(self, obs: np.ndarray) -> np.ndarray:
        self.bar.update(1)
        return self.inner.act(obs)


@dataclass
class Evaluation:
    """What one evaluation produced: metrics, trajectories and run facts per controller."""

    events: EventSet
    envelope: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    metrics: dict[str, dict] = field(default_factory=dict)
    trajectories: dict[str, Trajectories] = field(default_factory=dict)
    wall_s: dict[str, float] = field(default_factory=dict)
    mpc_solve_s: list[float] = field(default_factory=list)

    personality: str | None = None
    """The driving personality every controller was scored for (None: the paper's reward)."""

    def as_json(self) -> dict:
        keys = EVAL_KEYS + (TARGET_GAP_KEYS if self.personality else ())
        body = {"events": len(self.events), "envelope": envelope_summary(self.envelope),
                "plant": asdict(self.plant),
                "controllers": {k: {key: _finite(m[key]) for key in keys} for k, m in self.metrics.items()}}
        return {**body, "personality": self.personality} if self.personality else body


def _finite(x):
    """JSON has no NaN: undefined metrics are null."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def make(name: str, model_path: Path | None) -> Controller:
    """A controller by registry name; a model that does not load becomes an EvaluationError."""
    from runtime.controllers import make_controller

    try:
        return make_controller(name, model_path=str(model_path) if (model_path and name == "ddpg") else None)
    except FileNotFoundError as exc:
        hint = " (no shipped model yet? pass --model FILE.onnx or leave ddpg out of --controllers)" if name == "ddpg" \
            else ""
        raise EvaluationError(f"{name}: {exc}{hint}") from None
    except (ValueError, OSError) as exc:
        raise EvaluationError(f"{name}: {exc}") from None


def intervention_share(traj: Trajectories) -> float | None:
    """Share of a rollout's steps in which the safety envelope changed the command (None: it ran without)."""
    if traj.reason_steps is None:
        return None
    return float((traj.reason_steps > 0).mean()) if traj.reason_steps.size else 0.0


def evaluate(events: EventSet, controllers: Sequence[str], model_path: Path | None = None,
             progress: bool = True, envelope: EnvelopeConfig = EnvelopeConfig(),
             plant: PlantConfig = PlantConfig(), personality: str | None = None) -> Evaluation:
    """Roll out and score every controller (and the humans) on ``events``, under ``envelope``
    (on by default) in the simulated car ``plant``; with a driving ``personality``, with its
    reward (the headway mode at its target gap) and target gap."""
    from tqdm import tqdm

    ev = list(events)
    human = Trajectories.human(ev)
    out = Evaluation(events, envelope, plant, personality=personality)
    reward = personality_reward(personality) if personality else RewardConfig()
    gap = scoring_target_gap_s(personality)
    steps_each = int(max(e.steps for e in ev)) - 1
    built = {name: make(name, model_path) for name in controllers if name != HUMAN}  # fail before any work
    with tqdm(total=steps_each * len(built), desc=PROGRESS_LABEL, unit="step", disable=not progress, leave=False) as bar:
        for name in controllers:
            t0 = time.perf_counter()
            if name == HUMAN:
                traj = human
            else:
                bar.set_description(f"{PROGRESS_LABEL} {name}")
                ctrl = built[name]
                try:
                    traj = rollout(StepProgress(ctrl, bar), ev, envelope=envelope, plant=plant)
                except ValueError as exc:  # e.g. an ONNX model whose input does not fit
                    raise EvaluationError(f"{name}: the controller failed on these events: {exc}") from None
                out.mpc_solve_s = list(getattr(ctrl, "solve_times_s", [])) or out.mpc_solve_s
                bar.update(steps_each * (list(built).index(name) + 1) - bar.n)
            out.trajectories[name] = traj
            out.metrics[name] = (score(traj, human, reward=reward, target_gap_s=gap)
                                 | {"envelope_intervention_share": intervention_share(traj)})
            out.wall_s[name] = time.perf_counter() - t0
    return out


def mpc_single_event_times_s(event, max_steps: int = 300) -> list[float]:
    """Per-step solve times of the MPC driving one event alone (a batch of 1: the runtime's case)."""
    from runtime.controllers import make_controller

    ctrl = make_controller("mpc")
    rollout(ctrl, [event.matrix[: max_steps + 1]])
    return list(ctrl.solve_times_s)


