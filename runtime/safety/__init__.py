"""The safety room: what bounds every command, whatever the controller.

* ``supervisor``: the input checks, the bounds, fallback and recovery, the override, and the
  arbitration of the layers below, one period at a time;
* ``envelope``: the worst-case (RSS) envelope that holds when the leader brakes as hard as it can;
* ``cruise``: the adaptive cruise control above the follower (set speed, no lead, standstill, ISO 15622);
* ``driver``: the driver's controls and the engagement state machine.

It imports only ``runtime.constants``, ``runtime.contracts`` and ``runtime.common``
(``tests/project/test_layering.py``), so its rules can be read, and proved, alone. Its twin is the
generated C (``train/export/templates/cf_supervisor.c.in``, generated into ``runtime/assets/c/``), the
same float32 operations, bit for bit (``tests/runtime/controllers/test_c_policy.py``). Its property
tests: ``tests/runtime/safety/test_envelope.py`` (no collision from any safe start, hypothesis),
``tests/runtime/safety/test_supervisor.py``; ``cf-bench mutation`` mutates the envelope and the
supervisor against them.
"""
