"""CanSource on a real python-can virtual bus, with faults injected by interfaces.can.faults.

Every fault kind is injected on the vehicle sim's sending bus; the receiver's counters
must match what the injector did, exactly, and the readings must say what happened.
"""

from __future__ import annotations

import itertools
import math
import time

import can
import numpy as np
import pytest

from interfaces.can.codec import (
    COMMAND_FRAME_ID,
    COMMAND_MESSAGE,
    SENSOR_FRAME_ID,
    SENSOR_MESSAGE,
    RxChecker,
    default_codec,
)
from interfaces.can.faults import Fault, FaultyBus, seconds_to_frames
from interfaces.can.source import BusUnavailableError, CanSource, open_bus
from interfaces.can.vehicle_sim import VehicleSim
from runtime.contracts import Command, ControllerState

NO_AGE = math.inf
"""Fault-count runs go as fast as possible: without the wall-clock age check, a loaded machine's
scheduler cannot add an aged frame to their exact counts (the age check has its own tests)."""
_channels = itertools.count()


def channel() -> str:
    """A fresh virtual channel per test (virtual buses of one name see each other)."""
    return f"test-can-source-{next(_channels)}"


def event(rows: int = 400, speed_mps: float = 15.0) -> np.ndarray:
    """A leader at a steady speed with a slow wave; the follower starts 25 m behind, same speed."""
    t = np.arange(rows) * 0.1
    leader = speed_mps + 2.0 * np.sin(2 * np.pi * t / 20.0)
    follower = np.full(rows, speed_mps)
    rel = leader - follower
    spacing = 25.0 + np.concatenate([[0.0], np.cumsum(0.5 * (rel[1:] + rel[:-1]) * 0.1)])
    return np.column_stack([spacing, follower, rel, leader])


def run(faults: list[Fault], steps: int = 300, seed: int = 0, rows: int = 400):
    """Drive the sim and a CanSource for ``steps`` periods; return (source, faulty bus, readings)."""
    ch = channel()
    faulty = FaultyBus(can.Bus(channel=ch, interface="virtual"), faults, seed=seed)
    readings = []
    with VehicleSim(ch, "virtual", [event(rows)], bus=faulty, max_age_s=NO_AGE) as sim, \
            CanSource(ch, "virtual", max_age_s=NO_AGE) as src:
        for _ in range(steps):
            sim.step()
            r = src.read()
            readings.append(r)
            src.send(Command(0.0 if math.isnan(r.spacing_m) else 0.1 * (r.spacing_m - 25.0)))
    return src, faulty, readings


def counts_of(src: CanSource) -> dict[str, int]:
    c = src.counts.as_dict()
    return {k: c[k] for k in ("accepted", "crc", "dlc", "repeated", "late", "range", "replayed", "impossible_loss",
                              "two_senders", "auth", "frames_lost", "unknown_id")}


def sensor_msg(gap_m: float, speed_mps: float = 10.0, rel_mps: float = 0.0, lead: bool = True, counter: int = 0,
               timestamp: float = 0.0) -> can.Message:
    data = default_codec().encode(SENSOR_MESSAGE, counter, gap_m=gap_m, ego_speed_mps=speed_mps,
                                  rel_speed_mps=rel_mps, lead_valid=lead)
    return can.Message(arbitration_id=SENSOR_FRAME_ID, data=data, is_extended_id=False, timestamp=timestamp)


def test_clean_run_accepts_every_frame():
    src, faulty, readings = run([])
    assert counts_of(src) == faulty.expected_rx_counts() == {
        "accepted": 300, "crc": 0, "dlc": 0, "repeated": 0, "late": 0, "range": 0, "replayed": 0, "impossible_loss": 0,
        "two_senders": 0, "auth": 0, "frames_lost": 0, "unknown_id": 0}
    assert all(r.fresh and r.fault is None for r in readings)
    assert readings[0].spacing_m == pytest.approx(25.0, abs=0.005)
    assert readings[10].leader_speed_mps == pytest.approx(readings[10].follower_speed_mps
                                                          + readings[10].relative_speed_mps)
    assert src.summary()["tx_frames"] == 300


