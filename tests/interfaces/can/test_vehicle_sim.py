"""VehicleSim and CanSource talking over a real python-can virtual bus; the cf-vehicle-sim CLI."""

from __future__ import annotations

import itertools
import json
import math
import socket
import threading
import time

import can
import numpy as np
import pytest

from interfaces.can.cli import main
from interfaces.can.codec import (
    COMMAND_FRAME_ID,
    COMMAND_MESSAGE,
    SENSOR_MESSAGE,
    RxChecker,
    default_codec,
)
from interfaces.can.faults import Fault, FaultyBus
from interfaces.can.source import CanSource
from interfaces.can.vehicle_sim import TIMEOUT_DECEL_MPS2, VehicleSim, as_events
from runtime.contracts import Command, ControllerState
from runtime.data.events import write_tidy
from runtime.simulation import BatchSimulator

NO_AGE = math.inf
"""Fault-count runs go as fast as possible: without the wall-clock age check, a loaded machine's
scheduler cannot add an aged frame to their exact counts (the age check has its own tests)."""
_channels = itertools.count()
codec = default_codec()


def channel() -> str:
    return f"test-vehicle-sim-{next(_channels)}"


def wave_event(rows: int = 400, speed_mps: float = 15.0, spacing0_m: float = 25.0) -> np.ndarray:
    t = np.arange(rows) * 0.1
    leader = np.maximum(speed_mps + 4.0 * np.sin(2 * np.pi * t / 25.0), 0.0)
    follower = np.full(rows, speed_mps)
    rel = leader - follower
    spacing = spacing0_m + np.concatenate([[0.0], np.cumsum(0.5 * (rel[1:] + rel[:-1]) * 0.1)])
    return np.column_stack([spacing, follower, rel, leader])


def follow(gap_m: float, speed_mps: float, rel_mps: float) -> float:
    """A plain constant-time-gap controller (1.5 s + 4 m), enough to follow a leader."""
    return float(np.clip(0.25 * (gap_m - 4.0 - 1.5 * speed_mps) + 0.7 * rel_mps, -3.0, 3.0))


def drive(events, event_index: int = 0, steps: int | None = None):
    """Closed loop over the bus; returns (states, readings, commands as received by the sim)."""
    ch = channel()
    states, readings, received = [], [], []
    with VehicleSim(ch, "virtual", events, event_index, max_age_s=NO_AGE) as sim, \
            CanSource(ch, "virtual", max_age_s=NO_AGE) as src:
        while not sim.finished and (steps is None or len(states) < steps):
            states.append(sim.step())
            r = src.read()
            readings.append(r)
            a = follow(r.spacing_m, r.follower_speed_mps, r.relative_speed_mps)
            src.send(Command(a))
            received.append(quantised(a))
        summary = sim.summary()
    return states, readings, received, summary


def quantised(accel_mps2: float) -> float:
    """The command as the vehicle decodes it (0.001 m/s^2 steps)."""
    return codec.decode(COMMAND_FRAME_ID, codec.encode(COMMAND_MESSAGE, accel_cmd_mps2=accel_mps2,
                                                       controller_state=0)).accel_cmd_mps2


def check_following(events, event_index=0):
    states, readings, received, summary = drive(events, event_index)
    matrix = as_events(events)[event_index].matrix
    rows = len(matrix)
    assert len(states) == rows and summary["finished"] and summary["collisions"] == 0
    assert [s.row for s in states] == list(range(rows)) and states[-1].finished
    assert summary["commands"]["accepted"] == rows - 1 and summary["frames_sent"] == rows
    # every reading is the sim's state of that period, to the frame's resolution
    for s, r in zip(states, readings):
        assert r.fresh and r.fault is None and r.lead_valid
        assert abs(r.spacing_m - s.spacing_m) <= 0.005 + 1e-9
        assert abs(r.follower_speed_mps - s.follower_speed_mps) <= 0.005 + 1e-9
    # the follower was moved by exactly the commands it received, through the project's simulator
    ref = BatchSimulator([matrix], n_slots=1)
    ref.load([0], [0])
    for s, a in zip(states[1:], received):
        ref.step(np.array([a]))
        assert s.spacing_m == ref.spacing_m[0] and s.follower_speed_mps == ref.follower_speed_mps[0]
        assert s.accel_applied_mps2 == a
    # and it follows: the gap stays positive and the speeds meet
    gaps = np.array([s.spacing_m for s in states])
    rel = np.array([s.relative_speed_mps for s in states])
    half = len(rel) // 2
    assert gaps.min() > 2.0
    assert abs(rel[half:].mean()) < 0.5 and np.abs(rel[half:]).max() < 4.0
    return states


