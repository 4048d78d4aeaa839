"""cf-runtime in-process: replay runs, summaries, the scenarios fallback, and clear errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from runtime.cli import main
from runtime.data.events import write_tidy
from runtime.rerun_log import read_series
from runtime.scenarios import hard_braking, pulling_away

SUMMARY_KEYS = ("steps", "collisions", "min_ttc_s", "command_sha256", "period_jitter_p99_ms", "compute_p99_ms",
                "overruns", "interventions")


@pytest.fixture()
def events_csv(tmp_path):
    return write_tidy([hard_braking(), pulling_away()], tmp_path / "events.csv")


def run_json(tmp_path, *argv: str) -> dict:
    out = tmp_path / "summary.json"
    assert main([*argv, "--json", str(out), "--no-progress"]) == 0
    return json.loads(out.read_text())


def test_replay_of_a_file_writes_summary_and_recording(tmp_path, events_csv, capsys):
    rrd = tmp_path / "run.rrd"
    s = run_json(tmp_path, "--source", "replay", "--events", str(events_csv), "--controller", "idm",
                 "--rrd", str(rrd))
    for k in SUMMARY_KEYS:
        assert k in s
    assert s["steps"] == (len(hard_braking()) - 1) + (len(pulling_away()) - 1)
    assert s["runs"] == 2 and s["pacing"] == "fast" and s["collisions"] == 0
    assert s["collisions_from"] == "vehicle"  # the replay moves the vehicle: its count is the truth
    assert s["rrd"] == str(rrd)
    _, cmd = read_series(rrd, "accel/command_mps2")
    assert len(cmd) == s["steps"]
    import hashlib

    assert hashlib.sha256(cmd.astype("<f4").tobytes()).hexdigest() == s["command_sha256"]
    out = capsys.readouterr().out
    assert "command_sha256" in out and f"rerun {rrd}" in out


def test_same_event_same_model_same_hash_in_both_pacings(tmp_path, events_csv):
    fast = run_json(tmp_path, "--events", str(events_csv), "--event", "1", "--seconds", "1.0", "--no-rerun")
    paced = run_json(tmp_path, "--events", str(events_csv), "--event", "1", "--seconds", "1.0", "--no-rerun",
                     "--realtime")
    assert fast["steps"] == paced["steps"] == 10
    assert fast["command_sha256"] == paced["command_sha256"]
    assert paced["pacing"] == "realtime" and paced["period_jitter_p99_ms"] is not None


def test_without_ngsim_data_the_scenarios_run(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("CF_DATA_DIR", str(tmp_path / "empty"))
    s = run_json(tmp_path, "--source", "replay", "--no-rerun", "--controller", "idm")
    assert s["events"] == "bundled scenarios" and s["runs"] == 4
    assert "bundled scenarios" in capsys.readouterr().err


def test_collision_override_flag_reaches_the_supervisor(tmp_path, events_csv):
    s = run_json(tmp_path, "--events", str(events_csv), "--event", "0", "--no-rerun", "--collision-override")
    assert s["collision_override"] is True


def test_collision_override_flag_brakes_when_the_follower_cannot_stop(tmp_path, event_from_leader):
    """The flag's behaviour, not its echo: a follower at 25 m/s, 40 m behind a 15 m/s leader cannot
    stop behind it if both brake now; with --collision-override the supervisor overrides the
    controller with full braking, without it the controller's command goes out (the envelope is
    off, so it does not brake instead)."""
    closing = write_tidy([event_from_leader(np.full(30, 15.0), 25.0, 40.0)], tmp_path / "closing.csv")
    argv = ("--events", str(closing), "--controller", "idm", "--envelope", "off", "--no-rerun")
    on = run_json(tmp_path, *argv, "--collision-override")
    off = run_json(tmp_path, *argv)
    assert on["interventions"].get("collision_override", 0) >= 1 and on["override_steps"] >= 1
    assert "collision_override" not in off["interventions"] and off["override_steps"] == 0


@pytest.mark.parametrize("argv, needle", [
    (["--events", "/nonexistent/x.csv"], "--events"),
    (["--event", "7"], "--event: index 7 out of range"),
    (["--event", "first"], "--event"),
    (["--model", "/nonexistent/m.onnx"], "--model"),
    (["--seconds", "-1"], "--seconds"),
    (["--connect", "rerun+http://127.0.0.1:9876/proxy"], "--no-rerun"),
    (["--rt-priority", "10"], "--rt-priority: only with real-time pacing"),
])
def test_bad_input_exits_2_with_one_line_naming_the_option(tmp_path, events_csv, capsys, argv, needle):
    full = ["--events", str(events_csv), "--no-rerun", *argv] if argv[0] != "--events" else [*argv, "--no-rerun"]
    assert main(full) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and err[0].startswith("cf-runtime: error:")


def test_bad_model_file_is_a_clear_error(tmp_path, events_csv, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    assert main(["--events", str(events_csv), "--model", str(bad), "--no-rerun"]) == 2
    assert "--model" in capsys.readouterr().err


def test_missing_socketcan_channel_is_a_clear_error(capsys, tmp_path):
    rrd = tmp_path / "none.rrd"
    assert main(["--source", "vcan97", "--rrd", str(rrd)]) == 2  # a CAN name: opened with socketcan, absent here
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "vcan97" in err[0] and "virtual" in err[0]
    assert not rrd.exists()  # nothing ran, nothing left behind


def test_an_unknown_source_name_is_refused_naming_the_registered_ones(capsys):
    assert main(["--source", "replya", "--no-rerun"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "replya" in err[0] and "replay" in err[0] and "can" in err[0]


@pytest.mark.parametrize("argv, needle", [
    (["--source", "replay", "--with-vehicle-sim"], "--with-vehicle-sim: an option of the 'can' source"),
    (["--source", "replay", "--can-interface", "virtual"], "--can-interface: an option of the 'can' source"),
    (["--source", "cf_x", "--can-interface", "virtual", "--event", "0"], "--events/--event"),
])
def test_options_of_another_source_are_refused(capsys, argv, needle):
    assert main([*argv, "--no-rerun"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0]


def test_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--source", "--can-interface", "--with-vehicle-sim", "--model", "--controller", "--events", "--event",
                "--seconds", "--realtime", "--fast", "--json", "--rrd", "--spawn", "--connect", "--collision-override"):
        assert opt in text


@pytest.mark.ngsim
def test_replay_one_ngsim_event(tmp_path, ngsim_files):
    s = run_json(tmp_path, "--source", "replay", "--event", "0", "--no-rerun")
    assert s["events"].startswith("NGSIM") and s["runs"] == 1 and s["steps"] > 0
    again = run_json(tmp_path, "--source", "replay", "--event", "0", "--no-rerun")
    assert again["command_sha256"] == s["command_sha256"]
    assert np.isfinite(s["compute_p99_ms"])


def test_ctrl_c_keeps_the_summary_and_the_recording(tmp_path, events_csv, monkeypatch):
    from interfaces.replay import ReplaySource

    real_read = ReplaySource.read
    calls = {"n": 0}

    def read_then_interrupt(self):
        calls["n"] += 1
        if calls["n"] == 25:
            raise KeyboardInterrupt
        return real_read(self)

    monkeypatch.setattr(ReplaySource, "read", read_then_interrupt)
    out, rrd = tmp_path / "s.json", tmp_path / "r.rrd"
    assert main(["--events", str(events_csv), "--json", str(out), "--rrd", str(rrd), "--no-progress"]) == 130
    s = json.loads(out.read_text())
    assert s["interrupted"] is True and s["steps"] == 24
    steps, _ = read_series(rrd, "accel/command_mps2")
    assert len(steps) == 24


def test_realtime_over_the_virtual_bus_one_second(tmp_path):
    s = run_json(tmp_path, "--source", "cf_cli_rt", "--can-interface", "virtual", "--with-vehicle-sim",
                 "--seconds", "1", "--no-rerun", "--controller", "idm")
    assert s["pacing"] == "realtime" and s["steps"] == 10 and s["can"]["rx_accepted"] == 10
    assert s["period_jitter_p99_ms"] is not None and s["overruns"] >= 0