def test_ten_percent_dropped_frames_are_counted_exactly():
    src, faulty, readings = run([Fault.drop(0.10, start=0, frames=290)], seed=3)
    n = faulty.injected
    assert 15 <= n.dropped <= 45  # ~10 % of 290, seeded
    assert src.counts.frames_lost == n.dropped
    assert counts_of(src) == faulty.expected_rx_counts()
    assert sum(not r.fresh for r in readings) == n.dropped
    assert all(r.fault is None for r in readings)  # a missing frame is no fault, only not fresh


def test_one_second_outage_goes_stale_and_recovers():
    outage = seconds_to_frames(1.0)
    src, faulty, readings = run([Fault.outage(start=100, frames=outage)])
    assert outage == 10 and src.counts.frames_lost == 10
    assert [r.fresh for r in readings[99:112]] == [True] + [False] * 10 + [True, True]
    assert readings[105].spacing_m == readings[99].spacing_m  # held values while nothing arrives
    assert src.counts.resyncs == 0
    assert counts_of(src) == faulty.expected_rx_counts()


def test_long_outage_resynchronises_the_counter():
    src, faulty, readings = run([Fault.outage(start=100, frames=40)])
    assert src.counts.resyncs == 1
    assert readings[140].fresh and src.counts.frames_lost == 0  # documented: loss unknown after a resync


@pytest.mark.parametrize("by", [1, 2])
def test_delayed_frames_arrive_late_and_are_rejected(by):
    src, faulty, readings = run([Fault.delay(start=50, by=by), Fault.delay(start=120, by=by)])
    assert faulty.injected.late == 2
    assert (src.counts.late, src.counts.frames_lost) == (2, 0)
    assert counts_of(src) == faulty.expected_rx_counts()
    # the newer frame was used, not the late one: gap values advance monotonically in time
    assert readings[50 + by].fresh


def test_duplicated_frames_are_repeats():
    src, faulty, readings = run([Fault.duplicate(start=60, frames=3)])
    assert (src.counts.repeated, src.counts.accepted) == (3, 300)
    assert all(r.fresh and r.fault is None for r in readings)  # the original arrived in the same period
    assert counts_of(src) == faulty.expected_rx_counts()


def test_corrupt_crc_is_a_fault_for_that_period():
    src, faulty, readings = run([Fault.corrupt_crc(start=70), Fault.corrupt_crc(start=200, frames=2)])
    assert (src.counts.crc, src.counts.frames_lost) == (3, 0)
    assert [(r.fresh, r.fault) for r in readings[69:72]] == [(True, None), (False, "crc"), (True, None)]
    assert [r.fault for r in readings[200:203]] == ["crc", "crc", None]
    assert counts_of(src) == faulty.expected_rx_counts()


def test_frozen_counter_is_rejected_for_the_whole_freeze():
    src, faulty, readings = run([Fault.freeze_counter(start=80, frames=6)])
    assert (src.counts.repeated, src.counts.frames_lost, src.counts.accepted) == (6, 0, 294)
    assert [r.fault for r in readings[80:86]] == ["counter"] * 6 and readings[86].fresh
    assert counts_of(src) == faulty.expected_rx_counts()


def test_nan_payload_is_rejected_as_out_of_range():
    src, faulty, readings = run([Fault.nan_payload(start=90, frames=2)])
    assert (src.counts.range, src.counts.frames_lost) == (2, 0)
    assert [r.fault for r in readings[90:93]] == ["range", "range", None]
    assert all(math.isfinite(r.spacing_m) for r in readings)  # no NaN ever reaches the reading
    assert counts_of(src) == faulty.expected_rx_counts()


@pytest.mark.parametrize("dlc", [None, 0, 4])
def test_wrong_dlc(dlc):
    src, faulty, readings = run([Fault.wrong_dlc(start=95, dlc=dlc)])
    assert (src.counts.dlc, src.counts.frames_lost) == (1, 0) and readings[95].fault == "dlc"
    assert counts_of(src) == faulty.expected_rx_counts()


def test_unknown_ids_are_ignored_and_counted():
    src, faulty, readings = run([Fault.unknown_id(start=10, frames=5), Fault.unknown_id(start=30, arbitration_id=0x1)])
    assert (src.counts.unknown_id, src.counts.accepted) == (6, 300)
    assert all(r.fresh and r.fault is None for r in readings)
    assert counts_of(src) == faulty.expected_rx_counts()