def test_follower_follows_the_leader_over_the_bus():
    states = check_following([wave_event()])
    speeds = np.array([[s.follower_speed_mps, s.leader_speed_mps] for s in states])
    assert np.corrcoef(speeds[100:, 0], speeds[100:, 1])[0, 1] > 0.9


@pytest.mark.ngsim
def test_follower_follows_an_ngsim_leader(ngsim_events):
    check_following(ngsim_events, 3)


def test_all_events_in_turn():
    events = [wave_event(60), wave_event(40, speed_mps=8.0, spacing0_m=12.0), wave_event(50)]
    states, readings, received, summary = drive(events, None)
    assert len(states) == 150 and summary["events_started"] == summary["events"] == 3
    assert summary["rows_driven"] == 147 and summary["finished"] and summary["collisions"] == 0
    numbers = [s.event_number for s in states]
    assert numbers == [0] * 60 + [1] * 40 + [2] * 50
    for first in (0, 60, 100):  # each event starts at its first row, sent before anything moves
        assert states[first].row == 0 and not states[first].moved
        assert readings[first].spacing_m == pytest.approx(events[numbers[first]][0, 0], abs=0.005)
    assert all(s.moved for k, s in enumerate(states) if k not in (0, 60, 100))
    assert states[-1].finished and not any(s.finished for s in states[:-1])


def test_sim_waits_for_the_first_command_then_holds_and_times_out():
    ch = channel()
    with VehicleSim(ch, "virtual", [wave_event()], command_timeout_s=0.5) as sim, \
            can.Bus(channel=ch, interface="virtual") as ctl:
        chk = RxChecker(SENSOR_MESSAGE)
        waiting = [sim.step() for _ in range(4)]
        assert [s.moved for s in waiting] == [False] * 4 and all(s.row == 0 and s.frame_sent for s in waiting)
        for _ in range(4):  # frames keep coming, each with the next counter
            msg = ctl.recv(timeout=1)
            assert chk.check(msg.arbitration_id, msg.data).ok
            chk.end_period()

        def command(a, counter):
            ctl.send(can.Message(arbitration_id=COMMAND_FRAME_ID, is_extended_id=False,
                                 data=codec.encode(COMMAND_MESSAGE, counter, accel_cmd_mps2=a,
                                                   controller_state=int(ControllerState.ACTIVE))))

        command(1.0, 0)
        s = sim.step()
        assert s.moved and s.row == 1 and s.accel_applied_mps2 == 1.0 and s.command_fresh
        held = [sim.step() for _ in range(8)]
        # no new command: 1.0 is held for 0.4 s, then the vehicle brakes on its own
        assert [h.accel_applied_mps2 for h in held] == [1.0] * 4 + [TIMEOUT_DECEL_MPS2] * 4
        assert [h.command_timed_out for h in held] == [False] * 4 + [True] * 4
        command(-2.5, 1)
        s = sim.step()
        assert s.accel_applied_mps2 == -2.5 and not s.command_timed_out
        held = [sim.step() for _ in range(6)]
        assert [h.accel_applied_mps2 for h in held] == [-2.5] * 6  # holding a harder brake than the timeout's
        assert sim.timeout_periods == 6


def test_the_scripted_driver_runs_on_the_drives_clock_not_before_the_runtime_listens():
    """The vehicle waits for the first command, maybe for seconds (another process starts later): the
    script's engage at 1 s goes out at the drive's 1 s, row 10, once, not at the vehicle's tenth period
    while nobody listens (over two processes that lost the demo's engage: the car never engaged)."""
    from interfaces.can.driver_frame import DRIVER_MESSAGE, driver_input
    from runtime.safety.driver import DriverScript

    ch = channel()
    script = DriverScript([{"t_s": 1.0, "engage": True, "set_speed_mps": 25.0}, {"t_s": 1.5, "gap": "relaxed"}], 0.1)
    with VehicleSim(ch, "virtual", [wave_event()], driver=script, max_age_s=NO_AGE) as sim, \
            can.Bus(channel=ch, interface="virtual") as ctl:
        driver_id = codec.frame_id(DRIVER_MESSAGE)

        def pressed() -> list[tuple[int, bool, float, str]]:
            out = []
            while (msg := ctl.recv(timeout=0.0)) is not None:
                if msg.arbitration_id == driver_id:
                    d = driver_input(codec.decode(driver_id, msg.data))
                    out.append((sim.state.row, d.engage, d.set_speed_mps, d.gap))
            return out

        for _ in range(30):  # three seconds without a command: the car stands at its first row
            sim.step()
        waiting = pressed()
        assert len(waiting) == 30 and not any(e for _, e, _, _ in waiting)
        assert {(s, g) for _, _, s, g in waiting} == {(30.0, "standard")}  # the wheel as it is
        frames = []
        for k in range(20):
            ctl.send(can.Message(arbitration_id=COMMAND_FRAME_ID, is_extended_id=False,
                                 data=codec.encode(COMMAND_MESSAGE, k, accel_cmd_mps2=0.0,
                                                   controller_state=int(ControllerState.ACTIVE))))
            sim.step()
            frames += pressed()
        assert [row for row, engage, _, _ in frames if engage] == [10]
        assert [(s, g) for row, _, s, g in frames if row == 15] == [(25.0, "relaxed")]


