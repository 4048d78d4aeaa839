"""A third-party plugin, as another package would ship it: one source and one controller,
registered only through its own entry points (``cf_tiny_plugin-0.1.dist-info``), never by
editing cf-velocity-control. ``tests/runtime/test_plugins.py`` puts this folder on the path."""

from __future__ import annotations

import numpy as np

from runtime.contracts import Command, ControllerBase, Run, SensorReading, Source, SourcePlugin
from runtime.kinematics import kinematic_step


class SteadyLeaderSource(Source):
    """A leader at constant speed; the follower moves by the commands (the paper's kinematics)."""

    name = "tiny"

    def __init__(self, steps: int, leader_speed_mps: float = 15.0) -> None:
        self.leader_speed_mps = leader_speed_mps
        self.state = (40.0, 10.0, leader_speed_mps - 10.0)
        self.left = steps

    @property
    def finished(self) -> bool:
        return self.left <= 0

    def read(self) -> SensorReading:
        return SensorReading(*self.state, leader_speed_mps=self.leader_speed_mps)

    def send(self, command: Command) -> None:
        nxt = kinematic_step(*self.state, self.leader_speed_mps, command.accel_mps2)
        self.state = (float(nxt.spacing_m), float(nxt.follower_speed_mps), float(nxt.relative_speed_mps))
        self.left -= 1

    def summary(self):
        return {"final_gap_m": round(self.state[0], 3)}


class TinyPlugin(SourcePlugin):
    name = "tiny"
    summary = "a steady leader (third-party example)"

    def add_arguments(self, parser) -> None:
        parser.add_argument("--tiny-steps", type=int, default=50, help="steps to drive (tiny source)")

    def runs(self, name, args, context):
        yield Run(SteadyLeaderSource(args.tiny_steps), steps=args.tiny_steps)


PLUGIN = TinyPlugin()


class GapKeeper(ControllerBase):
    """Proportional control of the gap toward 2 s of headway."""

    name = "tiny-gap"

    def act(self, obs: np.ndarray) -> np.ndarray:
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, 3)
        return np.clip(0.2 * (obs[:, 0] - 2.0 * obs[:, 1]) + 0.5 * obs[:, 2], -3.0, 3.0)


def make_gap_keeper(model_path=None, **kwargs) -> GapKeeper:
    return GapKeeper()
