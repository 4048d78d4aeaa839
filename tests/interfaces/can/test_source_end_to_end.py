"""End to end over python-can's virtual bus: the runtime against the vehicle simulator,
with faults injected on the bus, a flood from a second thread, and a short run as fast as possible
(the long soak is the benchmark `cf-bench soak`)."""

from __future__ import annotations

import itertools
import math
import threading
import time

import can

from interfaces.can.codec import COMMAND_FRAME_ID, SENSOR_FRAME_ID
from interfaces.can.faults import Fault, FaultyBus
from interfaces.can.source import CanSource
from interfaces.can.vehicle_sim import VehicleSim
from runtime.cli import main
from runtime.contracts import ControllerState
from runtime.controllers import make_controller
from runtime.loop import Loop
from runtime.rerun_log import RerunLog, RerunOptions, read_series
from runtime.scenarios import SCENARIOS, scenario_events

NO_AGE = math.inf
"""Fault-count runs go as fast as possible: without the wall-clock age check, a loaded machine's
scheduler cannot add an aged frame to their exact counts (the age check has its own tests)."""
_channels = itertools.count()
A, F = int(ControllerState.ACTIVE), int(ControllerState.FALLBACK)


def channel() -> str:
    return f"cf_test_{next(_channels)}"


def drive(steps: int, sensor_faults=(), command_faults=(), controller: str = "idm", event=None, log=None,
          on_step=None, seed: int = 0):
    """One run: VehicleSim (sensor side, faults on its bus) <-> CanSource (runtime side)."""
    ch = channel()
    events = [event if event is not None else SCENARIOS["stop_and_go"]()]
    vbus = FaultyBus(can.Bus(channel=ch, interface="virtual"), list(sensor_faults), seed=seed)
    rbus = FaultyBus(can.Bus(channel=ch, interface="virtual"), list(command_faults), target_id=COMMAND_FRAME_ID)
    sim = VehicleSim(ch, "virtual", events, 0, bus=vbus, max_age_s=NO_AGE)
    src = CanSource(ch, "virtual", bus=rbus, max_age_s=NO_AGE)
    loop = Loop(make_controller(controller), log=log, keep_commands=True)
    try:
        loop.run(src, max_steps=steps, peers=[sim], stop=lambda: sim.finished, on_step=on_step)
    finally:
        src.close()
        sim.close()
    return loop, src, sim, vbus, rbus


def assert_commands_safe(loop: Loop) -> None:
    assert all(math.isfinite(c) and -3.0 <= c <= 3.0 for c in loop.commands)


def test_clean_run_matches_the_vehicle_and_is_deterministic():
    a, src, sim, _, _ = drive(300, controller="ddpg")
    b, *_ = drive(300, controller="ddpg")
    assert a.steps == 300 and a.not_fresh == 0
    # no input rule fires on a clean bus (the safety envelope may limit in the slow phase of the waves)
    assert not [r for r in a.supervisor.interventions if not r.startswith("envelope_")]
    assert a.command_sha256 == b.command_sha256
    assert src.counts.accepted == 300 and src.counts.frames_lost == 0
    assert sim.command_counts.accepted == 299  # the last command is sent after the vehicle's last step
    assert_commands_safe(a)


