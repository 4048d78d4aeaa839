"""For cf-runtime: errors before the work, nothing half-written.

Output paths are checked before the run; the .rrd is written under a temporary name and
moved into place when complete; a full disk (here: a file-size limit, and a real tiny tmpfs
where this process may mount one) gives one line and no file; SIGTERM and SIGHUP end a run
like Ctrl-C; no write goes through a symbolic link.
"""

from __future__ import annotations

import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from interfaces.replay import ReplaySource
from runtime.cli import main
from runtime.controllers import make_controller
from runtime.data.events import write_tidy
from runtime.loop import Loop
from runtime.rerun_log import RerunLog, RerunOptions, read_series
from runtime.scenarios import hard_braking, pulling_away, scenario_events
from tests.conftest import (
    MODEL_CALLED,
    command_announcing_model_calls,
    env_unmeasured,
    read_until,
    sigint_as_at_a_terminal,
    skip_or_fail_in_ci,
)

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def events_csv(tmp_path):
    return write_tidy([hard_braking(), pulling_away()], tmp_path / "events.csv")


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("cf-runtime: error:")
    return err[0]


# -- checked before the run ---------------------------------------------------------------------
def test_outputs_are_checked_before_anything_runs(tmp_path, events_csv, capsys):
    model = tmp_path / "m.onnx"
    from runtime.controllers.onnx_policy import default_model_path

    model.write_bytes(default_model_path().read_bytes())
    blocker = tmp_path / "a-file"
    blocker.write_text("x")
    cases = [
        (["--json", str(model), "--model", str(model)], "same file as --model"),
        (["--json", str(events_csv)], "same file as --events"),
        (["--rrd", str(events_csv)], "same file as --events"),
        (["--json", str(tmp_path)], "is a folder"),
        (["--rrd", str(blocker / "x.rrd")], "is not a folder"),
        (["--json", str(tmp_path / "same"), "--rrd", str(tmp_path / "same")], "both name"),
    ]
    before = sorted(p.name for p in tmp_path.iterdir())
    model_bytes, events_bytes = model.read_bytes(), events_csv.read_bytes()
    for argv, needle in cases:
        assert main(["--events", str(events_csv), "--no-progress", *argv]) == 2, argv
        line = one_error_line(capsys)
        assert needle in line and argv[0] in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing ran, nothing written
    assert model.read_bytes() == model_bytes and events_csv.read_bytes() == events_bytes


def test_a_fifo_or_device_is_never_replaced(tmp_path, events_csv, capsys):
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    assert main(["--events", str(events_csv), "--no-rerun", "--json", str(fifo)]) == 2
    assert "not a regular file" in one_error_line(capsys)
    assert fifo.is_fifo()


def test_no_write_goes_through_a_symbolic_link(tmp_path, events_csv, capsys):
    victim = tmp_path / "precious.txt"
    victim.write_text("keep me\n")
    for option in ("--rrd", "--json"):
        link = tmp_path / f"link{option}"
        link.symlink_to(victim)
        argv = ["--events", str(events_csv), "--no-progress", option, str(link)]
        assert main(argv if option == "--rrd" else [*argv, "--no-rerun"]) == 2
        assert "symbolic link" in one_error_line(capsys)
        assert link.is_symlink() and victim.read_text() == "keep me\n"


# -- the recording: temporary name, moved into place when complete --------------------------------
def test_the_recording_appears_only_when_complete(tmp_path):
    path = tmp_path / "run.rrd"
    path.write_bytes(b"an older recording")
    log = RerunLog(RerunOptions(rrd_path=path, flush_every=16))
    loop = Loop(make_controller("idm"), log=log)
    with ReplaySource(scenario_events()[0]) as src:
        loop.run(src)
    # mid-run: the old file is untouched; the new one grows under a hidden temporary name
    assert path.read_bytes() == b"an older recording"
    temps = [p for p in tmp_path.iterdir() if p.name.startswith(".run.rrd.") and p.name.endswith(".tmp")]
    assert len(temps) == 1 and temps[0].stat().st_size > 0
    assert log.close() == path
    assert [p.name for p in tmp_path.iterdir()] == ["run.rrd"]
    steps, _ = read_series(path, "supervisor/state")
    assert len(steps) == loop.steps


