"""Sensor/actuator sources for the runtime loop (no torch).

Each source is one module that implements ``runtime.contracts.Source`` and registers a
``runtime.contracts.SourcePlugin`` under the ``cf.sources`` entry-point group:
``replay`` (closed-loop event replay, ``interfaces.replay``) and ``can`` (python-can,
``interfaces.can_source``, with the DBC codec, the vehicle simulator and fault injection
beside it). This package imports ``runtime``; ``runtime`` never imports it.
"""