def test_sim_rejects_corrupt_commands_and_keeps_the_last_valid_one():
    ch = channel()
    ctl = FaultyBus(can.Bus(channel=ch, interface="virtual"), [Fault.corrupt_crc(start=5), Fault.nan_payload(start=8),
                                                                Fault.freeze_counter(start=11, frames=2)],
                    target_id=COMMAND_FRAME_ID)
    applied = []
    with VehicleSim(ch, "virtual", [wave_event()]) as sim, CanSource(ch, bus=ctl) as src:
        for k in range(20):
            applied.append(sim.step().accel_applied_mps2)
            src.read()
            src.send(Command(0.1 * k))  # command k is applied at step k + 1, unless rejected
    counts = sim.command_counts
    assert (counts.crc, counts.range, counts.repeated, counts.frames_lost) == (1, 1, 2, 0)
    expected = [0.0] + [round(0.1 * k, 3) for k in range(19)]
    for k in (5, 8, 11, 12):  # rejected: the previous command is held
        expected[k + 1] = expected[k]
    assert applied == pytest.approx(expected, abs=1e-9)


def test_collision_ends_the_event():
    rows = 200
    leader = np.concatenate([np.full(50, 10.0), np.zeros(rows - 50)])
    m = wave_event(rows)
    m[:, 3] = leader
    m[:, 1] = 10.0
    m[:, 2] = leader - 10.0
    m[:, 0] = 15.0 + np.concatenate([[0.0], np.cumsum(0.5 * (m[1:, 2] + m[:-1, 2]) * 0.1)])
    m[:, 0] = np.maximum(m[:, 0], 0.5)  # only row 0 matters to the closed loop
    ch = channel()
    with VehicleSim(ch, "virtual", [m], wait_for_command=False) as sim, CanSource(ch, "virtual") as src:
        while not sim.finished:
            state = sim.step()
            r = src.read()
            src.send(Command(0.0))  # never brakes
        assert state.collided and state.finished and state.row < rows - 1 and state.spacing_m <= 0
        assert r.fresh and r.spacing_m == 0.0  # the radar saturates at 0 m
        after = sim.step()
        assert not after.frame_sent and not after.moved and sim.frames_sent == sim.steps == state.step + 1


def test_gap_beyond_the_radar_range_means_no_lead():
    m = wave_event(50, spacing0_m=300.0)
    ch = channel()
    with VehicleSim(ch, "virtual", [m], wait_for_command=False) as sim, CanSource(ch, "virtual") as src:
        sim.step()
        r = src.read()
        assert r.fresh and not r.lead_valid and r.spacing_m == 250.0


def test_events_are_chosen_by_the_data_layer(tmp_path):
    m = wave_event(30)
    ch = channel()
    with VehicleSim(ch, "virtual", [wave_event(20), m], -1) as sim:
        assert len(sim.events) == 1 and np.array_equal(sim.event.matrix, m) and sim.event.source == "array"
    with pytest.raises(ValueError, match="out of range; 2 events loaded"):
        VehicleSim(ch, "virtual", [wave_event(20), m], 5)
    with pytest.raises(ValueError, match="no events"):
        VehicleSim(ch, "virtual", [], 0)


def test_the_vehicle_takes_the_emergency_braking_the_dbc_carries():
    """The envelope's -8 m/s^2 reaches the plant over the bus, not clipped to the policy's -3."""
    ch = channel()
    with VehicleSim(ch, "virtual", [wave_event()]) as sim, CanSource(ch, "virtual") as src:
        applied = []
        for accel in (0.0, -8.0, -8.0, -9.999, -12.0):
            applied.append(sim.step().accel_applied_mps2)
            src.read()
            src.send(Command(accel))
        applied.append(sim.step().accel_applied_mps2)
    assert applied[1:] == [0.0, -8.0, -8.0, -9.999, -10.0]  # -12 saturates at the signal's range


