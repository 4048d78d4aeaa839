"""Sensor/actuator sources for the runtime loop (no torch).

Each source implements ``runtime.contracts.Source`` and registers a ``runtime.contracts.SourcePlugin``
under the ``cf.sources`` entry-point group: ``replay`` (closed-loop event replay,
``interfaces.replay``) and ``can`` (python-can, ``interfaces.can.source``). Its rooms: ``can``
(the DBC and everything on the bus), ``bus_server`` (one bus shared by processes,
``cf-bus-server``) and ``pil`` (the firmware in the loop, ``cf-pil``); ``sumo_ring`` drives SUMO's
ring road. This package imports ``runtime``; ``runtime`` never imports it.
"""
