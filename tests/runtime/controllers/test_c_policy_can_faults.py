"""The generated C behind the CAN source, under injected bus faults: the same decisions as the Python
runtime on the same readings, and closed loop within the bound."""

from __future__ import annotations

from collections import Counter

import pytest

from runtime.controllers import make_controller
from runtime.controllers.c_policy import CController, drive
from tests.c_lockstep import (
    RecordingSupervisor,
    assert_equivalent,
    figure,
)

# --- under CAN fault injection -------------------------------------------------------------------------
CAN_CASES = {
    "injected": dict(steps=700, sensor_faults=lambda F: [
        F.corrupt_crc(start=100), F.freeze_counter(start=150, frames=3), F.nan_payload(start=200, frames=2),
        F.wrong_dlc(start=250), F.unknown_id(start=300), F.duplicate(start=350), F.delay(start=400, by=1),
        F.outage(start=500, frames=10)]),
    "drops": dict(steps=1000, sensor_faults=lambda F: [F.drop(0.10)], seed=3),
    "runtime_bus_closed": dict(steps=400, command_faults=lambda F: [F.close_bus(at=300)]),
    "vehicle_bus_closed": dict(steps=400, sensor_faults=lambda F: [F.close_bus(at=300)]),
}


CAN_CLOSED_LOOP_TOL_MPS2 = 0.05


"""Closed loop over CAN the two runs part ways by a quantum: the DBC sends the command in 0.001
m/s^2 and the gap in 0.01 m, so a 1e-6 m/s^2 difference that crosses a quantum moves the vehicle
differently, and the next readings differ by 0.01 m (measured: at most 0.013 m/s^2)."""


@pytest.mark.parametrize("case", sorted(CAN_CASES))
def test_can_fault_injection_matches_the_python_runtime(case):
    """The fault-injection runs of tests/interfaces/can/test_source_end_to_end.py with the Python runtime (ddpg behind the
    Python supervisor, closed loop through the vehicle simulator): the C step on the same readings
    gives the same states and reasons and commands within 1e-4 m/s^2; and the C step closed loop
    through its own vehicle simulator gives the same state and reason sequence."""
    import itertools

    import can

    from interfaces.can.codec import COMMAND_FRAME_ID
    from interfaces.can.faults import Fault, FaultyBus
    from interfaces.can.source import CanSource
    from interfaces.can.vehicle_sim import VehicleSim
    from runtime.loop import Loop
    from runtime.scenarios import SCENARIOS

    spec = CAN_CASES[case]
    counter = itertools.count()

    def run(with_c: bool):
        ch = f"cf_c_{case}_{with_c}_{next(counter)}"
        vbus = FaultyBus(can.Bus(channel=ch, interface="virtual"), spec.get("sensor_faults", lambda F: [])(Fault),
                         seed=spec.get("seed", 0))
        rbus = FaultyBus(can.Bus(channel=ch, interface="virtual"), spec.get("command_faults", lambda F: [])(Fault),
                         target_id=COMMAND_FRAME_ID)
        sim = VehicleSim(ch, "virtual", [SCENARIOS["stop_and_go"]()], 0, bus=vbus)
        src = CanSource(ch, "virtual", bus=rbus)
        try:
            if with_c:
                return drive(src, CController(), max_steps=spec["steps"], peers=[sim], stop=lambda: sim.finished)
            sup = RecordingSupervisor()
            Loop(make_controller("ddpg"), sup).run(src, max_steps=spec["steps"], peers=[sim],
                                                   stop=lambda: sim.finished)
            return sup
        finally:
            src.close()
            sim.close()

    py = run(False)
    assert len(py.decisions) == spec["steps"]
    assert {d.reason for d in py.decisions} - {None}, "the faults reached the supervisor"
    ctl = CController()
    same = assert_equivalent(py.decisions, [ctl.step(r) for r in py.readings])
    own = assert_equivalent(py.decisions, run(True), tol=CAN_CLOSED_LOOP_TOL_MPS2)
    figure(f"CAN {case}: same readings / C closed loop, max |diff| m/s^2; reasons",
           f"{same:.3g} / {own:.3g}; {dict(Counter(d.reason for d in py.decisions if d.reason))}")