# --- CLI ---------------------------------------------------------------------------------
def test_cli_help_and_bad_input(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--channel", "--can-interface", "--events", "--event", "--seconds", "--command-timeout", "--json"):
        assert opt in out
    path = write_tidy([wave_event(20)], tmp_path / "ev.csv")
    assert main(["--events", str(path), "--event", "3", "--can-interface", "virtual"]) == 2
    assert "--event: index 3 out of range; 1 events loaded" in capsys.readouterr().err
    assert main(["--events", str(tmp_path / "none.csv"), "--can-interface", "virtual"]) == 2
    assert "none.csv" in capsys.readouterr().err
    assert main(["--events", str(path), "--channel", "cfnone0"]) == 2
    err = capsys.readouterr().err
    assert "sudo ip link add dev cfnone0 type vcan" in err and err.count("\n") == 1
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        url = f"ws://127.0.0.1:{s.getsockname()[1]}/"
    assert main(["--events", str(path), "--can-interface", "remote", "--channel", url]) == 2
    err = capsys.readouterr().err
    assert "start the bus server first: cf-bus-server" in err and err.count("\n") == 1
    assert main(["--events", str(path), "--seconds", "0"]) == 2
    assert main(["--events", str(path), "--event", "first"]) == 2
    capsys.readouterr()
    # an output that cannot be written is refused before the bus opens, and the input is never overwritten
    assert main(["--events", str(path), "--can-interface", "virtual", "--json", str(tmp_path)]) == 2
    assert capsys.readouterr().err.startswith(f"cf-vehicle-sim: error: --json: {tmp_path}")
    assert main(["--events", str(path), "--can-interface", "virtual", "--json", str(path)]) == 2
    assert "would destroy the input" in capsys.readouterr().err


def test_cli_runs_in_real_time_against_a_controller(tmp_path):
    path = write_tidy([wave_event(100)], tmp_path / "ev.csv")
    ch = channel()
    out = tmp_path / "sim.json"
    rc = []
    with CanSource(ch, "virtual") as src:
        t = threading.Thread(target=lambda: rc.append(main(["--channel", ch, "--can-interface", "virtual", "--events",
                                                            str(path), "--seconds", "1.5", "--json", str(out),
                                                            "--quiet"])))
        t0 = time.monotonic()
        t.start()
        fresh = 0
        while t.is_alive() and time.monotonic() - t0 < 10:
            r = src.read()
            fresh += r.fresh
            if r.fresh:
                src.send(Command(follow(r.spacing_m, r.follower_speed_mps, r.relative_speed_mps)))
            time.sleep(0.01)
        t.join(5)
        elapsed = time.monotonic() - t0
    assert rc == [0]
    summary = json.loads(out.read_text())
    assert summary["steps"] == 15 and 1.3 < elapsed < 5.0  # paced at 10 Hz
    assert summary["moved_steps"] >= 10 and summary["commands"]["accepted"] >= 10
    assert summary["commands"]["crc"] == 0 and summary["collisions"] == 0 and fresh >= 10
    assert math.isfinite(summary["min_gap_m"])


@pytest.mark.parametrize("script, extra, words", [
    ('[{"t_s": 1.0, "honk": true}]', [], "--driver-script: driver script entry 0: unknown keys honk"),
    ("not json", [], "--driver-script:"),
    ('[{"t_s": 1.0, "engage": true}]', ["--wheel-set-speed", "99"], "--wheel-set-speed: must be a speed in [0, 70]"),
])
def test_a_driver_script_that_cannot_drive_is_one_line(tmp_path, capsys, script, extra, words):
    path = tmp_path / "driver.json"
    path.write_text(script)
    assert main(["--channel", "cf_vsim_driver", "--can-interface", "virtual", "--driver-script", str(path),
                 *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err


def test_driver_frames_are_not_sent_beside_authenticated_ones(tmp_path, capsys):
    from interfaces.can.secoc import write_new_key

    path = tmp_path / "driver.json"
    path.write_text('[{"t_s": 1.0, "engage": true}]')
    key = write_new_key(tmp_path / "can.key")
    assert main(["--channel", "cf_vsim_driver_key", "--can-interface", "virtual", "--driver-script", str(path),
                 "--can-key", str(key)]) == 2
    assert "CF_DRIVER frames are plain" in capsys.readouterr().err
