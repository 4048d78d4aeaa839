"""A platoon of N followers behind one leader, many platoons at once, stepped as one batch.

Follower i (1..N) of platoon b follows vehicle i - 1 (vehicle 0 is the leader, whose speed is
given). Every step the controller sees all B x N followers' readings as one (B N, 3) batch
(``Controller.act``), each row its own follower with its own controller state (``reset(B N)``),
its own plant (``runtime.plant``: actuator delay and lag, sensor delay and noise) and its own
safety envelope (``runtime.safety.envelope``, batched as ``runtime.simulation.rollout`` does: the
command clipped to the policy's [-3, 3], as the supervisor does, then limited by the envelope).
The supervisor's input rules (faults, stale or out-of-range readings, no leader) never fire on
simulated readings, so the clip and the envelope are all of it that acts here.

The cars move by the paper's kinematic update (``runtime.kinematics.kinematic_step``); a
follower's "leader speed next step" is its predecessor's new speed of the same step, so the
whole platoon advances together and exactly as one car behind a replayed leader would.

A follower whose gap reaches 0 has collided (``collided``); the simulation goes on (the gap
may go negative), so the other followers' numbers are still reported, but a platoon with a
collision certifies nothing.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from runtime import constants as C
from runtime.contracts import Controller
from runtime.kinematics import is_collision, kinematic_step
from runtime.plant import Actuator, PlantConfig, Sensor
from runtime.safety.envelope import Envelope, EnvelopeConfig


@dataclass(frozen=True)
class PlatoonRun:
    """The trajectories of B platoons of N followers over T steps (index 0 of ``speed_mps``: the leader)."""

    speed_mps: np.ndarray
    """(B, N + 1, T) speeds: the leader first, then followers 1..N."""
    gap_m: np.ndarray
    """(B, N, T) gap of each follower to its predecessor (bumper to bumper)."""
    accel_command_mps2: np.ndarray
    """(B, N, T - 1) the commands sent (after the clip and the envelope)."""
    collided: np.ndarray
    """(B, N) the follower's gap reached 0 at some step."""
    envelope_steps: np.ndarray
    """(B, N) steps in which the envelope changed the command."""
    dt_s: float

    @property
    def n_vehicles(self) -> int:
        return self.gap_m.shape[1]

    def position_m(self) -> np.ndarray:
        """(B, N + 1, T) each vehicle's front position, the leader starting at 0 (the gaps taken as
        bumper to bumper, vehicles of zero length): for space-time plots."""
        leader = np.concatenate([np.zeros(self.speed_mps.shape[:1] + (1,)),
                                 np.cumsum(0.5 * (self.speed_mps[:, 0, 1:] + self.speed_mps[:, 0, :-1]), axis=1)
                                 * self.dt_s], axis=1)
        behind = np.cumsum(self.gap_m, axis=1)
        return np.concatenate([leader[:, None, :], leader[:, None, :] - behind], axis=1)


def envelope_for_plant(envelope: EnvelopeConfig, plant: PlantConfig) -> EnvelopeConfig:
    """The envelope as an integration configures it for this car: its response time covers the
    actuator delay plus the lag (a first-order lag of tau loses, after a step of the command, at
    most the speed a pure delay of tau would, so delay + lag bounds it) and the sensor delay,
    when those are longer than the envelope's own."""
    return dataclasses.replace(
        envelope, actuator_delay_s=max(envelope.actuator_delay_s, plant.actuator_delay_s + plant.actuator_lag_s),
        sensor_delay_s=max(envelope.sensor_delay_s, plant.sensor_delay_s))


def _sensor(plant: PlantConfig, n: int, steps: int, dt_s: float) -> Sensor:
    """One sensor per follower. The noise is drawn per follower from ``noise_seed`` and the
    follower's index (each follower's "event rows" are its index, so each gets its own draw)."""
    if plant.noisy:
        rows = np.repeat(np.arange(n, dtype=np.float64), steps)[:, None] * np.ones(4)
        starts, lengths = np.arange(n) * steps, np.full(n, steps)
    else:  # the rows only seed the noise: without noise one row per follower suffices
        rows, starts, lengths = np.zeros((n, 4)), np.arange(n), np.ones(n, dtype=np.int64)
    return Sensor(plant, n, dt_s, rows, starts, lengths)


