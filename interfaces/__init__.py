"""Sensor/actuator sources for the runtime loop (no torch).

Each source is one module that implements ``runtime.contracts.Source`` and registers a
``runtime.contracts.SourcePlugin`` under the ``cf.sources`` entry-point group:
``replay`` (closed-loop event replay, ``interfaces.replay``) and ``can`` (python-can,
``interfaces.can.source``). Beside the CAN source: the DBC codec and receiver checks
(``can_codec``), the bus node both ends share (``can_endpoint``), the vehicle simulator
(``vehicle_sim``; paced by ``vehicle_sim_run``; the ``cf-vehicle-sim`` command in
``vehicle_sim_cli``) and fault injection (``faults``). This package imports ``runtime``;
``runtime`` never imports it.
"""
