"""The driver's controls (runtime.safety.driver): the engagement state machine, a scripted driver through the
replay source and the supervisor, gas override, brake disengage, resume, and the bumpless gap switch."""

from __future__ import annotations

import json

import numpy as np
import pytest

from interfaces.replay import ReplaySource
from runtime.contracts import ControllerState
from runtime.controllers.gap_switch import GapSwitch
from runtime.loop import Loop
from runtime.safety.cruise import CruiseConfig, iso_jerk_limit_mps3
from runtime.safety.driver import AccState, DriverInput, DriverScript, DriverStateMachine
from runtime.safety.supervisor import Supervisor
from runtime.scenarios.bundled import event_from_leader


def test_state_machine_transitions():
    m = DriverStateMachine()
    assert m.step(0, DriverInput(resume=True), 20.0) == AccState.DISENGAGED  # nothing to resume yet
    assert m.step(1, DriverInput(engage=True), 20.0) == AccState.ENGAGED and m.set_speed_mps == 20.0
    assert m.step(2, DriverInput(set_speed_mps=25.0), 20.0) == AccState.ENGAGED and m.set_speed_mps == 25.0
    assert m.step(3, DriverInput(gas=True), 20.0) == AccState.GAS_OVERRIDE
    assert m.step(4, DriverInput(gas=False), 20.0) == AccState.ENGAGED
    assert m.step(5, DriverInput(brake=True, resume=True), 20.0) == AccState.DISENGAGED  # the brake wins
    assert m.step(6, DriverInput(resume=True), 15.0) == AccState.ENGAGED and m.set_speed_mps == 25.0
    assert m.step(7, DriverInput(cancel=True, gap="relaxed"), 15.0) == AccState.DISENGAGED and m.gap == "relaxed"
    assert [t[3] for t in m.transitions] == ["engage", "gas", "gas_released", "brake", "resume", "cancel"]
    assert m.counts["set_speed"] == 1 and m.counts["gap"] == 1


def test_script_is_checked():
    with pytest.raises(ValueError, match="unknown keys"):
        DriverScript([{"t_s": 1.0, "honk": True}], 0.1)
    with pytest.raises(ValueError, match="gap"):
        DriverScript([{"t_s": 1.0, "gap": "sporty"}], 0.1)


SCRIPT = [
    {"t_s": 1.0, "engage": True, "set_speed_mps": 25.0},
    {"t_s": 20.0, "gap": "relaxed"},
    {"t_s": 30.0, "gas": True}, {"t_s": 33.0, "gas": False},
    {"t_s": 40.0, "brake": True}, {"t_s": 41.0, "brake": False},
    {"t_s": 45.0, "resume": True},
    {"t_s": 55.0, "gap": "aggressive"},
]


def test_scripted_drive_engages_overrides_disengages_resumes_and_switches_gap_bumplessly():
    event = event_from_leader(np.full(701, 22.0), 35.0, 22.0)
    ctl = GapSwitch()
    sup = Supervisor(cruise=CruiseConfig(30.0))
    sup.on_gap = ctl.select
    loop = Loop(ctl, sup, keep_commands=True)
    loop.run(ReplaySource(event, driver=DriverScript(SCRIPT, 0.1)))
    cmd, state = np.array(loop.commands), np.array(loop.states)
    assert (state[:10] == ControllerState.DISENGAGED).all() and (cmd[:10] == 0.0).all()
    assert state[10] != ControllerState.DISENGAGED  # engaged at 1 s
    assert (cmd[300:330] >= 0.0).all()  # gas override: no braking
    assert (state[400:450] == ControllerState.DISENGAGED).all() and (state[451:] != ControllerState.DISENGAGED).all()
    assert sup.driver.set_speed_mps == 25.0 and ctl.gap == "aggressive" and ctl.switches == 2
    summary = sup.cruise_summary()["driver"]
    assert summary["events"] == {"brake": 1, "engage": 1, "gap": 2, "gas": 1, "gas_released": 1, "resume": 1}
    assert [t[3] for t in sup.driver.transitions] == ["engage", "gas", "gas_released", "brake", "resume"]
    # bumpless: while engaged and moving, the command never changes faster than the jerk limit (switches included)
    engaged = (state[1:] != ControllerState.DISENGAGED) & (state[:-1] != ControllerState.DISENGAGED)
    speed = 22.0  # the car drives near the leader's 22 m/s throughout
    jump = np.abs(np.diff(cmd))[engaged]
    assert jump.max() <= iso_jerk_limit_mps3(speed - 5.0) * 0.1 + 1e-6
    assert not loop.collisions


