"""The DBC, the CRC-8, the codec and the receiver's checks (no bus needed here)."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces.can import codec as cc
from runtime.contracts import ControllerState

codec = cc.default_codec()


def encode_sensor(gap_m, speed_mps, rel_mps, lead=True, counter=0) -> bytes:
    return codec.encode(cc.SENSOR_MESSAGE, counter, gap_m=gap_m, ego_speed_mps=speed_mps, rel_speed_mps=rel_mps,
                        lead_valid=lead)


def encode_command(accel_mps2, state=ControllerState.ACTIVE, counter=0) -> bytes:
    return codec.encode(cc.COMMAND_MESSAGE, counter, accel_cmd_mps2=accel_mps2, controller_state=int(state))


def decode_sensor(data):
    return codec.decode(cc.SENSOR_FRAME_ID, data)


def decode_command(data):
    return codec.decode(cc.COMMAND_FRAME_ID, data)


# --- DBC ---------------------------------------------------------------------------------
def test_dbc_describes_both_frames_with_counter_and_crc():
    db = cantools.database.load_file(str(cc.DBC_PATH))
    sensor = db.get_message_by_name(cc.SENSOR_MESSAGE)
    command = db.get_message_by_name(cc.COMMAND_MESSAGE)
    assert (sensor.frame_id, sensor.length) == (cc.SENSOR_FRAME_ID, 8)
    assert (command.frame_id, command.length) == (cc.COMMAND_FRAME_ID, 4)
    assert [s.name for s in sensor.signals] == ["GAP_M", "EGO_SPEED_MPS", "REL_SPEED_MPS", "LEAD_VALID", "COUNTER",
                                                "CRC"]
    assert [s.name for s in command.signals] == ["ACCEL_CMD_MPS2", "CONTROLLER_STATE", "COUNTER", "CRC"]
    accel = command.get_signal_by_name("ACCEL_CMD_MPS2")
    # the emergency envelope's braking (-8 m/s^2) fits, at 0.001 m/s^2 in 16 bits
    assert accel.minimum <= -8.0 and accel.maximum >= 3.0 and accel.scale <= 0.001
    assert accel.unit == "m/s^2"
    ranges = {s.name: (s.minimum, s.maximum) for s in sensor.signals}
    assert ranges["GAP_M"] == (0, 250) and ranges["EGO_SPEED_MPS"] == (0, 70) and ranges["REL_SPEED_MPS"] == (-50, 50)
    # the raw range of each physical signal must reach past its valid range, so SNA is out of range
    for fid, name in [(cc.SENSOR_FRAME_ID, "GAP_M"), (cc.SENSOR_FRAME_ID, "EGO_SPEED_MPS"),
                      (cc.SENSOR_FRAME_ID, "REL_SPEED_MPS"), (cc.COMMAND_FRAME_ID, "ACCEL_CMD_MPS2")]:
        spec = codec.spec(fid, name)
        assert not spec.raw_min <= spec.sna <= spec.raw_max
    choices = command.get_signal_by_name("CONTROLLER_STATE").choices
    assert {int(k): str(v) for k, v in choices.items()} == {s.value: s.name for s in ControllerState}


# --- CRC-8 -------------------------------------------------------------------------------
def test_crc8h2f_check_value():
    assert cc.crc8_h2f(b"123456789") == cc.CRC8H2F_CHECK == 0xDF


@pytest.mark.parametrize(("data", "crc"), [
    # AUTOSAR SWS CRC Library, CRC8H2F examples
    ("00000000", 0x12), ("F20183", 0xC2), ("0FAA0055", 0xC6), ("00FF5511", 0x77),
    ("332255AABBCCDDEEFF", 0x11), ("926B55", 0x33), ("FFFFFFFF", 0x6C),
])
def test_crc8h2f_autosar_vectors(data, crc):
    assert cc.crc8_h2f(bytes.fromhex(data)) == crc


def test_frame_crc_covers_the_id_and_every_bit():
    data = encode_sensor(31.5, 20.0, -1.0, True, 5)
    assert data[-1] == cc.frame_crc(cc.SENSOR_FRAME_ID, data[:-1]) != cc.frame_crc(cc.COMMAND_FRAME_ID, data[:-1])
    for bit in range(8 * len(data)):  # CRC-8 catches every single-bit error
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(cc.FrameError) as e:
            decode_sensor(bad)
        assert e.value.reason == cc.CRC


# --- round trips -------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(gap=st.floats(0, 250), speed=st.floats(0, 70), rel=st.floats(-50, 50), lead=st.booleans(),
       counter=st.integers(0, 1000))
def test_sensor_round_trip_within_resolution(gap, speed, rel, lead, counter):
    f = decode_sensor(encode_sensor(gap, speed, rel, lead, counter))
    half = 0.005 + 1e-9
    assert abs(f.gap_m - gap) <= half and abs(f.ego_speed_mps - speed) <= half
    assert abs(f.rel_speed_mps - rel) <= half
    assert f.lead_valid == lead and f.counter == counter % 16


@settings(max_examples=300, deadline=None)
@given(accel=st.floats(-10.0, 10.0), state=st.sampled_from(list(ControllerState)), counter=st.integers(0, 15))
def test_command_round_trip_within_resolution(accel, state, counter):
    f = decode_command(encode_command(accel, state, counter))
    assert abs(f.accel_cmd_mps2 - accel) <= 0.0005 + 1e-12
    assert ControllerState(f.controller_state) is state and f.counter == counter


def test_command_carries_the_emergency_range():
    """The envelope brakes down to -8 m/s^2; the command signal carries it, bit-exact
    at its resolution, and saturates only beyond its valid range."""
    for accel in (-8.0, -7.999, -9.5, -10.0, 9.25):
        assert decode_command(encode_command(accel)).accel_cmd_mps2 == pytest.approx(accel, abs=1e-9)
    assert decode_command(encode_command(-12.0)).accel_cmd_mps2 == -10.0
    assert decode_command(encode_command(15.0)).accel_cmd_mps2 == 10.0
    spec = codec.spec(cc.COMMAND_MESSAGE, "ACCEL_CMD_MPS2")
    assert (spec.raw_min, spec.raw_max, spec.sna) == (-10000, 10000, -32768)  # 16 bits, SNA outside


def test_encoder_saturates_finite_values_and_marks_non_finite_not_available():
    f = decode_sensor(encode_sensor(300.0, -1.0, 80.0))
    assert (f.gap_m, f.ego_speed_mps, f.rel_speed_mps) == (250.0, 0.0, 50.0)
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(cc.FrameError) as e:
            decode_sensor(encode_sensor(10.0, bad, 0.0))
        assert e.value.reason == cc.RANGE and "EGO_SPEED_MPS" in str(e.value)
        with pytest.raises(cc.FrameError) as e:
            decode_command(encode_command(bad))
        assert e.value.reason == cc.RANGE


def test_decoder_rejects_out_of_range_raw_values_wrong_length_and_bad_state():
    raw_gap = codec.encode_raw(cc.SENSOR_FRAME_ID, {"GAP_M": 25001, "EGO_SPEED_MPS": 0, "REL_SPEED_MPS": 0,
                                                    "LEAD_VALID": 1, "COUNTER": 0})
    with pytest.raises(cc.FrameError, match="GAP_M") as e:
        decode_sensor(raw_gap)
    assert e.value.reason == cc.RANGE
    state4 = codec.encode_raw(cc.COMMAND_FRAME_ID, {"ACCEL_CMD_MPS2": 0, "CONTROLLER_STATE": 4, "COUNTER": 0})
    with pytest.raises(cc.FrameError, match="CONTROLLER_STATE"):
        decode_command(state4)
    good = encode_sensor(10, 10, 0)
    for data in (good[:7], good + b"\0", b""):
        with pytest.raises(cc.FrameError) as e:
            decode_sensor(data)
        assert e.value.reason == cc.DLC


# --- the DBC is the one description ----------------------------------------------------------
def test_frame_types_and_ids_come_from_the_dbc():
    db = cantools.database.load_file(str(cc.DBC_PATH))
    for message, frame_type in ((cc.SENSOR_MESSAGE, cc.SensorFrame), (cc.COMMAND_MESSAGE, cc.CommandFrame)):
        msg = db.get_message_by_name(message)
        payload = [s.name.lower() for s in msg.signals if s.name not in (cc.COUNTER_SIGNAL, cc.CRC_SIGNAL)]
        assert [f.name for f in dataclasses.fields(frame_type)] == payload + ["counter"]
        assert codec.frame_id(message) == msg.frame_id
    assert (cc.SENSOR_FRAME_ID, cc.COMMAND_FRAME_ID, cc.COUNTER_MODULO) == (0x200, 0x180, 16)


def test_a_changed_dbc_changes_the_codec(tmp_path):
    """Nothing repeats the DBC: a copy with another id, range and signal name is read as such."""
    text = cc.DBC_PATH.read_text()
    text = text.replace("BO_ 512 CF_SENSOR", "BO_ 513 CF_SENSOR").replace(" 512 ", " 513 ")
    text = text.replace("[0|250]", "[0|200]").replace("GAP_M", "RANGE_M")
    other = cc.CanCodec(tmp_path / "other.dbc") if (tmp_path / "other.dbc").write_text(text) else None
    spec = other.message(cc.SENSOR_MESSAGE)
    assert spec.frame_id == 513 and spec.by_name["RANGE_M"].maximum == 200
    frame = other.decode(513, other.encode(cc.SENSOR_MESSAGE, 1, range_m=300.0, ego_speed_mps=1.0,
                                           rel_speed_mps=0.0, lead_valid=True))
    assert frame.range_m == 200.0 and frame.lead_valid is True


def test_docs_table_is_the_dbc():
    doc = (Path(__file__).resolve().parents[3] / "docs" / "can.md").read_text()
    assert codec.markdown_table() in doc, "docs/can.md: paste `python -m interfaces.can.codec`"


# --- receiver checks (frames fed directly; the bus tests are in test_can_source.py) ---------
def sensor(counter: int, gap: float = 20.0) -> bytes:
    return encode_sensor(gap, 15.0, 0.5, True, counter)


def feed(chk: cc.RxChecker, *frames: bytes, fid: int = cc.SENSOR_FRAME_ID, deadline_s=None,
         rx_time_s=None) -> list[cc.RxResult]:
    """One period: these frames, then end_period."""
    chk.begin_period(deadline_s)
    out = [chk.check(fid, f, rx_time_s=rx_time_s) for f in frames]
    chk.end_period()
    return out


def test_checker_accepts_a_clean_stream():
    chk = cc.RxChecker()
    for k in range(40):
        (r,) = feed(chk, sensor(k, gap=20 + k))
        assert r.ok and r.frame.gap_m == pytest.approx(20 + k) and chk.periods_without_valid == 0
    c = chk.counts
    assert (c.accepted, c.frames_lost, c.rejected, c.periods) == (40, 0, 0, 40)


def test_before_any_frame_is_accepted_no_period_counts_as_without_one():
    chk = cc.RxChecker()
    assert chk.periods_without_valid is None
    feed(chk)
    feed(chk, sensor(0)[:-1])  # a short frame: rejected, nothing accepted yet
    assert chk.periods_without_valid is None and chk.counts.periods == 2
    feed(chk, sensor(0))
    feed(chk)
    assert chk.periods_without_valid == 1


def _corrupt(data: bytes) -> bytes:
    return data[:-1] + bytes([data[-1] ^ 0xFF])


@pytest.mark.parametrize("refusal", ["future", "aged", "crc"])
def test_a_frame_refused_on_arrival_was_sent_and_is_no_loss(refusal):
    # refused for its stamp, its age or its CRC: the sender did send it, so a later counter jump over it
    # counts only the frames that never came
    chk = cc.RxChecker(period_s=0.25)

    def one(counter, stamp_age_s=None, rx_time_s=None, data=None):
        chk.begin_period(10.5)
        r = chk.check(cc.SENSOR_FRAME_ID, data or sensor(counter), stamp_age_s=stamp_age_s, rx_time_s=rx_time_s)
        chk.end_period()
        return r

    assert one(0).ok
    r = {"future": lambda: one(1, stamp_age_s=-(cc.FUTURE_TOLERANCE_S + 0.01)),
         "aged": lambda: one(1, rx_time_s=10.0),
         "crc": lambda: one(1, data=_corrupt(sensor(1)))}[refusal]()
    assert r.status == {"future": cc.FUTURE, "aged": cc.AGED, "crc": cc.CRC}[refusal]
    feed(chk)  # counter 2 never arrives
    r = one(3)
    assert r.ok and r.lost == 1 and chk.counts.frames_lost == 1 and chk.counts.rejected == 1


def test_a_frame_ahead_in_the_same_period_is_a_second_sender_up_to_the_largest_jump_and_was_sent():
    chk = cc.RxChecker()
    r = feed(chk, sensor(0), sensor(cc.MAX_COUNTER_JUMP))
    assert r[0].ok and r[1].status == cc.TWO_SENDERS and r[1].lost == 0
    chk = cc.RxChecker()
    assert [x.status for x in feed(chk, sensor(0), sensor(1))] == [cc.OK, cc.TWO_SENDERS]
    feed(chk)  # counter 2 never arrives
    r = feed(chk, sensor(3))[0]
    assert r.ok and r.lost == 1 and chk.counts.frames_lost == 1  # counter 1 was sent (by whoever sent it)


def test_each_frame_refused_as_a_second_senders_allows_one_more_lost_frame():
    # a sender catching up after a stall did send the frame ahead: one more frame of allowance, not two
    for jump, status in ((3, cc.OK), (4, cc.IMPOSSIBLE_LOSS)):
        chk = cc.RxChecker()
        feed(chk, sensor(0), sensor(1))
        assert feed(chk, sensor(jump))[0].status == status, jump


def test_a_jump_after_exactly_the_largest_outage_is_still_counted_not_resynchronised():
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    for _ in range(cc.MAX_COUNTER_JUMP - 1):
        feed(chk)
    r = feed(chk, sensor(cc.MAX_COUNTER_JUMP))[0]
    assert r.ok and r.lost == cc.MAX_COUNTER_JUMP - 1 and chk.counts.resyncs == 0
    # one more period: the loss is unknown, the counter resynchronised, and no loss is reported
    chk = cc.RxChecker()
    assert feed(chk, sensor(0))[0].lost == 0  # the first frame: nothing known missing
    for _ in range(cc.MAX_COUNTER_JUMP):
        feed(chk)
    r = feed(chk, sensor(cc.MAX_COUNTER_JUMP + 1))[0]
    assert r.ok and r.lost == 0 and chk.counts.resyncs == 1 and chk.counts.frames_lost == 0


def test_refusals_by_counter_report_no_loss_and_an_impossible_jump_counts_as_sent():
    chk = cc.RxChecker()
    r = feed(chk, sensor(0), sensor(0, gap=30.0))
    assert r[1].status == cc.REPLAYED and r[1].lost == 0
    r = feed(chk, sensor(0))[0]
    assert r.status == cc.REPEATED and r.lost == 0
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    r = feed(chk, sensor(5))[0]
    assert r.status == cc.IMPOSSIBLE_LOSS and r.lost == 0
    r = feed(chk, sensor(3))[0]  # the refused frame was one the sender sent: of 1 and 2, one counts lost
    assert r.ok and r.lost == 1


def test_a_counter_seen_again_behind_this_periods_frame_is_a_second_sender_and_a_late_one_no_loss():
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    r = feed(chk, sensor(1), sensor(0))
    assert r[0].ok and r[1].status == cc.TWO_SENDERS and r[1].lost == 0 and chk.counts.two_senders == 1
    r = feed(chk, sensor(0))[0]  # the next period: only late
    assert r.status == cc.LATE and r.lost == 0 and chk.counts.late == 1 and chk.counts.two_senders == 1


def test_a_counter_taken_at_a_resynchronisation_is_no_longer_missing():
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    feed(chk)
    feed(chk)
    assert feed(chk, sensor(3))[0].lost == 2  # 1 and 2 missing
    for _ in range(cc.MAX_COUNTER_JUMP + 1):
        feed(chk)
    assert feed(chk, sensor(2))[0].ok and chk.counts.resyncs == 1  # resynchronised on 2
    assert feed(chk, sensor(3))[0].ok
    r = feed(chk, sensor(2))[0]  # 2 again: late, not a missing frame that turned up
    assert r.status == cc.LATE and chk.counts.frames_lost == 2


def test_the_stamp_and_age_limits_are_inclusive():
    chk = cc.RxChecker(period_s=0.25)
    assert feed(chk, sensor(0), deadline_s=10.5, rx_time_s=10.25)[0].ok  # exactly one period old
    assert feed(chk, sensor(1), deadline_s=10.75, rx_time_s=10.4375)[0].status == cc.AGED
    chk.begin_period(None)
    assert chk.check(cc.SENSOR_FRAME_ID, sensor(2), stamp_age_s=-cc.FUTURE_TOLERANCE_S).ok  # exactly the tolerance
    chk.end_period()


def test_checker_counts_repeated_jumps_late_and_corrupt_frames_exactly():
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    assert feed(chk, sensor(1), sensor(1))[1].status == cc.REPEATED  # duplicate
    feed(chk)
    feed(chk)
    (r,) = feed(chk, sensor(4))  # 2 and 3 never arrived
    assert r.ok and r.lost == 2
    bad = bytearray(sensor(5))
    bad[-1] ^= 1
    assert feed(chk, bytes(bad))[0].status == cc.CRC
    (r,) = feed(chk, sensor(6))  # 5 arrived corrupt: counted as crc, not as lost
    assert r.ok and r.lost == 0
    feed(chk)
    r8, r7 = feed(chk, sensor(8), sensor(7))  # 7 overtaken by 8
    assert r8.lost == 1 and r7.status == cc.LATE and r7.fault == "counter"
    assert feed(chk, sensor(9)[:5])[0].status == cc.DLC
    assert feed(chk, encode_sensor(math.nan, 1, 1, True, 10))[0].status == cc.RANGE
    assert feed(chk, sensor(11))[0].ok
    c = chk.counts
    assert (c.repeated, c.frames_lost, c.counter_jumps, c.crc, c.late, c.dlc, c.range) == (1, 2, 2, 1, 1, 1, 1)
    assert c.accepted == 6  # 0, 1, 4, 6, 8, 11


def test_checker_frozen_counter_is_rejected_until_the_counter_moves():
    chk = cc.RxChecker()
    feed(chk, sensor(3))
    for k in range(30):  # longer than MAX_COUNTER_JUMP periods: a frozen counter never resyncs
        assert feed(chk, sensor(3, gap=21 + k))[0].status == cc.REPEATED
    assert chk.periods_without_valid == 30 and feed(chk, sensor(4))[0].ok
    assert (chk.counts.repeated, chk.counts.frames_lost, chk.counts.resyncs) == (30, 0, 0)


def test_checker_outages_count_losses_then_resynchronise():
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    for k in range(10):  # a 1 s outage
        feed(chk)
        assert chk.periods_without_valid == k + 1
    (r,) = feed(chk, sensor(11))
    assert r.ok and r.lost == 10 and chk.periods_without_valid == 0 and chk.counts.frames_lost == 10
    for _ in range(30):  # a 3 s outage: the counter wrapped, resync without inferring a loss
        feed(chk)
    (r,) = feed(chk, sensor(5))
    assert r.ok and chk.counts.resyncs == 1 and chk.counts.frames_lost == 10


def test_checker_ignores_other_and_unknown_ids():
    chk = cc.RxChecker()
    assert chk.check(0x7FF, bytes(8)).status == cc.UNKNOWN_ID
    assert chk.check(cc.SENSOR_FRAME_ID, sensor(0), is_extended_id=True).status == cc.UNKNOWN_ID
    assert chk.check(cc.COMMAND_FRAME_ID, encode_command(1.0)).status == cc.IGNORED
    assert chk.check(cc.SENSOR_FRAME_ID, b"", is_remote_frame=True).status == cc.IGNORED
    assert chk.check(cc.SENSOR_FRAME_ID, sensor(0)).ok
    assert (chk.counts.unknown_id, chk.counts.ignored, chk.counts.accepted, chk.counts.frames) == (2, 2, 1, 5)


def test_command_checker():
    chk = cc.RxChecker(cc.COMMAND_MESSAGE)
    (r,) = feed(chk, encode_command(-1.234, ControllerState.FALLBACK, 0), fid=cc.COMMAND_FRAME_ID)
    assert r.ok and r.frame == cc.CommandFrame(-1.234, int(ControllerState.FALLBACK), 0)
    with pytest.raises(ValueError, match="not in"):
        cc.RxChecker(0x123)


# --- fresh means recent; replays and impossible losses -----------------------------------------
def test_a_frame_older_than_one_period_is_never_accepted():
    chk = cc.RxChecker(period_s=0.1)
    assert feed(chk, sensor(0), deadline_s=10.0, rx_time_s=9.95)[0].ok  # 50 ms old: fresh
    (r,) = feed(chk, sensor(1), deadline_s=10.1, rx_time_s=9.99)  # 110 ms old: it sat in a queue
    assert r.status == cc.AGED and r.fault == "stale_age" and chk.counts.aged == 1
    (r,) = feed(chk, sensor(2), deadline_s=10.2, rx_time_s=10.15)
    assert r.ok and r.lost == 0  # the aged frame did arrive: not counted lost


def test_a_replayed_frame_is_detected():
    """A captured frame sent again 16 frames later carries the counter the receiver expects next:
    it passes, and the real frame then arrives with the same counter (one sender never does that)."""
    chk = cc.RxChecker(period_s=0.1)
    frames = [sensor(k, gap=20 + 0.1 * k) for k in range(40)]
    for k in range(20):
        assert feed(chk, frames[k])[0].ok
    replay, genuine = feed(chk, frames[4], frames[20])  # frames[4] has counter 4 == 20 % 16
    assert replay.ok and genuine.status == cc.REPLAYED and genuine.fault == "replayed"
    # the real frame first, then the copy: the same conflict, found at the copy
    assert feed(chk, frames[21])[0].ok
    real, copy = feed(chk, frames[22], frames[6])  # frames[6] has counter 6 == 22 % 16
    assert real.ok and copy.status == cc.REPLAYED
    # a sender catching up after a stall sends frames close together: no replay, but the frames
    # after the first are two senders' (they cannot be told from a second sender's)
    chk.begin_period(None)
    assert [chk.check(cc.SENSOR_FRAME_ID, frames[k], rx_time_s=103.0 + 0.001 * k).status
            for k in (23, 24, 25)] == [cc.OK, cc.TWO_SENDERS, cc.TWO_SENDERS]
    chk.end_period()
    assert feed(chk, frames[26])[0].ok  # the sender goes on: no loss claimed for 24 and 25
    assert (chk.counts.replayed, chk.counts.two_senders, chk.counts.frames_lost) == (2, 2, 0)


def test_a_second_sender_beside_the_real_one_is_a_fault_never_a_fresh_reading():
    """The piggyback attack: after each real frame, a copy with the counter one ahead and a
    200 m gap. The copy is the second frame of the period, ahead of the first: two senders."""
    chk = cc.RxChecker(period_s=0.1)
    for k in range(6):
        real, forged = feed(chk, sensor(k, gap=30.0), sensor(k + 1, gap=200.0))
        assert real.ok and real.frame.gap_m == 30.0
        assert forged.status == cc.TWO_SENDERS and forged.fault == "two_senders" and forged.frame is None
    assert "two_senders" in cc.INTRUSION_FAULTS  # the whole period is a fault
    # the copy first, then the real frame: one counter, two frames
    copy, real = feed(chk, sensor(7, gap=200.0), sensor(6, gap=30.0))
    assert copy.ok and real.status == cc.TWO_SENDERS  # a counter seen again after a frame ahead of it
    # a frame that ran ahead alone, then the real one with its counter beside the next copy
    ahead = feed(chk, sensor(9, gap=200.0))[0]
    assert ahead.ok  # alone in its period, with a possible loss: no check can tell
    real, copy = feed(chk, sensor(9, gap=30.0), sensor(10, gap=200.0))
    assert real.status == cc.REPEATED and copy.status == cc.TWO_SENDERS


def test_repeating_frames_are_no_replay():
    """A command saturated at 3 m/s^2 again and again: byte-identical frames 16 apart are normal."""
    chk = cc.RxChecker(cc.COMMAND_MESSAGE, period_s=0.1)
    for k in range(200):
        accel = 3.0 if (k // 7) % 2 else 0.1 * (k % 7)
        (r,) = feed(chk, encode_command(accel, counter=k), fid=cc.COMMAND_FRAME_ID, rx_time_s=50.0 + 0.1 * k)
        assert r.ok
    assert chk.counts.accepted == 200


def test_impossible_loss_counts_are_rejected_with_their_own_reason():
    chk = cc.RxChecker(period_s=0.1)
    for k in range(5):
        feed(chk, sensor(k), rx_time_s=100.0 + 0.1 * k)
    # one period later the counter claims 9 frames lost: at 10 Hz at most 1 can be
    (r,) = feed(chk, sensor(14), rx_time_s=100.5)
    assert r.status == cc.IMPOSSIBLE_LOSS and r.fault == "impossible_loss"
    (r,) = feed(chk, sensor(6), rx_time_s=100.6)  # the sender goes on: frame 5 arrived, as the jump
    assert r.ok and r.lost == 0
    # a real loss of 3 frames takes 3 periods (or 0.3 s of receive time): accepted
    feed(chk)
    feed(chk)
    (r,) = feed(chk, sensor(9), rx_time_s=100.9)
    assert r.ok and r.lost == 2
    assert (chk.counts.impossible_loss, chk.counts.frames_lost) == (1, 2)


@pytest.mark.parametrize("periods", [1, 2, 5, 11])
def test_the_loss_allowance_is_exactly_the_periods_passed(periods):
    """At the allowance's boundary, one frame per period: ``periods`` periods after the last
    trusted frame, a counter that claims ``periods`` frames lost is accepted, one that claims
    one more is ``impossible_loss``."""
    for lost, status in ((periods, cc.OK), (periods + 1, cc.IMPOSSIBLE_LOSS)):
        chk = cc.RxChecker(period_s=0.1)
        feed(chk, sensor(0))
        for _ in range(periods - 1):
            feed(chk)
        (r,) = feed(chk, sensor((lost + 1) % 16))
        assert r.status == status, (periods, lost)
        assert (r.lost, chk.counts.frames_lost) == ((lost, lost) if status == cc.OK else (0, 0))


@pytest.mark.parametrize("periods_of_time", [2, 4])
def test_the_loss_allowance_counts_periods_of_receive_time(periods_of_time):
    """A reader that ran one period while ``periods_of_time`` periods of receive time passed
    (it lagged): the allowance is the receive time's periods, to the frame."""
    for lost, status in ((periods_of_time, cc.OK), (periods_of_time + 1, cc.IMPOSSIBLE_LOSS)):
        chk = cc.RxChecker(period_s=0.1)
        feed(chk, sensor(0), rx_time_s=100.0)
        (r,) = feed(chk, sensor(lost + 1), rx_time_s=100.0 + 0.1 * periods_of_time)
        assert r.status == status, (periods_of_time, lost)


def test_rejected_adds_up_every_rejection_and_nothing_else():
    c = cc.RxCounts(frames=999, accepted=500, crc=1, dlc=2, repeated=4, late=8, range=16, aged=32, replayed=64,
                    impossible_loss=128, two_senders=256, future_stamp=512, auth=1024, freshness=2048,
                    frames_lost=300, counter_jumps=7, resyncs=3, unknown_id=5, ignored=6)
    assert c.rejected == 4095


def test_a_secured_message_is_checked_only_with_its_key():
    with pytest.raises(ValueError, match="needs the key"):
        cc.RxChecker(cc.default_codec().secured_form(cc.SENSOR_MESSAGE))
    assert cc.RxChecker(cc.SENSOR_MESSAGE).secoc is None  # a plain message needs none
