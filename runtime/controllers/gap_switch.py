"""The gap button while driving: the three shipped personality models loaded at once, one of them
acting (``GapSwitch.select``, called by the supervisor when the driver changes the gap setting).

The switch is bumpless through the cruise layer below it: with the ISO 15622 profile
(``runtime.safety.cruise``) the command sent moves by at most the jerk limit times dt in any period,
the period of a switch included, so a new model that wants another acceleration is blended in
at the comfort limit rather than jumped to.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from runtime.contracts import ControllerBase
from runtime.controllers.onnx_policy import OnnxPolicy, personality_model_path
from runtime.safety.driver import DEFAULT_GAP, GAP_SETTINGS


class GapSwitch(ControllerBase):
    """The personality models of ``GAP_SETTINGS``, the selected one acting."""

    name = "ddpg-gap"

    def __init__(self, gap: str = DEFAULT_GAP) -> None:
        self.models = {g: OnnxPolicy(personality_model_path(g), name=f"ddpg-{g}") for g in GAP_SETTINGS}
        self.dt_s = self.models[DEFAULT_GAP].dt_s
        self.switches = 0
        self.gap = DEFAULT_GAP
        self.select(gap)

    def select(self, gap: str) -> None:
        if gap not in self.models:
            raise ValueError(f"gap setting {gap!r}: choose from {', '.join(GAP_SETTINGS)}")
        self.switches += int(gap != self.gap)
        self.gap = gap

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.models[self.gap].act(obs)

    def act_one(self, spacing_m: float, follower_speed_mps: float, relative_speed_mps: float) -> float:
        return self.models[self.gap].act_one(spacing_m, follower_speed_mps, relative_speed_mps)

    def describe(self) -> dict[str, Any]:
        return {"controller": self.name, "gap": self.gap, "switches": self.switches,
                "models": {g: m.describe() for g, m in self.models.items()}}
