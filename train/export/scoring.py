"""The exported model's closed-loop figures on the test split, next to the human drivers'."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from runtime.contracts import Controller


def score_test_split(policy: Controller, events, split_file: Path | None, personality: str = "paper"
                     ) -> dict[str, Any]:
    """Model and human metrics on the test split (all events when the split does not cover them);
    a driving personality's model is scored with its reward and target gap."""
    from runtime.data.split import split_for
    from runtime.scoring.metrics import score
    from runtime.scoring.reward import personality_reward, scoring_target_gap_s
    from runtime.simulation import Trajectories, rollout

    split = split_for(events, split_file)
    _, test = split.apply(events)
    human = Trajectories.human(list(test))
    how = {"reward": personality_reward(personality),
           "target_gap_s": scoring_target_gap_s(personality)}
    return {"split_sha256": split.sha256, "events": len(test),
            "model": score(rollout(policy, list(test)), human, **how), "human": score(human, **how)}