def test_all_faults_in_one_run_match_the_injected_counts():
    faults = [Fault.drop(0.10, start=0, frames=40), Fault.outage(start=50, frames=10), Fault.delay(start=70),
              Fault.duplicate(start=80), Fault.corrupt_crc(start=90), Fault.freeze_counter(start=100, frames=4),
              Fault.nan_payload(start=110), Fault.wrong_dlc(start=120), Fault.unknown_id(start=130),
              Fault.replay(start=135, age=16), Fault.counter_jump(start=138, by=6), Fault.piggyback(start=132),
              Fault.drop(0.10, start=140, frames=100)]
    src, faulty, _ = run(faults, steps=260, seed=11)
    expected = faulty.expected_rx_counts()
    assert counts_of(src) == expected
    assert expected["frames_lost"] > 10 and all(expected[k] >= 1 for k in expected if k != "auth")  # no key here


def test_a_replayed_frame_on_the_bus_is_a_fault():
    """A replay attack: a captured valid frame sent again, its counter the one expected next."""
    src, faulty, readings = run([Fault.replay(start=100, age=16), Fault.replay(start=200, age=32),
                                 Fault.replay(start=250, age=13)])
    assert faulty.injected.replayed == 3 and (src.counts.replayed, src.counts.impossible_loss) == (2, 1)
    assert [(r.fresh, r.fault) for r in readings[99:102]] == [(True, None), (False, "replayed"), (True, None)]
    assert readings[200].fault == "replayed"
    assert readings[250].fault == "impossible_loss"  # a copy from 13 frames back: its counter 4 ahead
    assert counts_of(src) == faulty.expected_rx_counts()


def test_an_impossible_counter_jump_is_a_fault_and_no_loss():
    src, faulty, readings = run([Fault.counter_jump(start=120, by=6), Fault.counter_jump(start=150, by=12)])
    assert src.counts.impossible_loss == 2 and src.counts.frames_lost == 0  # before: 16 "lost" per jump
    assert [(r.fresh, r.fault) for r in readings[119:122]] == [(True, None), (False, "impossible_loss"),
                                                              (True, None)]
    assert counts_of(src) == faulty.expected_rx_counts()


class PeriodClock:
    """The receiver's clocks (monotonic, and wall for the bus stamps) plus one period per read
    (``advance``): reads as a 10 Hz loop would make them, at once."""

    def __init__(self, period_s: float = 0.1) -> None:
        self.period_s = period_s
        self.offset_s = 0.0

    def advance(self) -> None:
        self.offset_s += self.period_s

    def __call__(self) -> float:
        return time.monotonic() + self.offset_s

    def wall(self) -> float:
        return time.time() + self.offset_s


def garbage(n: int) -> list[can.Message]:
    """Frames with the sensor id and a wrong CRC: each must be checked."""
    return [can.Message(arbitration_id=SENSOR_FRAME_ID, data=bytes(8), is_extended_id=False) for _ in range(n)]


def test_a_frame_that_waited_in_a_queue_is_not_fresh():
    ch = channel()
    with can.Bus(channel=ch, interface="virtual", preserve_timestamps=True) as sender, \
            CanSource(ch, "virtual") as src:
        sender.send(sensor_msg(30.0, counter=0, timestamp=time.time()))
        assert src.read().fresh
        sender.send(sensor_msg(31.0, counter=1, timestamp=time.time() - 0.25))  # received 0.25 s ago
        r = src.read()
        assert not r.fresh and r.fault == "stale_age" and r.spacing_m == 30.0 and src.counts.aged == 1
        sender.send(sensor_msg(32.0, counter=2, timestamp=time.time()))
        r = src.read()
        assert r.fresh and r.spacing_m == 32.0 and src.counts.frames_lost == 0