def test_injected_faults_are_detected_counted_and_recovered_from():
    faults = [
        Fault.corrupt_crc(start=100),
        Fault.freeze_counter(start=150, frames=3),
        Fault.nan_payload(start=200, frames=2),
        Fault.wrong_dlc(start=250),
        Fault.unknown_id(start=300),
        Fault.duplicate(start=350),
        Fault.delay(start=400, by=1),
        Fault.outage(start=500, frames=10),  # 1 s without sensor frames
    ]
    loop, src, sim, vbus, _ = drive(700, sensor_faults=faults)
    assert loop.steps == 700
    assert_commands_safe(loop)
    # the receiver's counters are exactly what was injected
    rx = src.counts.as_dict()
    for key, value in vbus.expected_rx_counts().items():
        assert rx[key] == value, key
    s = loop.summary()
    # the supervisor's interventions, by reason: one per faulty period; stale from the 3rd lost period on
    assert s["interventions"] == {"crc": 1, "counter": 3, "range": 2, "dlc": 1, "stale": 8}
    assert s["not_fresh_steps"] == 1 + 3 + 2 + 1 + 1 + 10  # duplicates and unknown ids cost nothing
    # fallback entered at the fault and left after 3 valid frames, as documented
    assert loop.transitions == [
        (100, "FALLBACK", "crc"), (103, "ACTIVE", None),
        (150, "FALLBACK", "counter"), (155, "ACTIVE", None),
        (200, "FALLBACK", "range"), (204, "ACTIVE", None),
        (250, "FALLBACK", "dlc"), (253, "ACTIVE", None),
        (502, "FALLBACK", "stale"), (512, "ACTIVE", None),
    ]
    assert s["fallback_entries"] == 5 and s["fallback_steps"] == 3 + 5 + 4 + 3 + 10
    # the state went out on the bus: the vehicle received FALLBACK commands during the outage's tail
    assert loop.states[505] == F and loop.states[520] == A
    assert sim.command_counts.accepted == 699 and s["collisions"] == 0


def test_ten_percent_dropped_frames():
    loop, src, _, vbus, _ = drive(1000, sensor_faults=[Fault.drop(0.10)], seed=3)
    assert_commands_safe(loop)
    dropped = vbus.injected.dropped
    assert 60 <= dropped <= 140  # 10 % of 1000, seeded
    assert loop.not_fresh == dropped == src.counts.frames_lost
    # stale only where 3+ frames in a row were lost: expected from the lost-frame pattern
    expected_stale, run = 0, 0
    for fresh in loop.fresh:
        run = 0 if fresh else run + 1
        expected_stale += run >= 3
    assert loop.supervisor.interventions.get("stale", 0) == expected_stale
    assert set(loop.supervisor.interventions) <= {"stale"}


def test_runtime_bus_closed_mid_run_never_crashes():
    loop, src, sim, _, rbus = drive(400, command_faults=[Fault.close_bus(at=300)])
    assert loop.steps == 400
    assert_commands_safe(loop)
    assert rbus.injected.closed == 1
    s = loop.summary()
    assert s["interventions"] == {"bus": 99}  # every read after the close: fault 'bus', fallback
    assert loop.states[-1] == F and src.tx_errors == 100
    # the vehicle lost its commands and brakes on its own after its timeout
    assert sim.timeout_periods > 0


def test_vehicle_bus_closed_mid_run_goes_stale():
    loop, _, sim, vbus, _ = drive(400, sensor_faults=[Fault.close_bus(at=300)])
    assert loop.steps == 400 and vbus.injected.closed == 1
    assert_commands_safe(loop)
    assert loop.supervisor.interventions == {"stale": 100 - 2}
    assert sim.tx_errors == 100


def test_one_process_cli_over_the_virtual_bus(tmp_path):
    import json

    out = tmp_path / "s.json"
    ch = channel()
    rc = main(["--source", ch, "--can-interface", "virtual", "--with-vehicle-sim", "--controller", "idm",
               "--seconds", "5", "--fast", "--no-rerun", "--json", str(out), "--no-progress"])
    assert rc == 0
    s = json.loads(out.read_text())
    assert s["steps"] == 50 and s["can"]["rx_accepted"] == 50 and s["vehicle_sim"]["steps"] == 50
    assert s["interventions"] == {} and s["pacing"] == "fast"
    # the collision count rests on the sensor frames; the vehicle's own count is beside it
    assert s["collisions_from"] == "sensors" and s["vehicle_sim"]["collisions"] == 0


