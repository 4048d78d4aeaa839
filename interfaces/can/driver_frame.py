"""The driver's cruise controls on the bus: ``CF_DRIVER`` frames (``car_following.dbc``) to and from
``runtime.safety.driver.DriverInput``. The codec fills and checks the counter and CRC as for every frame;
this module only maps the signals. A frame carries the set speed on the wheel every period: a change
of it is a new set speed (the state machine counts it only when it differs)."""

from __future__ import annotations

from typing import Any

from interfaces.can.codec import CanCodec, default_codec
from runtime.safety.driver import GAP_SETTINGS, DriverInput

DRIVER_MESSAGE = "CF_DRIVER"
"""The driver's controls, sent by the vehicle once per period."""


def encode_driver(inp: DriverInput, set_speed_mps: float, counter: int, codec: CanCodec | None = None) -> bytes:
    """One ``CF_DRIVER`` payload: the presses and pedals of ``inp``, the wheel's set speed, the gap setting
    (``inp.gap``, else standard)."""
    return (codec or default_codec()).encode(
        DRIVER_MESSAGE, counter, set_speed_mps=set_speed_mps, engage=inp.engage, cancel=inp.cancel,
        resume=inp.resume, brake_pressed=inp.brake, gas_pressed=inp.gas,
        gap_setting=GAP_SETTINGS.index(inp.gap or "standard"))


def driver_input(frame: Any) -> DriverInput:
    """The ``DriverInput`` of a decoded, checked ``CF_DRIVER`` frame."""
    return DriverInput(engage=bool(frame.engage), cancel=bool(frame.cancel), resume=bool(frame.resume),
                       set_speed_mps=float(frame.set_speed_mps), gap=GAP_SETTINGS[int(frame.gap_setting)],
                       brake=bool(frame.brake_pressed), gas=bool(frame.gas_pressed))