def test_a_counter_jump_is_a_loss_up_to_one_frame_per_period_and_an_intrusion_beyond():
    """On the bus, one frame per read: after ``n`` reads without a frame, the next frame may
    claim ``n + 1`` frames lost (each period's frame, and the one of the period it arrives in);
    one more is a frame no single sender at one frame per period can have sent."""
    for silent_reads, jump, fault in ((3, 5, None), (3, 6, "impossible_loss")):
        ch = channel()
        with can.Bus(channel=ch, interface="virtual") as sender, CanSource(ch, "virtual") as src:
            sender.send(sensor_msg(30.0, counter=0))
            assert src.read().fresh
            for _ in range(silent_reads):
                assert not src.read().fresh
            sender.send(sensor_msg(31.0, counter=jump))
            r = src.read()
            assert (r.fresh, r.fault) == (fault is None, fault), jump
            assert src.counts.frames_lost == (jump - 1 if fault is None else 0)


def test_a_flood_above_the_drain_limit_never_yields_old_data_as_fresh():
    """5,000 garbage frames, then one valid frame: the drain limit (1,000 frames per read, and
    the one that shows more are waiting) holds it back for four periods; when it comes out it
    is 0.4 s old."""
    ch, clk = channel(), PeriodClock()
    with can.Bus(channel=ch, interface="virtual") as attacker, \
            CanSource(ch, "virtual", max_frames=1000, rx_budget_s=10.0, clock=clk, wall_clock=clk.wall) as src:
        for msg in garbage(5000):
            attacker.send(msg)
        attacker.send(sensor_msg(30.0))
        readings = []
        for _ in range(7):
            readings.append(src.read())
            clk.advance()
    faults = [r.fault for r in readings]
    assert faults[:5] == ["rx_overload"] * 4 + ["stale_age"] and faults[5:] == [None, None]
    assert not any(r.fresh for r in readings) and math.isnan(readings[-1].spacing_m)  # never taken
    # what a read did not reach in time was old by the next: skipped without its CRC checked
    assert src.overloaded_periods == 4 and src.counts.crc + src.counts.aged == 5001


def test_the_receive_is_bounded_in_time_not_only_in_frames():
    """A bus whose every frame costs 1 ms (here: a timer that says so): 10 ms of budget is 10 frames."""
    ticks = itertools.count()
    ch = channel()
    with can.Bus(channel=ch, interface="virtual") as attacker, \
            CanSource(ch, "virtual", rx_budget_s=0.010, timer=lambda: next(ticks) * 1e-3) as src:
        for msg in garbage(2000):
            attacker.send(msg)
        r = src.read()
        assert r.fault == "rx_overload" and not r.fresh
        # each frame checked was refused (aged, when sending the flood took more than a period)
        assert src.counts.frames <= 12 and src.counts.crc + src.counts.aged == src.counts.frames


def test_sim_bus_closed_mid_run():
    src, faulty, readings = run([Fault.close_bus(at=150)], steps=200)
    assert faulty.injected.closed == 1 and faulty.injected.offered == 150
    assert all(r.fresh for r in readings[:150]) and not any(r.fresh for r in readings[150:])
    assert src.checker.periods_without_valid == 50 and src.counts.accepted == 150
    assert all(r.fault is None for r in readings)  # the receiver's bus is fine: it just hears nothing


def test_receiver_bus_closed_mid_run_never_raises():
    ch = channel()
    own = FaultyBus(can.Bus(channel=ch, interface="virtual"), [Fault.close_bus(at=40)], target_id=COMMAND_FRAME_ID)
    with VehicleSim(ch, "virtual", [event()], bus=FaultyBus(can.Bus(channel=ch, interface="virtual"))) as sim, \
            CanSource(ch, bus=own) as src:
        faults = []
        for _ in range(60):
            sim.step()
            r = src.read()
            faults.append(r.fault)
            src.send(Command(0.0))
    assert faults[:41] == [None] * 41 and faults[41:] == ["bus"] * 19
    assert (src.frames_sent, src.tx_errors, src.rx_errors) == (40, 20, 19)
    assert own.inner._is_shutdown and own._is_shutdown


