"""The ten-minute ACC demo (runtime.scenarios.demo): its files, and its drive through cf-runtime with the
scripted driver: no collision, no fallback, every control of the driver counted in the summary and
logged in the recording, the lead lost, re-acquired and cut in, a stop and go. (The README runs the
same pair across two processes on CAN, with the figures of that run.)"""

from __future__ import annotations

import json

import numpy as np

from runtime.cli import main as runtime_main
from runtime.contracts import ControllerState
from runtime.data.events import load_events, no_lead_rows
from runtime.rerun_log import read_series, read_texts
from runtime.safety.driver import DriverScript
from runtime.scenarios import demo


def _texts(rrd, entity: str) -> list[str]:
    """The text log of ``entity`` in the recording, in order (a transition: the reason in brackets)."""
    return [t.split("(")[-1].rstrip(")") if "(" in t else t for t in read_texts(rrd, entity)]


def test_the_demo_drive_is_ten_minutes_with_every_situation(tmp_path):
    drive, script = demo.write_demo(tmp_path)
    (event,) = load_events([drive]).events
    assert event.steps * 0.1 >= 600.0
    m = event.matrix
    lost = no_lead_rows(m)
    starts = np.flatnonzero(np.diff(lost.astype(int)) == 1)  # the lead leaves (lane changes, cut-in's handover)
    assert len(starts) >= 3 and lost[-1]
    assert np.nanmin(m[:, 3]) == 0.0  # the leader stops
    DriverScript.load(script, 0.1)  # the script is one the simulators take


def test_cf_runtime_drives_the_demo_without_collision_or_fallback(tmp_path):
    drive, script = demo.write_demo(tmp_path)
    out, rrd = tmp_path / "s.json", tmp_path / "demo.rrd"
    assert runtime_main(["--source", "replay", "--events", str(drive), "--set-speed", str(demo.FIRST_SET_SPEED_MPS),
                         "--driver-script", str(script), "--json", str(out), "--rrd", str(rrd),
                         "--no-progress"]) == 0
    s = json.loads(out.read_text())
    assert s["collisions"] == 0 and s["fallback_steps"] == 0 and s["steps"] >= 6000
    driver = s["cruise"]["driver"]
    assert driver["events"] == {"engage": 1, "set_speed": 2, "gap": 3, "brake": 1, "resume": 1}
    assert driver["transitions"] == 3 and driver["state"] == "ENGAGED" and driver["set_speed_mps"] == 25.0
    assert s["model"]["controller"] == "ddpg-gap" and s["model"]["switches"] == 3
    modes = s["cruise"]["modes"]
    assert modes["cruise"] > 1000 and modes["follow"] > 1000 and modes["hold"] > 0 and s["cruise"]["no_lead_steps"] > 0
    assert s["speed_min_mps"] <= 0.05 and s["speed_max_mps"] <= 33.0 + 1e-3
    assert _texts(rrd, "/driver/events") == ["engage", "brake", "resume"]
    assert _texts(rrd, "/driver/settings") == ["set speed 33 m/s", "gap relaxed", "gap aggressive", "gap standard",
                                               "set speed 25 m/s"]
    lead = _texts(rrd, "/cruise/events")  # the lead lost and seen again, the stop, the hold, the start
    assert len(lead) == s["cruise"]["mode_changes"] >= 6
    assert {"follow -> cruise", "cruise -> follow", "follow -> stop", "stop -> hold", "hold -> follow"} <= set(lead)
    _, state = read_series(rrd, "supervisor/state")
    assert ControllerState.FALLBACK not in set(state.astype(int).tolist())
    assert (state == ControllerState.DISENGAGED).sum() == 10 + 100  # before the engage, and the brake to the resume


def test_the_demo_command_writes_both_files_and_refuses_bad_use(tmp_path, capsys):
    assert demo.main([str(tmp_path / "d")]) == 0
    assert sorted(p.name for p in (tmp_path / "d").iterdir()) == [demo.DRIVE_FILE, demo.DRIVER_FILE]
    assert demo.main([]) == 2 and "usage" in capsys.readouterr().err
