"""Training in a car with an actuator delay and lag (TrainConfig.train_actuator_delay_s /
train_actuator_lag_s, cf-train --train-actuator-delay-s / --train-actuator-lag-s): the vector env
moves its cars through that plant, so a policy can be trained in the car cf-platoon tests it in."""

from __future__ import annotations

import numpy as np
import pytest

from runtime.plant import PlantConfig
from train.rl.config import STRUCTURAL, TrainConfig
from train.rl.env import CarFollowingVectorEnv


def _event(steps: int = 40) -> np.ndarray:
    leader = np.full(steps, 15.0)
    return np.column_stack([np.full(steps, 30.0), leader, np.zeros(steps), leader])


def test_the_env_applies_the_training_plant():
    """A braking command reaches the car 0.2 s (2 steps) later in the delayed plant, at once in the ideal one."""
    speeds = {}
    for name, plant in (("ideal", PlantConfig()), ("delayed", PlantConfig(actuator_delay_s=0.2))):
        env = CarFollowingVectorEnv([_event()], num_envs=1, shuffle=False, plant=plant)
        env.reset(seed=0)
        v = []
        for _ in range(4):
            obs, *_ = env.step(np.array([[-2.0]], dtype=np.float32))
            v.append(float(obs[0, 1]))
        speeds[name] = v
    assert speeds["ideal"][0] == pytest.approx(15.0 - 0.2)
    assert speeds["delayed"][:2] == pytest.approx([15.0, 15.0]) and speeds["delayed"][2] == pytest.approx(14.8)


def test_training_plant_fields_are_checked_and_shared_by_a_population():
    assert TrainConfig().train_actuator_delay_s == TrainConfig().train_actuator_lag_s == 0.0  # the paper's plant
    with pytest.raises(ValueError, match="train_actuator_delay_s"):
        TrainConfig(train_actuator_delay_s=-0.1)
    assert {"train_actuator_delay_s", "train_actuator_lag_s"} <= set(STRUCTURAL)