def test_no_missed_step_over_the_can_path(tmp_path):
    """2,000 steps with the ONNX policy and Rerun on: every frame fresh and accepted, none lost
    (the 24 h soak with memory is the benchmark `cf-bench soak`)."""
    steps = 2000
    events = scenario_events()
    ch = channel()
    sim = VehicleSim(ch, "virtual", events, None)
    src = CanSource(ch, "virtual")
    log = RerunLog(RerunOptions(rrd_path=tmp_path / "run.rrd"))
    loop = Loop(make_controller("ddpg"), log=log)
    try:
        loop.run(src, max_steps=steps, peers=[sim])
    finally:
        src.close()
        sim.close()
        log.close()
    s = loop.summary()
    assert s["steps"] == steps and sim.steps == steps
    assert s["not_fresh_steps"] == 0 and src.counts.accepted == steps and src.counts.frames_lost == 0
    # no input rule fires (the safety envelope acts in the bundled scenarios' slow phases and stops)
    assert not [r for r in s["interventions"] if not r.startswith("envelope_")]
    assert sim.command_counts.accepted == steps - 1 and not s["source_errors"]
    steps_logged, _ = read_series(tmp_path / "run.rrd", "accel/command_mps2")
    assert len(steps_logged) == steps


class Flood:
    """A second thread of this process sending ``rate_hz`` garbage frames per second (in bursts
    every 10 ms) on ``channel``, for the flood tests."""

    def __init__(self, channel: str, rate_hz: float, data: bytes = bytes(8), arbitration_id: int = SENSOR_FRAME_ID):
        self.bus = can.Bus(channel=channel, interface="virtual")
        self.msg = can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
        self.burst = max(1, int(rate_hz / 100))
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        nxt = time.perf_counter()
        while not self._stop.is_set():
            for _ in range(self.burst):
                self.bus.send(self.msg)
            self.sent += self.burst
            nxt += 0.01
            time.sleep(max(0.0, nxt - time.perf_counter()))

    def __enter__(self) -> Flood:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)
        self.bus.shutdown()


def test_a_20k_frames_per_second_flood_from_a_thread_never_silently_slows_the_loop():
    """Real time, 30 periods, a thread flooding 20,000 frames/s with bad-CRC sensor frames: the
    loop keeps 10 Hz (the receive is bounded in time), and whatever the flood does to the input
    is a fault with its reason (a logged fallback), never data older than 0.2 s acted on."""
    ch = channel()
    sim = VehicleSim(ch, "virtual", [SCENARIOS["stop_and_go"]()], 0)
    src = CanSource(ch, "virtual")
    loop = Loop(make_controller("idm"), realtime=True, keep_commands=True)
    seen: list[tuple[float, float | None]] = []  # per period: read time, receive time of the newest fresh frame
    read = src.read

    def read_and_note():
        r = read()
        seen.append((time.monotonic(), src.last_accepted_rx_s))
        return r

    src.read = read_and_note
    try:
        with Flood(ch, 20000) as flood:
            t0 = time.perf_counter()
            loop.run(src, max_steps=30, peers=[sim])
            wall = time.perf_counter() - t0
    finally:
        src.close()
        sim.close()
    s = loop.summary()
    rate_hz = s["steps"] / wall
    reasons = {reason for _, _, reason in loop.transitions}
    what = (rate_hz, flood.sent / wall, s["interventions"], s["overruns"])
    assert flood.sent / wall > 5000, what  # the flood did run (20,000/s unless the machine is loaded)
    assert rate_hz > 8.0 or reasons & {"rx_overload", "stale_age"}, what
    assert set(s["interventions"]) <= {"crc", "rx_overload", "stale_age", "stale", "controller_deadline"}, what
    assert s["steps"] == 30 and all(math.isfinite(c) and -3.0 <= c <= 3.0 for c in loop.commands)
    # every period the controller ran in acted on a frame received less than 0.2 s before
    ages = [now - rx for (now, rx), state in zip(seen, loop.states) if state == A and rx is not None]
    assert max(ages, default=0.0) < 0.2, ages