def test_a_run_that_fails_to_start_leaves_an_older_recording_alone(tmp_path, capsys):
    rrd = tmp_path / "keep.rrd"
    rrd.write_bytes(b"yesterday's run")
    assert main(["--source", "vcan97", "--rrd", str(rrd)]) == 2  # no such SocketCAN channel here
    assert rrd.read_bytes() == b"yesterday's run"
    assert [p.name for p in tmp_path.iterdir()] == ["keep.rrd"]


# -- a full disk ------------------------------------------------------------------------------------
RUN = textwrap.dedent("""
    import resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)   # a write past the limit fails with EFBIG instead
    limit = int(sys.argv[1])
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    from runtime.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def test_a_recording_that_does_not_fit_is_one_line_and_no_file(tmp_path, events_csv):
    """Writes past 64 KiB fail (RLIMIT_FSIZE: EFBIG, the way a full disk fails with ENOSPC)."""
    rrd, out = tmp_path / "big.rrd", tmp_path / "s.json"
    proc = subprocess.run([sys.executable, "-c", RUN, str(64 * 1024), "--events", str(events_csv), "--no-progress",
                           "--rrd", str(rrd), "--json", str(out)], cwd=REPO, capture_output=True, text=True,
                          timeout=120, env=env_unmeasured())
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(err) == 1 and err[0].startswith("cf-runtime: error: --rrd:") and "recording not saved" in err[0], err
    assert not rrd.exists() and not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    summary = json.loads(out.read_text())  # the run's figures are still written, with no recording claimed
    assert summary["rrd"] is None and "File too large" in summary["rrd_error"] and summary["steps"] > 0
    assert "Rerun recording:" not in proc.stdout


@pytest.fixture()
def tiny_tmpfs(tmp_path):
    """A real 64 KiB tmpfs (needs CAP_SYS_ADMIN: root outside a restricted container); else skip, or fail
    under CI=true (.ci/run runs as root)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        skip_or_fail_in_ci("cannot mount a tmpfs here (needs root with CAP_SYS_ADMIN)")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", str(mnt)], check=False)


def test_a_full_disk_is_one_line_and_no_truncated_recording(tiny_tmpfs, events_csv, capsys):
    rrd = tiny_tmpfs / "run.rrd"
    assert main(["--events", str(events_csv), "--no-progress", "--rrd", str(rrd)]) == 2
    line = one_error_line(capsys)
    assert "No space left on device" in line and str(rrd) in line
    assert list(tiny_tmpfs.iterdir()) == []  # neither the truncated file nor its temporary name


def test_a_full_disk_for_the_summary_is_one_line(tiny_tmpfs, events_csv, capsys):
    with open(tiny_tmpfs / "filler", "wb", buffering=0) as f:  # fill it to the last byte
        with pytest.raises(OSError, match="No space left"):
            while True:
                f.write(b"\0" * 1024)
    out = tiny_tmpfs / "summary.json"
    assert main(["--events", str(events_csv), "--no-progress", "--no-rerun", "--json", str(out)]) == 2
    assert "--json" in (line := one_error_line(capsys)) and "No space left on device" in line
    assert sorted(p.name for p in tiny_tmpfs.iterdir()) == ["filler"]


# -- SIGTERM and SIGHUP end a run like Ctrl-C -----------------------------------------------------------
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_finishes_the_summary_and_the_recording(tmp_path, events_csv, sig):
    rrd, out = tmp_path / "run.rrd", tmp_path / "s.json"
    proc = subprocess.Popen([*command_announcing_model_calls("runtime.cli", "run_with_iobinding", 2), "--events",
                             str(events_csv), "--realtime", "--rrd", str(rrd), "--json", str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=sigint_as_at_a_terminal)
    try:
        read_until(proc, proc.stdout, MODEL_CALLED)  # the loop's second step: the first is done
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, err
    s = json.loads(out.read_text())
    assert s["interrupted"] is True and s["interrupted_by"] == sig.name and s["rrd"] == str(rrd)
    assert 0 < s["steps"] < len(hard_braking()) + len(pulling_away()) - 2  # stopped mid-way
    steps, _ = read_series(rrd, "supervisor/state")  # a finished recording, every step in it
    assert len(steps) == s["steps"]
