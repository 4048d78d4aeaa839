"""CF_DRIVER, the driver's cruise controls on the bus: counter and CRC as every frame, round trip to
runtime.safety.driver.DriverInput, out-of-range and corrupt frames rejected."""

from __future__ import annotations

import itertools

import pytest

from interfaces.can import codec as cc
from interfaces.can.driver_frame import DRIVER_MESSAGE, driver_input, encode_driver
from runtime.safety.driver import GAP_SETTINGS, DriverInput

CODEC = cc.default_codec()
FRAME_ID = CODEC.frame_id(DRIVER_MESSAGE)


def test_the_dbc_carries_the_driver_message_with_counter_and_crc():
    spec = CODEC.message(DRIVER_MESSAGE)
    assert spec.senders == ("VEHICLE",) and spec.length == 5 and spec.counter_modulo == 16
    assert [s.name for s in spec.signals] == ["SET_SPEED_MPS", "ENGAGE", "CANCEL", "RESUME", "BRAKE_PRESSED",
                                              "GAS_PRESSED", "GAP_SETTING"]


@pytest.mark.parametrize("engage,cancel,resume,brake,gas", list(itertools.product((False, True), repeat=5))[::3])
@pytest.mark.parametrize("gap", GAP_SETTINGS)
def test_round_trip(engage, cancel, resume, brake, gas, gap):
    inp = DriverInput(engage=engage, cancel=cancel, resume=resume, set_speed_mps=27.5, gap=gap, brake=brake,
                      gas=gas)
    frame = CODEC.decode(FRAME_ID, encode_driver(inp, 27.5, counter=21))
    assert driver_input(frame) == inp and frame.counter == 21 % 16


def test_corrupt_and_out_of_range_frames_are_rejected():
    data = bytearray(encode_driver(DriverInput(), 20.0, counter=3))
    data[1] ^= 0x01
    with pytest.raises(cc.FrameError) as e:
        CODEC.decode(FRAME_ID, bytes(data))
    assert e.value.reason == cc.CRC
    raw = CODEC.decode_raw(FRAME_ID, encode_driver(DriverInput(), 20.0, counter=3))
    raw["GAP_SETTING"] = 3  # no such setting
    with pytest.raises(cc.FrameError) as e:
        CODEC.decode(FRAME_ID, CODEC.encode_raw(FRAME_ID, raw))
    assert e.value.reason == cc.RANGE
