"""The exported model's closed-loop figures on the test split, next to the human drivers'."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from runtime.contracts import Controller


def score_test_split(policy: Controller, events, split_file: Path | None) -> dict[str, Any]:
    """Model and human metrics on the test split (all events when the split does not cover them)."""
    from runtime.data.split import split_for
    from runtime.metrics import score
    from runtime.simulation import Trajectories, rollout

    split = split_for(events, split_file)
    _, test = split.apply(events)
    human = Trajectories.human(list(test))
    return {"split_sha256": split.sha256, "events": len(test),
            "model": score(rollout(policy, list(test)), human), "human": score(human)}
