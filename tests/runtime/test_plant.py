"""The simulated car (runtime.plant through runtime.simulation.BatchSimulator): actuator delay
and first-order lag, sensor delay and noise, and their command-line options (replay source,
cf-runtime's envelope options)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from interfaces.replay import ReplaySource
from runtime import constants as C
from runtime.cli import main as runtime_main
from runtime.contracts import Command, ControllerBase
from runtime.plant import PlantConfig, plant_options
from runtime.simulation import BatchSimulator, rollout

DT = C.DT_S


def cruise(rows: int = 60, speed_mps: float = 20.0, gap_m: float = 40.0) -> np.ndarray:
    leader = np.full(rows, speed_mps)
    return np.column_stack([np.full(rows, gap_m), np.full(rows, speed_mps), np.zeros(rows), leader])


def applied(plant: PlantConfig, commands) -> list[float]:
    """The acceleration realised in each period for a sequence of commands."""
    sim = BatchSimulator([cruise()], n_slots=1, plant=plant)
    sim.load([0], [0])
    return [float(sim.step(np.array([c])).accel_realised_mps2[0]) for c in commands]


def test_ideal_actuator_applies_each_command_in_its_own_period():
    assert applied(PlantConfig(), [-8.0, 1.0, 0.0]) == pytest.approx([-8.0, 1.0, 0.0])


def test_actuator_delay_shifts_the_command_by_whole_and_fractional_periods():
    step = [-8.0] * 5  # from a steady cruise (0 m/s^2 in the pipeline)
    assert applied(PlantConfig(actuator_delay_s=0.1), step) == pytest.approx([0.0, -8.0, -8.0, -8.0, -8.0])
    assert applied(PlantConfig(actuator_delay_s=0.2), step) == pytest.approx([0.0, 0.0, -8.0, -8.0, -8.0])
    # 0.15 s: the command acts over the second half of the next period, then fully
    assert applied(PlantConfig(actuator_delay_s=0.15), step) == pytest.approx([0.0, -4.0, -8.0, -8.0, -8.0])
    # the velocity lost is exactly the delayed zero-order hold's: 8 m/s^2 * (0.5 s - 0.15 s)
    sim = BatchSimulator([cruise()], n_slots=1, plant=PlantConfig(actuator_delay_s=0.15))
    sim.load([0], [0])
    for _ in range(5):
        sim.step(np.array([-8.0]))
    assert sim.follower_speed_mps[0] == pytest.approx(20.0 - 8.0 * (0.5 - 0.15))


def test_first_order_lag_follows_the_exact_step_response():
    tau = 0.3
    got = applied(PlantConfig(actuator_lag_s=tau), [-6.0] * 6)
    want = [-6.0 * (1.0 - math.exp(-DT * (k + 1) / tau)) for k in range(6)]
    assert got == pytest.approx(want, rel=1e-12)


def test_sensor_delay_reports_the_state_of_n_periods_ago_and_noise_is_seeded_by_content():
    m = cruise()
    m[:, 3] = np.linspace(20.0, 10.0, len(m))  # the leader slows: the gap changes every step
    m[:, 2] = m[:, 3] - m[:, 1]
    sim = BatchSimulator([m], n_slots=1, plant=PlantConfig(sensor_delay_s=0.2))
    sim.load([0], [0])
    truth = [sim.true_observation()[0].copy()]
    seen = [sim.observation()[0]]
    for _ in range(6):
        sim.step(np.array([0.0]))
        truth.append(sim.true_observation()[0].copy())
        seen.append(sim.observation()[0])
    np.testing.assert_allclose(seen[2:], np.array(truth[:-2]).astype(np.float32))
    np.testing.assert_allclose(seen[0], truth[0].astype(np.float32))  # before the event: its first row
    noisy = PlantConfig(gap_noise_m=0.5, relative_speed_noise_mps=0.2, noise_seed=3)

    class Zero(ControllerBase):
        def __init__(self):
            self.seen = []

        def act(self, obs):
            self.seen.append(obs.copy())
            return np.zeros(len(obs))

    other = cruise(60, 15.0, 30.0)
    z = Zero()
    rollout(z, [other, m], plant=noisy)
    batch = np.array([o[1] for o in z.seen])
    with ReplaySource(m, plant=noisy) as src:  # the same event alone: the same noise
        alone, true_gap = [], []
        while not src.finished:
            r = src.read()
            alone.append((r.spacing_m, r.follower_speed_mps, r.relative_speed_mps))
            true_gap.append(src._sim.spacing_m[0])
            src.send(Command(0.0))
    np.testing.assert_array_equal(np.array(alone, dtype=np.float32), batch[: len(alone)])
    err = np.array(alone)[:, 0] - np.array(true_gap)
    assert 0.3 < err.std() < 0.7 and (batch[:, 1] == np.float32(20.0)).all()  # the speed stays exact
    assert plant_options(noisy) == ["--gap-noise-m", "0.5", "--relative-speed-noise-mps", "0.2", "--noise-seed", "3"]


def test_plant_config_refuses_bad_values():
    with pytest.raises(ValueError, match="actuator_delay_s"):
        PlantConfig(actuator_delay_s=-0.1)
    with pytest.raises(ValueError, match="whole number"):
        BatchSimulator([cruise()], plant=PlantConfig(sensor_delay_s=0.15))


@pytest.mark.parametrize("args, needle", [
    (["--actuator-delay-s", "-1"], "--actuator-delay-s"),
    (["--sensor-delay-s", "0.25"], "--sensor-delay-s"),
    (["--envelope-brake", "9"], "--envelope-brake"),
    (["--envelope-min-gap-m", "nan"], "--envelope-min-gap-m"),
])
def test_runtime_options_bad_values_are_one_line_and_exit_2(args, needle, capsys):
    assert runtime_main(["--source", "replay", "--no-rerun", "--no-progress", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cf-runtime: error:") and needle in err and "\n" not in err


def test_runtime_reports_the_envelope_and_drives_a_delayed_plant(tmp_path, capsys):
    out = tmp_path / "s.json"
    ev = tmp_path / "brake.npy"
    m = cruise(200, 20.0, 25.0)
    m[50:, 3] = np.maximum(20.0 - 8.0 * DT * np.arange(1, 151), 0.0)  # the leader brakes at 8 m/s^2
    m[:, 2] = m[:, 3] - m[:, 1]
    arr = np.empty(1, dtype=object)
    arr[0] = m
    np.save(ev, arr, allow_pickle=True)
    base = ["--source", "replay", "--events", str(ev), "--no-rerun", "--no-progress", "--actuator-delay-s", "0.15",
            "--controller", "acc", "--json", str(out)]
    assert runtime_main(base) == 0
    on = json.loads(out.read_text())
    assert on["collisions"] == 0 and on["envelope"]["enabled"] and on["envelope"]["steps"] > 0
    assert on["envelope"]["response_time_s"] == 0.25 and "envelope_emergency" in on["interventions"]
    assert "safety envelope on: acted in" in capsys.readouterr().out
    assert runtime_main([*base, "--envelope", "off"]) == 0
    off = json.loads(out.read_text())
    assert off["collisions"] == 1 and not off["envelope"]["enabled"] and off["envelope"]["steps"] == 0
