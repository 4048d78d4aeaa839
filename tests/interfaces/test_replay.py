"""Replay source and bundled scenarios: closed loop on the shared simulator, and picked by name."""

from __future__ import annotations

import numpy as np
import pytest

from interfaces.replay import ReplaySource
from runtime import constants as C
from runtime.contracts import Command, Source
from runtime.data.events import validate_event
from runtime.kinematics import kinematic_step
from runtime.scenarios import SCENARIOS, hard_braking, scenario_events


def test_scenarios_are_valid_events_with_their_profiles():
    events = scenario_events()
    assert [e.source for e in events] == [f"scenario:{n}" for n in SCENARIOS]
    assert len(events) >= 4
    for e in events:
        validate_event(e.matrix, e.source, e.index)
    lead = hard_braking()[:, 3]
    decel = np.diff(lead) / C.DT_S
    assert decel.min() == pytest.approx(-3.0) and lead[-1] == 0.0 and lead[0] == 20.0
    const = SCENARIOS["constant_speed"]()[:, 3]
    assert np.all(const == const[0])
    waves = SCENARIOS["stop_and_go"]()[:, 3]
    assert waves.min() == 0.0 and waves.max() > 10.0
    away = SCENARIOS["pulling_away"]()
    assert away[-1, 3] > away[0, 3] and away[-1, 0] > away[0, 0]


def test_replay_moves_the_follower_by_the_command_and_the_leader_by_the_data():
    ev = hard_braking()
    src = ReplaySource(ev)
    assert src.steps_total == len(ev) - 1
    r0 = src.read()
    assert (r0.spacing_m, r0.follower_speed_mps, r0.relative_speed_mps) == tuple(
        float(np.float32(x)) for x in ev[0, :3])
    assert r0.leader_speed_mps == ev[0, 3] and r0.fresh and r0.fault is None
    src.send(Command(1.0))
    r1 = src.read()
    nxt = kinematic_step(ev[0, 0], ev[0, 1], ev[0, 2], ev[1, 3], 1.0)
    assert r1.follower_speed_mps == pytest.approx(float(nxt.follower_speed_mps), abs=1e-5)
    assert r1.spacing_m == pytest.approx(float(nxt.spacing_m), abs=1e-5)
    assert r1.leader_speed_mps == ev[1, 3]
    src = ReplaySource(SCENARIOS["constant_speed"]())
    steps = 0
    while not src.finished:
        src.read()
        src.send(Command(0.0))
        steps += 1
    assert steps == src.steps_total and not src.collided


def test_replay_reports_a_collision_and_stops():
    src = ReplaySource(hard_braking())  # never braking behind a leader that stops: a collision
    n = 0
    while not src.finished:
        src.read()
        src.send(Command(0.0))
        n += 1
    assert src.collided and n < src.steps_total
    src.send(Command(0.0))  # sending after the end is ignored, not an error


def test_replay_is_a_registered_source_plugin_with_one_run_per_event():
    from runtime import plugins
    from runtime.contracts import RunContext

    plugin = plugins.load(plugins.SOURCES_GROUP, "replay")
    events = scenario_events()[:2]
    runs = list(plugin.runs("replay", None, RunContext(dt_s=C.DT_S, events=lambda: events)))
    assert [r.steps for r in runs] == [e.steps - 1 for e in events]
    for r, e in zip(runs, events):
        with r.source as src:
            assert isinstance(src, ReplaySource) and isinstance(src, Source) and src.label == f"{e.source}#{e.index}"
        assert src.finished  # closed by the with block
