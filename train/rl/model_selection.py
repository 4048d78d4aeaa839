"""Model selection of every agent of a population, honestly: on the validation split.

At each evaluation every agent's deterministic policy is scored on the validation events
(``train.rl.population_eval``); its selection score (``runtime.scoring.quality.selection_score`` with
the agent's bar: the default bar for the paper's reward, the personality bar otherwise)
decides whether it replaces the agent's best model (``best.pt``). The test split is scored
once, at the end, for each agent's selected model. The paper's protocol (select on test) is
``select_on="test"``: then test is scored at every evaluation and chooses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

from runtime.scoring.quality import bar_for, selection_score
from runtime.simulation import Trajectories
from train.rl.checkpoint import CHECKPOINT_FORMAT
from train.rl.config import to_dict
from train.rl.ddpg import PopulationDDPG
from train.rl.env import Transitions
from train.rl.population import Population
from train.rl.population_eval import evaluate_agents


class ExploreStats:
    """Per agent, the exploring policy's reward terms and collisions since the last evaluation."""

    def __init__(self, k: int) -> None:
        self.k = k
        self.reset()

    def reset(self) -> None:
        self.sums = np.zeros((self.k, 4))
        self.steps = np.zeros(self.k)
        self.collisions = np.zeros(self.k, dtype=np.int64)

    def add(self, t: Transitions) -> None:
        terms = np.stack([t.reward, t.terms.f_ttc, t.terms.f_headway, t.terms.f_jerk]).reshape(4, self.k, -1)
        self.sums += terms.sum(axis=2).T
        self.steps += terms.shape[2]
        self.collisions += t.terminated.reshape(self.k, -1).sum(axis=1)

    def take(self) -> list[dict]:
        means = self.sums / np.maximum(self.steps, 1)[:, None]
        out = [{"explore_mean_step_reward": float(m[0]), "explore_mean_f_ttc": float(m[1]),
                "explore_mean_f_headway": float(m[2]), "explore_mean_f_jerk": float(m[3]),
                "explore_collisions": int(c)} for m, c in zip(means, self.collisions)]
        self.reset()
        return out

    def state_dict(self) -> dict:
        return {"sums": self.sums.copy(), "steps": self.steps.copy(), "collisions": self.collisions.copy()}

    def load_state_dict(self, state: dict) -> None:
        self.sums[:], self.steps[:], self.collisions[:] = state["sums"], state["steps"], state["collisions"]


STRING_SELECT_TOLERANCE = 1e-3
"""How far above 1 an agent's linearised peak gain may lie and still count as string stable at selection."""


def string_gated_score(score: float, peak_gain: float, string_weight: float) -> float:
    """An agent trained with the string term (``string_weight`` > 0) is selected string stable first: a model
    whose linearised peak gain exceeds 1 (+ ``STRING_SELECT_TOLERANCE``) ranks below every model that does
    not, then by how far it amplifies. Agents without the term keep their score."""
    if string_weight <= 0 or not math.isfinite(peak_gain) or peak_gain <= 1.0 + STRING_SELECT_TOLERANCE:
        return score
    return min(score, 0.0) - 10.0 - (peak_gain - 1.0)


class Selector:
    """Each agent's best model so far, by its selection score on the selection split."""

    def __init__(self, population: Population, learner: PopulationDDPG, validation: Sequence, test: Sequence) -> None:
        self.population, self.learner = population, learner
        self.validation, self.test = list(validation), list(test)
        self.human_validation = Trajectories.human(self.validation)
        self.human_test = Trajectories.human(self.test)
        self.on_test = population.configs[0].select_on == "test"
        k = population.k
        self.best_score = [-math.inf] * k
        self.best_index: list[int | None] = [None] * k
        """Per agent, the index in ``rows`` of its selected evaluation."""
        self.best_actor = learner.actor.flat().detach().clone()
        """Each agent's selected actor parameters, a row each (``BatchedMLP.flat``)."""
        self.rows: list[dict] = []

    @property
    def best_row(self) -> list[dict | None]:
        return [None if i is None else self.rows[i] for i in self.best_index]

    def evaluate(self, label: dict, explore: list[dict]) -> list[int]:
        """Score every agent; returns the agents whose best model this evaluation replaced
        (their rows are ``rows[-k:]``)."""
        agents = range(self.population.k)
        val = evaluate_agents(self.learner, agents, self.validation, self.human_validation)
        test = evaluate_agents(self.learner, agents, self.test, self.human_test) if self.on_test else [None] * len(val)
        peaks = self.string_peaks()
        improved = []
        for k, (cfg, name) in enumerate(zip(self.population.configs, self.population.names)):
            chosen_on = test[k] if self.on_test else val[k]
            bar = bar_for(cfg.personality)
            score = selection_score(chosen_on, cfg.select_metric, bar)
            row = {"agent": name, **label, **explore[k], **{f"val_{m}": v for m, v in val[k].items()}}
            if test[k] is not None:
                row.update({f"test_{m}": v for m, v in test[k].items()})
            if peaks is not None:
                row["string_peak_gain"] = float(peaks[k])
                score = string_gated_score(score, float(peaks[k]), cfg.string_weight)
            row.update(passes_bar=int(bar.passes(chosen_on)), selection_score=score,
                       best=int(score > self.best_score[k]))
            if score > self.best_score[k]:
                self.best_score[k], self.best_index[k] = score, len(self.rows)
                with torch.no_grad():
                    self.best_actor[k] = self.learner.actor.flat()[k]
                improved.append(k)
            self.rows.append(row)
        return improved

    def string_peaks(self) -> np.ndarray | None:
        """Per agent, the largest |Gamma| of its policy's linearisation (``train.rl.string_penalty``),
        where the population trains with the string term; else None."""
        learner = self.learner
        if learner.string is None:
            return None  # peak_gain runs without gradient, on the online actor
        return learner.string.peak_gain(learner.physical_policy(), learner.physical_jacobian())

    def score_test(self) -> list[dict]:
        """The test metrics of each agent's selected model, scored once; written into its row."""
        test = evaluate_agents(self.learner, range(self.population.k), self.test, self.human_test, self.best_actor)
        for row, metrics in zip(self.best_row, test):
            if row is not None:
                row.update({f"test_{m}": v for m, v in metrics.items()})
        return test

    def checkpoint(self, k: int, row: dict | None, actor_flat: torch.Tensor | None = None) -> dict:
        """last.pt of agent k: the learner's current weights (or the actor of ``actor_flat``)."""
        row = row or {}
        return {"format": CHECKPOINT_FORMAT, **self.learner.agent_state(k, actor_flat),
                "config": to_dict(self.population.configs[k]), "agent": self.population.names[k],
                "episode": int(row.get("episode", 0)), "eval": int(row.get("eval", 0)),
                "metrics": {m: v for m, v in row.items() if isinstance(v, (int, float))}}

    def best_checkpoint(self, k: int) -> dict:
        """best.pt of agent k: its selected actor (the critic as it is now)."""
        return self.checkpoint(k, self.best_row[k], self.best_actor)

    def state_dict(self) -> dict:
        return {"best_score": list(self.best_score), "best_index": list(self.best_index),
                "best_actor": self.best_actor.cpu().clone(), "rows": list(self.rows)}

    def load_state_dict(self, state: dict) -> None:
        self.best_score = [float(s) for s in state["best_score"]]
        self.best_index, self.rows = list(state["best_index"]), list(state["rows"])
        self.best_actor.copy_(state["best_actor"])
