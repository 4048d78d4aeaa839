"""A scenario family: named runs (events) with their labels, the simulated car and, for the
maneuvers, the cruise layer. The suite (``runtime.scenarios.suite``) and the maneuvers
(``runtime.scenarios.maneuvers``) both build theirs here."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from runtime.data.events import Event, validate_event
from runtime.plant import PlantConfig
from runtime.safety.cruise import CruiseConfig


@dataclass(frozen=True)
class Family:
    """One scenario family: its events (one run each), their labels, the simulated car."""

    name: str
    description: str
    events: list[Event]
    labels: list[str]
    plant: PlantConfig = field(default_factory=PlantConfig)
    apart: bool = False
    """Report the runs that start inside the unsafe set apart (cut-in, queue end)."""
    cruise: CruiseConfig | None = None
    """Drive with adaptive cruise control (the maneuvers, ``runtime.scenarios.maneuvers``); None: the follower alone."""
    set_speeds: list[np.ndarray] | None = None
    """With ``cruise``: each run's set speed per row (a driver's changes)."""


def make_family(name: str, description: str, mats: Sequence[np.ndarray], labels: Sequence[str],
                plant: PlantConfig = PlantConfig(), apart: bool = False, cruise: CruiseConfig | None = None,
                set_speeds: list[np.ndarray] | None = None) -> Family:
    """A family of the runs ``mats`` (event matrices), each checked as an event file's row would be."""
    source = f"suite:{name}"
    return Family(name, description, [Event(validate_event(m, source, i), source, i) for i, m in enumerate(mats)],
                  list(labels), plant, apart, cruise, set_speeds)
