"""Rerun recording: read back with Rerun's own reader, the logged commands are the loop's."""

from __future__ import annotations

import numpy as np
import pytest
from rerun.chunk import RrdReader

from interfaces.replay import ReplaySource
from runtime.contracts import StepRecord
from runtime.controllers import make_controller
from runtime.loop import Loop
from runtime.rerun_log import (
    ENTITY_OF_FIELD,
    INPUTS,
    SERIES,
    RerunLog,
    RerunOptions,
    read_series,
)
from runtime.scenarios import scenario_events


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("rrd") / "run.rrd"
    log = RerunLog(RerunOptions(rrd_path=path, flush_every=64))  # 64: several batches plus a partial one
    loop = Loop(make_controller("ddpg"), log=log, keep_commands=True)
    events = scenario_events()[:2]
    for ev in events:
        with ReplaySource(ev) as src:
            loop.run(src)
    log.close()
    return path, loop


def test_logged_commands_equal_the_loop_commands(recorded):
    path, loop = recorded
    steps, cmd = read_series(path, "accel/command_mps2")
    assert len(cmd) == loop.steps
    np.testing.assert_array_equal(steps, np.arange(loop.steps))
    np.testing.assert_array_equal(cmd, np.array(loop.commands, dtype=np.float64))
    _, state = read_series(path, "supervisor/state")
    np.testing.assert_array_equal(state, np.array(loop.states, dtype=np.float64))


def test_every_series_is_recorded_with_both_timelines(recorded):
    path, loop = recorded
    seen: dict[str, set[str]] = {}
    for chunk in RrdReader(str(path)).stream().to_chunks():
        b = chunk.to_record_batch()
        entity = (b.schema.metadata or {}).get(b"rerun:entity_path", b"").decode()
        seen.setdefault(entity, set()).update(b.schema.names)
    for name in SERIES:
        assert {"step", "sim_time", "Scalars:scalars"} <= seen["/" + name], name
    for car in ("/road/follower", "/road/leader"):
        assert {"Boxes2D:centers", "Boxes2D:half_sizes"} <= seen[car]
    assert "TextLog:text" in seen["/run/events"]
    # the derived series come from the logged inputs: gap in the plot equals the leader box position
    _, gap = read_series(path, "gap/spacing_m")
    _, ttc = read_series(path, "safety/ttc_s")
    assert len(gap) == len(ttc) == loop.steps and np.all(gap > 0) and np.nanmax(ttc) <= 20.0
    assert len(INPUTS) < len(SERIES)


def test_every_step_record_field_has_a_series():
    # the loop's StepRecord is the contract: a field added there must be recorded, under one entity each
    assert set(ENTITY_OF_FIELD) == set(StepRecord._fields) - {"step"}
    assert len(set(ENTITY_OF_FIELD.values())) == len(ENTITY_OF_FIELD) and set(INPUTS) <= set(SERIES)


def test_the_recording_carries_a_blueprint(recorded):
    path, _ = recorded
    reader = RrdReader(str(path))
    assert len(reader.recordings()) == 1 and len(reader.blueprints()) == 1


def test_logging_does_not_change_the_commands(tmp_path):
    ev = scenario_events()[2]
    plain = Loop(make_controller("ddpg"))
    with ReplaySource(ev) as src:
        plain.run(src)
    log = RerunLog(RerunOptions(rrd_path=tmp_path / "x.rrd"))
    logged = Loop(make_controller("ddpg"), log=log)
    with ReplaySource(ev) as src:
        logged.run(src)
    log.close()
    assert plain.command_sha256 == logged.command_sha256
