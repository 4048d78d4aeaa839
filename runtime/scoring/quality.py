"""The quality bars: the one home of every threshold a controller is held to.

Each bar is a list of bounds on the metrics of ``runtime.scoring.metrics.score`` (deterministic
policy, closed loop, test split). ``cf-train`` selects its models with them (on the
validation split) and prints them beside its summary, ``cf-bench quality`` measures the
shipped models against them, and the README's quality table shows them (a test keeps the
table equal to this module).

* ``DEFAULT_BAR``: the default model, trained on the paper's reward.
* ``PERSONALITY_BAR``: a driving personality's model, held around its target gap.
* ``GOAL_BAR``: the stretch goal for the best default model; together with
  ``dominates``: at least as good as every classical controller on every ``DOMINANCE``
  metric at once.

The paper reports 8 % of events with minimum TTC < 5 s, headways mostly within 1-2 s,
jerk within about +-5 m/s^3 and a converged reward of about 0.64 (runtime.constants).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from runtime.scoring.reward import PAPER_PERSONALITY

DERIVED: dict[str, Callable[[Mapping[str, Any]], float]] = {
    "headway_median_offset_s": lambda m: abs(float(m["headway_median_s"]) - float(m["target_gap_s"])),
}
"""Metrics computed from ``score``'s keys: the distance of the median headway from the target gap."""


def metric_value(m: Mapping[str, Any], key: str) -> float:
    """A metric of ``score``'s dict, or one of ``DERIVED``."""
    return float(DERIVED[key](m) if key in DERIVED else m[key])


@dataclass(frozen=True)
class Bound:
    """``metric op limit``; a miss counts ``|miss| / scale`` when failing models are ranked."""

    metric: str
    op: str
    limit: float
    label: str
    scale: float = 1.0
    margin: bool = True
    """Whether the room inside the bound counts for "margin" selection (not for a count that
    must be 0)."""

    def __post_init__(self) -> None:
        if self.op not in ("<=", ">="):
            raise ValueError(f"Bound.op must be '<=' or '>=', got {self.op!r}")

    def slack(self, m: Mapping[str, Any]) -> float:
        """How far inside the bound the value lies, in units of ``scale`` (negative: missed by
        that much; -inf if undefined)."""
        value = metric_value(m, self.metric)
        if not math.isfinite(value):
            return -math.inf
        return (self.limit - value if self.op == "<=" else value - self.limit) / self.scale

    def miss(self, m: Mapping[str, Any]) -> float:
        """How far the bound is missed, in units of ``scale`` (0 where met; inf if undefined)."""
        return max(0.0, -self.slack(m))

    def text(self) -> str:
        """The bound as the tables print it: ``<= 0.10``, ``>= 0.90``, ``0``."""
        if self.metric == "collisions" and self.limit == 0:
            return "0"
        return f"{self.op} {self.limit:g}" if self.limit >= 1 or self.limit == 0 else f"{self.op} {self.limit:.2f}"


@dataclass(frozen=True)
class QualityBar:
    name: str
    bounds: tuple[Bound, ...]

    def violations(self, m: Mapping[str, Any]) -> dict[str, float]:
        """Per bound, how far it is missed (0 where met)."""
        return {b.metric: b.miss(m) for b in self.bounds}

    def passes(self, m: Mapping[str, Any]) -> bool:
        return not any(self.violations(m).values())

    def bound(self, metric: str) -> Bound:
        for b in self.bounds:
            if b.metric == metric:
                return b
        raise KeyError(f"the {self.name} bar has no bound on {metric!r}")


_COLLISIONS = Bound("collisions", "<=", 0, "collisions", margin=False)
_MIN_TTC = Bound("min_ttc_below_5s_share", "<=", 0.10, "events with minimum TTC < 5 s", 0.1)

DEFAULT_BAR = QualityBar("default", (
    _COLLISIONS,
    _MIN_TTC,
    Bound("headway_1_2s_share", ">=", 0.90, "steps with time headway in [1, 2] s", 0.1),
    Bound("jerk_abs_p99_mps3", "<=", 3.0, "|jerk| p99 (m/s^3)", 1.0),
    Bound("mean_step_reward", ">=", 0.62, "mean step reward (paper's reward)", 0.1),
))
PERSONALITY_BAR = QualityBar("personality", (
    _COLLISIONS,
    _MIN_TTC,
    Bound("headway_median_offset_s", "<=", 0.10, "|median headway - target gap| (s)", 0.1),
    Bound("headway_within_0_5s_of_target_share", ">=", 0.85, "steps within +-0.5 s of the target gap", 0.1),
))
GOAL_BAR = QualityBar("goal", (
    _COLLISIONS,
    Bound("min_ttc_below_5s_share", "<=", 0.05, "events with minimum TTC < 5 s", 0.1),
    Bound("headway_1_2s_share", ">=", 0.97, "steps with time headway in [1, 2] s", 0.1),
    Bound("jerk_abs_p99_mps3", "<=", 2.0, "|jerk| p99 (m/s^3)", 1.0),
    Bound("mean_step_reward", ">=", 0.64, "mean step reward (paper's reward)", 0.1),
))

DOMINANCE: dict[str, int] = {"collisions": -1, "min_ttc_below_5s_share": -1, "headway_1_2s_share": +1,
                             "jerk_abs_p99_mps3": -1, "mean_step_reward": +1}
"""The metrics on which the goal compares controllers: +1 higher is better, -1 lower is better."""


def bar_for(personality: str) -> QualityBar:
    """The bar of a model trained for ``personality`` (the paper's reward: the default bar)."""
    return DEFAULT_BAR if personality == PAPER_PERSONALITY else PERSONALITY_BAR


def dominates(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """``a`` is at least as good as ``b`` on every ``DOMINANCE`` metric."""
    return all(sign * (float(a[k]) - float(b[k])) >= 0.0 for k, sign in DOMINANCE.items())


SELECT_METRICS = ("reward", "quality", "margin")


def selection_score(m: Mapping[str, Any], metric: str = "quality", bar: QualityBar = DEFAULT_BAR) -> float:
    """Higher is better. "reward": the mean step reward (the paper's choice). "quality":
    every model that meets ``bar`` ranks above every model that does not, then by reward.
    "margin": the same, but passing models rank by their smallest slack (how far inside its
    bound the closest metric lies, in the bound's scale), so the model chosen on validation
    meets the bar with the most room on events it has not seen; where that ties (a share at
    its floor), the mean slack of all bounds decides. Failing models rank by how far they
    miss, so no bound can be traded for reward."""
    reward = float(m["mean_step_reward"])
    if metric not in SELECT_METRICS:
        raise ValueError(f"unknown select_metric {metric!r}; choose from {', '.join(SELECT_METRICS)}")
    if not math.isfinite(reward):
        return -math.inf
    if metric == "reward":
        return reward
    miss = sum(bar.violations(m).values())
    if not math.isfinite(miss):
        return -math.inf
    if miss:
        return reward - 1.0 - miss
    if metric == "quality":
        return reward
    slacks = [b.slack(m) for b in bar.bounds if b.margin]
    return min(slacks) + MARGIN_TIE_BREAK * sum(slacks) / len(slacks)


MARGIN_TIE_BREAK = 1e-3
"""Weight of the mean slack in the "margin" score: it orders models whose smallest slack ties."""