def test_commands_on_the_bus_carry_counter_and_crc():
    ch = channel()
    with can.Bus(channel=ch, interface="virtual") as listener, CanSource(ch, "virtual") as src:
        chk = RxChecker(COMMAND_FRAME_ID)
        sent = [(-3.0, ControllerState.ACTIVE), (0.1234, ControllerState.FALLBACK), (2.5, ControllerState.OVERRIDE)]
        for k in range(20):
            accel, state = sent[k % 3]
            src.send(Command(accel, state))
            msg = listener.recv(timeout=1.0)
            assert msg.arbitration_id == COMMAND_FRAME_ID and not msg.is_extended_id
            res = chk.check(msg.arbitration_id, msg.data)
            chk.end_period()
            assert res.ok and res.frame.counter == k % 16 and res.frame.controller_state == state
            assert res.frame.accel_cmd_mps2 == pytest.approx(accel, abs=5e-4)
        src.send(Command(math.nan))  # never sent as a number: SNA, rejected by the vehicle
        assert chk.check(COMMAND_FRAME_ID, listener.recv(timeout=1.0).data).status == "range"
    assert chk.counts.accepted == 20


def test_frames_of_other_nodes_and_other_messages_are_ignored():
    ch = channel()
    with can.Bus(channel=ch, interface="virtual") as other, CanSource(ch, "virtual") as src:
        other.send(can.Message(arbitration_id=COMMAND_FRAME_ID, is_extended_id=False,
                               data=default_codec().encode(COMMAND_MESSAGE, accel_cmd_mps2=1.0, controller_state=0)))
        other.send(can.Message(arbitration_id=0x18FF0000, data=bytes(8), is_extended_id=True))
        other.send(sensor_msg(30, 10, 1))
        r = src.read()
        assert r.fresh and r.spacing_m == pytest.approx(30.0) and r.fault is None
        assert (src.counts.ignored, src.counts.unknown_id, src.counts.accepted) == (1, 1, 1)


def test_bounded_wait_for_the_first_frame():
    ch = channel()
    with can.Bus(channel=ch, interface="virtual") as other, CanSource(ch, "virtual", rx_wait_s=0.05) as src:
        r = src.read()  # nothing comes: waits at most rx_wait_s
        assert not r.fresh and math.isnan(r.spacing_m) and not r.lead_valid and r.fault is None
        other.send(sensor_msg(5, 1, 0, lead=False))
        r = src.read()
        assert r.fresh and not r.lead_valid


def test_with_block_shuts_the_bus_down_and_close_is_idempotent():
    ch = channel()
    with CanSource(ch, "virtual") as src:
        bus = src.bus
        assert ch in can.interfaces.virtual.channels
    assert bus._is_shutdown and ch not in can.interfaces.virtual.channels
    src.close()
    given = can.Bus(channel=ch, interface="virtual")
    with CanSource(bus=given, own_bus=False):
        pass
    assert not given._is_shutdown
    given.shutdown()


def test_missing_socketcan_channel_says_how_to_create_it():
    with pytest.raises(BusUnavailableError) as e:
        CanSource("cfnone0", "socketcan")
    msg = str(e.value)
    assert "'cfnone0'" in msg and "sudo ip link add dev cfnone0 type vcan && sudo ip link set up cfnone0" in msg
    assert "--can-interface virtual" in msg
    with pytest.raises(BusUnavailableError, match="check --can-interface"):
        open_bus("x", "no-such-interface")


def test_drop_hits_do_not_depend_on_other_faults():
    def lost_periods(faults):
        _, faulty, readings = run(faults, steps=120, seed=5)
        return faulty.injected.dropped, [k for k, r in enumerate(readings) if not r.fresh]

    drop = Fault.drop(0.2, start=0, frames=100)
    alone = lost_periods([drop])
    assert alone[0] > 5
    # the unknown-id frames (on the frames the drop spares) draw their payloads elsewhere
    assert lost_periods([drop, Fault.unknown_id(start=0, frames=100)]) == alone


def test_fault_specs_are_validated():
    with pytest.raises(ValueError, match="unknown fault kind"):
        Fault("meteor")
    with pytest.raises(ValueError):
        Fault.drop(1.5)
    with pytest.raises(ValueError):
        Fault.outage(start=-1, frames=3)
    with pytest.raises(ValueError):
        Fault.wrong_dlc(start=0, dlc=9)
    with can.Bus(channel=channel(), interface="virtual") as bus, pytest.raises(ValueError, match="not in"):
        FaultyBus(bus, target_id=0x7FF)