def simulate_platoon(controller: Controller, leader_speed_mps: np.ndarray, n_vehicles: int,
                     gap0_m: np.ndarray, plant: PlantConfig = PlantConfig(),
                     envelope: EnvelopeConfig | None = EnvelopeConfig(), dt_s: float = C.DT_S) -> PlatoonRun:
    """Drive B platoons of ``n_vehicles`` followers behind ``leader_speed_mps`` ((B, T) or (T,)).

    Every follower starts at the leader's first speed with no acceleration, follower i of
    platoon b at gap ``gap0_m[b]`` (a (B,) array, or (B, N) for one gap per follower), its
    actuator holding 0 m/s^2 and its sensor's history the initial state (an equilibrium, when
    ``gap0_m`` is the controller's equilibrium gap at that speed). ``envelope`` None or disabled:
    the commands are only clipped to [-3, 3]."""
    leader = np.atleast_2d(np.asarray(leader_speed_mps, dtype=np.float64))
    n_platoons, steps = leader.shape
    if n_vehicles < 1 or steps < 2:
        raise ValueError(f"a platoon needs at least 1 follower and 2 steps, got {n_vehicles} and {steps}")
    shape = (n_platoons, n_vehicles)
    n = n_platoons * n_vehicles
    gap = np.broadcast_to(np.asarray(gap0_m, dtype=np.float64).reshape(n_platoons, -1), shape).reshape(n).copy()
    speed = np.repeat(leader[:, 0], n_vehicles)
    rel = np.zeros(n)
    speeds = np.empty((n_platoons, n_vehicles + 1, steps))
    gaps = np.empty((n_platoons, n_vehicles, steps))
    commands = np.empty((n_platoons, n_vehicles, steps - 1))
    speeds[:, 0] = leader
    speeds[:, 1:, 0], gaps[:, :, 0] = speed.reshape(shape), gap.reshape(shape)
    all_rows, everyone = np.arange(n), np.ones(n, dtype=bool)
    actuator = Actuator(plant, n, dt_s)
    actuator.load(all_rows, np.zeros(n))
    sensor = _sensor(plant, n, steps, dt_s)
    sensor.load(all_rows, np.stack([gap, speed, rel], axis=1))
    guard = Envelope(envelope, n, dt_s) if envelope is not None and envelope.enabled else None
    envelope_steps = np.zeros(n, dtype=np.int64)
    collided = is_collision(gap)
    controller.reset(n)
    for t in range(steps - 1):
        obs = (sensor.read(all_rows, np.full(n, t)) if sensor.enabled
               else np.stack([gap, speed, rel], axis=1)).astype(np.float32)
        accel = np.clip(np.nan_to_num(np.asarray(controller.act(obs), dtype=np.float64).reshape(n), nan=0.0),
                        C.ACCEL_MIN_MPS2, C.ACCEL_MAX_MPS2)
        if guard is not None:
            accel, code = guard.limit(obs, accel)
            guard.sent(accel)
            envelope_steps += code > 0
        accel = np.clip(accel, plant.accel_min_mps2, plant.accel_max_mps2)
        applied = actuator.apply(accel, everyone)
        speed_next = np.maximum(speed + applied * dt_s, 0.0).reshape(shape)
        ahead_next = np.concatenate([leader[:, t + 1, None], speed_next[:, :-1]], axis=1).reshape(n)
        nxt = kinematic_step(gap, speed, rel, ahead_next, applied, dt_s)
        gap, speed, rel = nxt.spacing_m, nxt.follower_speed_mps, nxt.relative_speed_mps
        sensor.push(np.stack([gap, speed, rel], axis=1), everyone)
        collided |= is_collision(gap)
        commands[:, :, t] = accel.reshape(shape)
        speeds[:, 1:, t + 1], gaps[:, :, t + 1] = speed.reshape(shape), gap.reshape(shape)
    return PlatoonRun(speeds, gaps, commands, collided.reshape(shape), envelope_steps.reshape(shape), dt_s)


def equilibrium_gap_m(controller: Controller, speed_mps: np.ndarray, max_gap_m: float = 200.0,
                      resolution_m: float = 0.05) -> np.ndarray:
    """Per speed, the gap at which the controller holds that speed behind a leader at the same
    speed (its command crosses 0 from below as the gap grows), found on a grid of gaps one batch
    per speed; NaN where the command never crosses 0 (no equilibrium below ``max_gap_m``, e.g. an
    IDM asked to hold more than its desired speed). Linear interpolation between grid points."""
    speeds = np.atleast_1d(np.asarray(speed_mps, dtype=np.float64))
    grid = np.arange(resolution_m, max_gap_m + resolution_m / 2, resolution_m)
    out = np.full(len(speeds), np.nan)
    for k, v in enumerate(speeds):
        obs = np.stack([grid, np.full_like(grid, v), np.zeros_like(grid)], axis=1).astype(np.float32)
        controller.reset(len(grid))
        accel = np.asarray(controller.act(obs), dtype=np.float64).reshape(-1)
        up = np.flatnonzero((accel[:-1] < 0.0) & (accel[1:] >= 0.0))
        if len(up):
            j = up[0]
            out[k] = grid[j] + (grid[j + 1] - grid[j]) * (-accel[j]) / (accel[j + 1] - accel[j])
    return out
