"""The ten-minute adaptive cruise control demo: one drive on a motorway (the leader's speeds, which
rows see a lead) and the driver's script for it, written as files that the vehicle simulator and
``cf-runtime`` read (the README's two-process demo on CAN; ``cf-runtime --source replay`` drives the
same pair in one process).

    python -m runtime.scenarios.demo runs/acc-demo       # writes drive.csv and driver.json there

What happens, in simulated time (``DRIVE`` and ``DRIVER`` below are the one description):

=========  ===========================================================================================
t (s)      the road and the driver
=========  ===========================================================================================
0-1        following a car at 25 m/s, 1.45 s behind; the cruise control is off (the car coasts)
1          the driver engages at 30 m/s
60         the lead changes lane: no lead, the car cruises up to its set speed
90         the driver sets 33 m/s
150        a slower car (27 m/s) comes into range 100 m ahead: re-acquired, the car follows it
200-280    the driver's gap button: relaxed, aggressive, then standard again
300        a car cuts in at half the following distance, 1 m/s slower
340-395    it brakes at 2.5 m/s^2 to a stop, stands 15 s, pulls away at 1.5 m/s^2 to 22 m/s (stop and go)
430-432    the driver brakes (disengage) and, at 440 s, resumes at the last set speed
470        the driver sets 25 m/s; the lead speeds up to 30 m/s and the car stays at 25
560-620    the lead changes lane again: no lead, the car cruises at 25 m/s to the end
=========  ===========================================================================================
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from runtime import constants as C
from runtime.common.atomic import write_text_atomic
from runtime.data.events import write_tidy
from runtime.scenarios.maneuvers import FOLLOW_GAP_S, Run, hold_speeds, ramp_speeds

DRIVE_FILE = "drive.csv"
DRIVER_FILE = "driver.json"
START_MPS = 25.0
"""The follower's and the first leader's speed at the start."""
FIRST_SET_SPEED_MPS = 30.0
"""The set speed of the engage (and of ``cf-runtime --set-speed``, the wheel's until the driver sets one)."""

DRIVER: list[dict] = [
    {"t_s": 1.0, "engage": True, "set_speed_mps": FIRST_SET_SPEED_MPS},
    {"t_s": 90.0, "set_speed_mps": 33.0},
    {"t_s": 200.0, "gap": "relaxed"},
    {"t_s": 240.0, "gap": "aggressive"},
    {"t_s": 280.0, "gap": "standard"},
    {"t_s": 430.0, "brake": True},
    {"t_s": 432.0, "brake": False},
    {"t_s": 440.0, "resume": True},
    {"t_s": 470.0, "set_speed_mps": 25.0},
]
"""The driver's script (``runtime.safety.driver.DriverScript``)."""


def drive() -> Run:
    """The road of the demo: the leader's speeds and which rows see a lead."""
    r = Run(START_MPS, FOLLOW_GAP_S * START_MPS, START_MPS, FIRST_SET_SPEED_MPS).hold(60.0)
    r.drive(hold_speeds(START_MPS, 90.0), lead=False)  # the lead changes lane at 60 s: nobody ahead until 150 s
    r.new_lead(100.0, 27.0, 150.0 - C.DT_S)  # a slower car in range at 150 s (after its one no-lead row), to 300 s
    r.new_lead(0.5 * FOLLOW_GAP_S * 27.0, 26.0, 40.0 - C.DT_S)  # a cut-in at 300 s
    r.drive(ramp_speeds(26.0, 0.0, 2.5)).hold(15.0)  # stop ...
    r.drive(ramp_speeds(0.0, 22.0, 1.5)).hold(470.0 - len(r.leader) * C.DT_S)  # ... and go, to 470 s
    r.drive(ramp_speeds(22.0, 30.0, 0.5)).hold(560.0 - len(r.leader) * C.DT_S)  # faster than the driver's 25 m/s
    return r.drive(hold_speeds(30.0, 60.0), lead=False)  # a lane change again: no lead to the end


def write_demo(folder: str | Path) -> tuple[Path, Path]:
    """The drive (``drive.csv``, one event) and the driver's script (``driver.json``) in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    matrix, _ = drive().event()
    events = write_tidy([matrix], folder / DRIVE_FILE)
    script = folder / DRIVER_FILE
    write_text_atomic(script, json.dumps(DRIVER, indent=1) + "\n")
    return events, script


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1 or args[0].startswith("-"):
        print("usage: python -m runtime.scenarios.demo DIR   (writes DIR/drive.csv and DIR/driver.json)",
              file=sys.stderr)
        return 2
    for path in write_demo(args[0]):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
