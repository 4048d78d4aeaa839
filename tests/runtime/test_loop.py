"""The control loop: same trajectories as the batch simulator, deterministic in both pacings,
timing figures, and it survives sources and controllers that fail."""

from __future__ import annotations

import hashlib
import math

import numpy as np
import pytest

from interfaces.replay import ReplaySource
from runtime.contracts import Command, ControllerBase, SensorReading, Source
from runtime.controllers import make_controller
from runtime.loop import Loop, RingStats
from runtime.safety.envelope import EnvelopeConfig
from runtime.scenarios import scenario_events
from runtime.simulation import rollout


class Proportional(ControllerBase):
    """A trivial gap controller (numpy act only, no act_one): exercises the loop's act() path."""

    name = "proportional"

    def act(self, obs: np.ndarray) -> np.ndarray:
        gap, v, rel = obs[:, 0], obs[:, 1], obs[:, 2]
        return (0.1 * (gap - 1.5 * v - 5.0) + 0.5 * rel).astype(np.float32)


def run_events(controller, events, **kw) -> Loop:
    loop = Loop(controller, keep_commands=True, **kw)
    for ev in events:
        with ReplaySource(ev) as src:
            loop.run(src)
    return loop


@pytest.fixture(scope="module")
def events():
    return scenario_events()


@pytest.mark.parametrize("name", ["idm", "ddpg"])
def test_loop_drives_exactly_like_rollout(events, name):
    # the loop's supervisor and the batch rollout apply the one safety envelope (on by default)
    ctrl = make_controller(name)
    loop = run_events(ctrl, events)
    traj = rollout(make_controller(name), events, envelope=EnvelopeConfig())
    expected = np.concatenate([traj.accel_command_mps2[i, : traj.lengths[i] - 1] for i in range(len(events))])
    assert loop.steps == len(expected)
    got = np.array(loop.commands, dtype=np.float32)
    if name == "ddpg":  # the same onnxruntime graph on the same float32 rows: bit-identical
        np.testing.assert_array_equal(got, expected.astype(np.float32))
    else:  # IDM's act_one computes in float64, its batch act returns float32: equal to float32 rounding
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5)
    assert loop.collisions == int(traj.collided.sum())


def test_loop_with_act_only_controller_matches_rollout(events):
    loop = run_events(Proportional(), events)
    traj = rollout(Proportional(), events, envelope=EnvelopeConfig())
    expected = np.concatenate([traj.accel_command_mps2[i, : traj.lengths[i] - 1] for i in range(len(events))])
    np.testing.assert_array_equal(np.array(loop.commands, dtype=np.float32), expected.astype(np.float32))


def test_deterministic_across_runs_and_pacings(events, fake_clock):
    ctrl = make_controller("ddpg")
    fast1 = run_events(ctrl, events)
    fast2 = run_events(make_controller("ddpg"), events)
    clk = fake_clock()
    paced = run_events(make_controller("ddpg"), events, realtime=True, clock=clk, sleep=clk.sleep)
    assert fast1.command_sha256 == fast2.command_sha256 == paced.command_sha256
    # the hash is sha256 of the float32 commands, in order
    assert fast1.command_sha256 == hashlib.sha256(np.array(fast1.commands, dtype="<f4").tobytes()).hexdigest()
    s = paced.summary()
    assert s["pacing"] == "realtime" and s["overruns"] == 0
    assert s["period_jitter_max_ms"] == pytest.approx(0.0, abs=1e-6)  # the fake clock wakes exactly on time
    assert clk.t == pytest.approx(paced.steps * 0.1, rel=1e-9)  # 10 Hz grid: steps * dt of (fake) wall time


def test_real_clock_realtime_prefix_equals_fast(events):
    fast = Loop(make_controller("idm"), keep_commands=True)
    with ReplaySource(events[1]) as src:
        fast.run(src, max_steps=6)
    paced = Loop(make_controller("idm"), keep_commands=True, realtime=True)
    with ReplaySource(events[1]) as src:
        paced.run(src, max_steps=6)
    assert paced.commands == fast.commands
    s = paced.summary()
    assert s["period_jitter_p99_ms"] is not None and s["period_mean_ms"] > 50  # actually paced near 100 ms


def test_summary_keys_and_overruns_with_a_slow_controller(events, fake_clock):
    clk = fake_clock()

    class Slow(ControllerBase):
        name = "slow"

        def act_one(self, gap, v, rel):
            clk.t += 0.15  # 150 ms of (fake) compute: every step overruns the 100 ms period
            return 0.0

    # no deadline here: this is about the timing figures (tests/runtime/test_controller_call_deadline.py has the deadline)
    loop = Loop(Slow(), realtime=True, clock=clk, sleep=clk.sleep, controller_budget_s=math.inf)
    with ReplaySource(events[0]) as src:
        loop.run(src, max_steps=20)
    s = loop.summary()
    for key in ("steps", "collisions", "min_ttc_s", "command_sha256", "period_jitter_p99_ms", "compute_p99_ms",
                "overruns", "interventions", "controller_p99_ms", "period_jitter_p50_ms", "period_jitter_max_ms"):
        assert key in s
    assert s["steps"] == 20 and s["overruns"] == 20
    assert s["compute_p99_ms"] == pytest.approx(150.0) and s["controller_p99_ms"] == pytest.approx(150.0)
    assert s["period_jitter_p99_ms"] == pytest.approx(50.0)


class Flaky(Source):
    """Raises on some reads and sends; returns garbage on others."""

    name = "flaky"

    def __init__(self, n: int) -> None:
        self.i = 0
        self.n = n
        self.sent: list[Command] = []

    @property
    def finished(self) -> bool:
        return self.i >= self.n

    def read(self) -> SensorReading:
        self.i += 1
        if self.i % 7 == 0:
            raise OSError("bus went away")
        if self.i % 5 == 0:
            return SensorReading(math.nan, 10.0, 0.0)
        return SensorReading(30.0, 10.0, 0.0)

    def send(self, command: Command) -> None:
        if self.i % 11 == 0:
            raise OSError("send failed")
        self.sent.append(command)


def test_loop_survives_failing_source_and_controller():
    class Exploding(ControllerBase):
        def act_one(self, gap, v, rel):
            raise RuntimeError("boom")

    src = Flaky(100)
    loop = Loop(make_controller("idm"), keep_commands=True)
    assert loop.run(src) == 100
    assert all(math.isfinite(c.accel_mps2) and -3 <= c.accel_mps2 <= 3 for c in src.sent)
    s = loop.summary()
    assert s["source_errors"] == {"read:OSError": 14, "send:OSError": 9}
    assert s["interventions"]["nonfinite"] + s["interventions"]["source_error"] >= 14 + 17
    boom = Loop(Exploding())
    boom.run(Flaky(10))
    assert boom.controller_errors > 0 and boom.summary()["interventions"]["policy_nonfinite"] > 0


def test_ring_stats_memory_is_fixed():
    r = RingStats(capacity=8)
    for x in range(100):
        r.add(float(x))
    assert r.count == 100 and r.max == 99.0
    assert len(r.values()) == 8 and set(r.values()) == set(range(92, 100))