def test_cf_runtime_drives_a_scripted_driver(tmp_path):
    from runtime.cli import main
    from runtime.data.events import write_tidy

    events = write_tidy([event_from_leader(np.full(701, 22.0), 35.0, 22.0)], tmp_path / "lead.csv")
    script = tmp_path / "driver.json"
    script.write_text(json.dumps(SCRIPT))
    out, rrd = tmp_path / "s.json", tmp_path / "run.rrd"
    assert main(["--source", "replay", "--events", str(events), "--set-speed", "30", "--driver-script", str(script),
                 "--json", str(out), "--rrd", str(rrd), "--no-progress"]) == 0
    s = json.loads(out.read_text())
    assert s["model"]["controller"] == "ddpg-gap" and s["model"]["switches"] == 2
    assert s["cruise"]["driver"]["transitions"] == 5 and s["collisions"] == 0
    from runtime.rerun_log import read_series, read_texts

    texts = read_texts(rrd, "driver/events")
    assert [t.split("(")[-1].rstrip(")") for t in texts] == ["engage", "gas", "gas_released", "brake", "resume"]
    _, state = read_series(rrd, "supervisor/state")
    assert (state == ControllerState.DISENGAGED).sum() == 10 + 50  # before the engage, and brake to resume
    assert main(["--source", "replay", "--events", str(events), "--driver-script", str(script), "--no-rerun"]) == 2


# -- the driver on the bus: CF_DRIVER from the vehicle to the runtime -------------------------------------------
def test_the_vehicle_sends_the_drivers_controls_and_the_runtime_follows_them_over_can(tmp_path):
    """cf-runtime on a CAN bus with the vehicle simulator in the loop: the simulator's scripted driver
    goes out as CF_DRIVER frames, CanSource hands them to the supervisor, and the same transitions
    happen as in replay; the gap button switches the personality models."""
    from runtime.cli import main
    from runtime.data.events import write_tidy

    events = write_tidy([event_from_leader(np.full(701, 22.0), 35.0, 22.0)], tmp_path / "lead.csv")
    script = tmp_path / "driver.json"
    script.write_text(json.dumps(SCRIPT))
    out = tmp_path / "s.json"
    assert main(["--source", "cf_driver_bus", "--can-interface", "virtual", "--with-vehicle-sim", "--fast",
                 "--events", str(events), "--set-speed", "30", "--driver-script", str(script), "--json", str(out),
                 "--no-rerun", "--no-progress"]) == 0
    s = json.loads(out.read_text())
    assert s["cruise"]["driver"]["events"] == {"brake": 1, "engage": 1, "gap": 2, "gas": 1, "gas_released": 1,
                                                "resume": 1}
    assert s["cruise"]["driver"]["transitions"] == 5 and s["collisions"] == 0
    assert s["model"]["controller"] == "ddpg-gap" and s["model"]["switches"] == 2
    assert s["can"]["rx_cf_driver"]["accepted"] >= 690 and s["can"]["rx_cf_driver"].get("crc", 0) == 0


def test_a_driver_frame_that_fails_its_checks_is_no_press():
    """CF_DRIVER frames have their own receiver: a bad CRC is refused (counted), the period's
    sensor frame is still taken, and the reading carries no driver input."""
    from interfaces.can.driver_frame import DRIVER_MESSAGE, encode_driver
    from interfaces.can.source import CanSource
    from interfaces.can.vehicle_sim import VehicleSim

    sim = VehicleSim("cf_driver_crc", "virtual", [event_from_leader(np.full(50, 20.0), 30.0, 20.0)], 0)
    src = CanSource("cf_driver_crc", "virtual")
    try:
        good = encode_driver(DriverInput(engage=True), 25.0, 0, sim.codec)
        bad = good[:-1] + bytes([good[-1] ^ 0xFF])
        sim.transmit_side(DRIVER_MESSAGE, lambda k: bad)
        sim.step()
        r = src.read()
        assert r.fresh and r.driver is None
        sim.transmit_side(DRIVER_MESSAGE, lambda k: encode_driver(DriverInput(engage=True), 25.0, k, sim.codec))
        sim.step()
        r = src.read()
        assert r.fresh and r.driver == DriverInput(engage=True, set_speed_mps=25.0, gap="standard")
        counts = src.summary()["rx_cf_driver"]
        assert counts["crc"] == 1 and counts["accepted"] == 1
    finally:
        src.close()
        sim.close()