def test_forged_frames_beside_the_real_sender_are_a_fault_in_every_period_they_come():
    """The piggyback attack: after each real frame a copy with the counter one ahead and a 200 m
    gap. Every attacked period is the fault two_senders (the supervisor falls back at once);
    no reading ever carries the forged gap; the sender's own frames are never counted lost."""
    src, faulty, readings = run([Fault.piggyback(start=100, frames=50)])
    assert faulty.injected.piggybacked == 50 and src.counts.two_senders == 50
    assert [(r.fresh, r.fault) for r in readings[100:150]] == [(False, "two_senders")] * 50
    assert readings[99].fresh and readings[150].fresh
    assert all(r.spacing_m < 200.0 for r in readings)
    assert counts_of(src) == faulty.expected_rx_counts()


def test_bus_stamps_only_age_a_frame_and_one_from_the_future_is_a_fault():
    """A sender that picks its own stamps (python-can's virtual bus with preserve_timestamps):
    +1000 s is the fault future_stamp, 5 s old is aged, and the receiver's own clock decides
    the rest."""
    ch = channel()
    with can.Bus(channel=ch, interface="virtual", preserve_timestamps=True) as sender, CanSource(ch, "virtual") as src:
        sender.send(sensor_msg(30.0, counter=0, timestamp=time.time()))
        assert src.read().fresh
        sender.send(sensor_msg(31.0, counter=1, timestamp=time.time() + 1000.0))
        r = src.read()
        assert (r.fresh, r.fault, src.counts.future_stamp) == (False, "future_stamp", 1)
        sender.send(sensor_msg(32.0, counter=2, timestamp=time.time() - 5.0))
        r = src.read()
        assert (r.fresh, r.fault, src.counts.aged) == (False, "stale_age", 1)
        sender.send(sensor_msg(33.0, counter=3, timestamp=time.time()))
        r = src.read()
        assert r.fresh and r.spacing_m == 33.0


def test_the_period_grid_is_on_the_receivers_monotonic_clock():
    """The wall clock only ages bus stamps: a wall clock an hour off makes every stamp look
    an hour old (aged) or an hour ahead (future), never fresh by accident."""
    ch = channel()
    with can.Bus(channel=ch, interface="virtual") as sender, \
            CanSource(ch, "virtual", wall_clock=lambda: time.time() - 3600.0) as behind, \
            CanSource(ch, "virtual", wall_clock=lambda: time.time() + 3600.0) as ahead:
        sender.send(sensor_msg(30.0))
        assert behind.read().fault == "future_stamp" and ahead.read().fault == "stale_age"


def test_waiting_for_the_vehicle_starts_the_run_with_its_first_frame():
    """--wait-for-vehicle: the source waits for the first valid sensor frame before the first period, and the
    first read returns it fresh (a run against a vehicle that is already sending starts with data); nothing
    in the time given is an error of the plugin, before any period."""
    import argparse
    import threading

    from interfaces.can.source import PLUGIN
    from runtime.contracts import RunContext, SourceOpenError

    ch = channel()
    with can.Bus(channel=ch, interface="virtual") as sender, CanSource(ch, "virtual") as src:
        timer = threading.Timer(0.3, lambda: sender.send(sensor_msg(31.5, counter=0)))
        timer.start()
        assert src.wait_for_first_frame(2.0)
        r = src.read()
        assert r.fresh and r.spacing_m == 31.5
        assert not src.read().fresh  # taken once
        assert not src.wait_for_first_frame(0.2)  # nothing more on the bus
    args = argparse.Namespace(can_interface="virtual", can_key=None, with_vehicle_sim=False, wait_for_vehicle=0.3)
    with pytest.raises(SourceOpenError, match="--wait-for-vehicle 0.3: no valid sensor frame"):
        next(PLUGIN.runs(channel(), args, RunContext(dt_s=0.1, events=lambda: [])))
    args.wait_for_vehicle = -1.0
    with pytest.raises(SourceOpenError, match="must be a number of seconds >= 0"):
        next(PLUGIN.runs(channel(), args, RunContext(dt_s=0.1, events=lambda: [])))
