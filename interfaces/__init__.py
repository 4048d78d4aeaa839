"""Sensor/actuator sources for the runtime loop (no torch).

One small protocol (``interfaces.base.Source``), one module per source, picked by name
with :func:`open_source`: ``replay`` is the closed-loop NGSIM replay; any other name is a
CAN channel (``vcan0``, ``can0``) opened with python-can.
"""

from interfaces.base import Command, ControllerState, SensorReading, Source

__all__ = ["Command", "ControllerState", "SensorReading", "Source"]
