"""The DBC, the CRC-8, the codec and the receiver's checks (no bus needed here)."""

from __future__ import annotations

import math

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from interfaces import can_codec as cc
from runtime.contracts import ControllerState

codec = cc.default_codec()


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
    assert accel.minimum <= -3.5 and accel.maximum >= 3.5 and accel.scale <= 0.001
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
    data = codec.encode_sensor(31.5, 20.0, -1.0, True, 5)
    assert data[-1] == cc.frame_crc(cc.SENSOR_FRAME_ID, data[:-1]) != cc.frame_crc(cc.COMMAND_FRAME_ID, data[:-1])
    for bit in range(8 * len(data)):  # CRC-8 catches every single-bit error
        bad = bytearray(data)
        bad[bit // 8] ^= 1 << (bit % 8)
        with pytest.raises(cc.FrameError) as e:
            codec.decode_sensor(bad)
        assert e.value.reason == cc.CRC


# --- round trips -------------------------------------------------------------------------
@settings(max_examples=300, deadline=None)
@given(gap=st.floats(0, 250), speed=st.floats(0, 70), rel=st.floats(-50, 50), lead=st.booleans(),
       counter=st.integers(0, 1000))
def test_sensor_round_trip_within_resolution(gap, speed, rel, lead, counter):
    f = codec.decode_sensor(codec.encode_sensor(gap, speed, rel, lead, counter))
    half = 0.005 + 1e-9
    assert abs(f.gap_m - gap) <= half and abs(f.ego_speed_mps - speed) <= half
    assert abs(f.relative_speed_mps - rel) <= half
    assert f.lead_valid == lead and f.counter == counter % 16


@settings(max_examples=300, deadline=None)
@given(accel=st.floats(-3.5, 3.5), state=st.sampled_from(list(ControllerState)), counter=st.integers(0, 15))
def test_command_round_trip_within_resolution(accel, state, counter):
    f = codec.decode_command(codec.encode_command(accel, state, counter))
    assert abs(f.accel_mps2 - accel) <= 0.0005 + 1e-12
    assert f.state is state and f.counter == counter


def test_encoder_saturates_finite_values_and_marks_non_finite_not_available():
    f = codec.decode_sensor(codec.encode_sensor(300.0, -1.0, 80.0))
    assert (f.gap_m, f.ego_speed_mps, f.relative_speed_mps) == (250.0, 0.0, 50.0)
    assert codec.decode_command(codec.encode_command(-9.0)).accel_mps2 == -3.5
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(cc.FrameError) as e:
            codec.decode_sensor(codec.encode_sensor(10.0, bad, 0.0))
        assert e.value.reason == cc.RANGE and "EGO_SPEED_MPS" in str(e.value)
        with pytest.raises(cc.FrameError) as e:
            codec.decode_command(codec.encode_command(bad))
        assert e.value.reason == cc.RANGE


def test_decoder_rejects_out_of_range_raw_values_wrong_length_and_bad_state():
    raw_gap = codec.encode_raw(cc.SENSOR_FRAME_ID, {"GAP_M": 25001, "EGO_SPEED_MPS": 0, "REL_SPEED_MPS": 0,
                                                    "LEAD_VALID": 1, "COUNTER": 0})
    with pytest.raises(cc.FrameError, match="GAP_M") as e:
        codec.decode_sensor(raw_gap)
    assert e.value.reason == cc.RANGE
    state3 = codec.encode_raw(cc.COMMAND_FRAME_ID, {"ACCEL_CMD_MPS2": 0, "CONTROLLER_STATE": 3, "COUNTER": 0})
    with pytest.raises(cc.FrameError, match="CONTROLLER_STATE"):
        codec.decode_command(state3)
    good = codec.encode_sensor(10, 10, 0)
    for data in (good[:7], good + b"\0", b""):
        with pytest.raises(cc.FrameError) as e:
            codec.decode_sensor(data)
        assert e.value.reason == cc.DLC


# --- receiver checks (frames fed directly; the bus tests are in test_can_source.py) ---------
def sensor(counter: int, gap: float = 20.0) -> bytes:
    return codec.encode_sensor(gap, 15.0, 0.5, True, counter)


def feed(chk: cc.RxChecker, *frames: bytes, fid: int = cc.SENSOR_FRAME_ID) -> list[cc.RxResult]:
    """One period: these frames, then end_period."""
    out = [chk.check(fid, f) for f in frames]
    chk.end_period()
    return out


def test_checker_accepts_a_clean_stream_and_is_never_stale():
    chk = cc.RxChecker()
    assert chk.stale  # nothing yet
    for k in range(40):
        (r,) = feed(chk, sensor(k, gap=20 + k))
        assert r.ok and r.frame.gap_m == pytest.approx(20 + k) and not chk.stale
    c = chk.counts
    assert (c.accepted, c.frames_lost, c.rejected, c.stale_periods, c.periods) == (40, 0, 0, 0, 40)


def test_checker_counts_repeated_jumps_late_and_corrupt_frames_exactly():
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    assert feed(chk, sensor(1), sensor(1))[1].status == cc.REPEATED  # duplicate
    (r,) = feed(chk, sensor(4))  # 2 and 3 never arrived
    assert r.ok and r.lost == 2
    bad = bytearray(sensor(5))
    bad[-1] ^= 1
    assert feed(chk, bytes(bad))[0].status == cc.CRC
    (r,) = feed(chk, sensor(6))  # 5 arrived corrupt: counted as crc, not as lost
    assert r.ok and r.lost == 0
    r8, r7 = feed(chk, sensor(8), sensor(7))  # 7 overtaken by 8
    assert r8.lost == 1 and r7.status == cc.LATE and r7.fault == "counter"
    assert feed(chk, sensor(9)[:5])[0].status == cc.DLC
    assert feed(chk, codec.encode_sensor(math.nan, 1, 1, True, 10))[0].status == cc.RANGE
    assert feed(chk, sensor(11))[0].ok
    c = chk.counts
    assert (c.repeated, c.frames_lost, c.counter_jumps, c.crc, c.late, c.dlc, c.range) == (1, 2, 2, 1, 1, 1, 1)
    assert c.accepted == 6  # 0, 1, 4, 6, 8, 11


def test_checker_frozen_counter_is_rejected_until_the_counter_moves():
    chk = cc.RxChecker()
    feed(chk, sensor(3))
    for _ in range(30):  # longer than MAX_COUNTER_JUMP periods: a frozen counter never resyncs
        assert feed(chk, sensor(3))[0].status == cc.REPEATED
    assert chk.stale and feed(chk, sensor(4))[0].ok and not chk.stale
    assert (chk.counts.repeated, chk.counts.frames_lost, chk.counts.resyncs) == (30, 0, 0)


def test_checker_stale_rule_and_outages():
    chk = cc.RxChecker()
    feed(chk, sensor(0))
    stale = []
    for _ in range(10):  # a 1 s outage
        feed(chk)
        stale.append(chk.stale)
    assert stale == [False, False] + [True] * 8 and chk.periods_without_valid == 10
    (r,) = feed(chk, sensor(11))
    assert r.ok and r.lost == 10 and not chk.stale
    assert (chk.counts.stale_events, chk.counts.stale_periods, chk.counts.frames_lost) == (1, 8, 10)
    for _ in range(30):  # a 3 s outage: the counter wrapped, resync without inferring a loss
        feed(chk)
    (r,) = feed(chk, sensor(5))
    assert r.ok and chk.counts.resyncs == 1 and chk.counts.frames_lost == 10


def test_checker_ignores_other_and_unknown_ids():
    chk = cc.RxChecker()
    assert chk.check(0x7FF, bytes(8)).status == cc.UNKNOWN_ID
    assert chk.check(cc.SENSOR_FRAME_ID, sensor(0), is_extended_id=True).status == cc.UNKNOWN_ID
    assert chk.check(cc.COMMAND_FRAME_ID, codec.encode_command(1.0)).status == cc.IGNORED
    assert chk.check(cc.SENSOR_FRAME_ID, b"", is_remote_frame=True).status == cc.IGNORED
    assert chk.check(cc.SENSOR_FRAME_ID, sensor(0)).ok
    assert (chk.counts.unknown_id, chk.counts.ignored, chk.counts.accepted, chk.counts.frames) == (2, 2, 1, 5)


def test_command_checker():
    chk = cc.RxChecker(cc.COMMAND_FRAME_ID)
    (r,) = feed(chk, codec.encode_command(-1.234, ControllerState.FALLBACK, 0), fid=cc.COMMAND_FRAME_ID)
    assert r.ok and r.frame == cc.CommandFrame(-1.234, ControllerState.FALLBACK, 0)
    with pytest.raises(ValueError):
        cc.RxChecker(0x123)
