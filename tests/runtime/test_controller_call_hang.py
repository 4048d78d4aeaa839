"""A controller can never hold the loop: a model that hangs mid-run, where the load-time probe
never looks (``hanging_model`` in conftest: an ONNX ``Loop`` of 1e15 products taken only at
gaps of 10-25 m), run by onnxruntime through ``cf-runtime``.

The loop abandons the call at its deadline and falls back each period (``controller_deadline``)
at 10 Hz; SIGTERM, SIGHUP and SIGINT end the run with its summary, JSON and recording, within
10 periods (1 s of a real-time run), even while the call hangs; a burst of signals loses
nothing. The tests wait on the loop's state (its step count, a call in flight), never on a
fixed sleep.
"""

from __future__ import annotations

import json
import math
import os
import signal
import threading
import time

import pytest

import runtime.loop
from runtime.cli import main
from runtime.data.events import write_tidy

WAIT_S = 120.0
"""Longest a test waits for a state of the run (a loaded machine starts slowly)."""
STOP_PERIODS = 10
"""Periods within which a stop signal must have ended the run: 1 s at 10 Hz."""


@pytest.fixture
def in_band_events(tmp_path, event_from_leader):
    """A 60 s event whose gap stays at 20 m: the hanging model hangs from its first call."""
    path = tmp_path / "band.csv"
    write_tidy([event_from_leader([15.0] * 600, 15.0, 20.0)], path)
    return path


@pytest.fixture
def loops(monkeypatch):
    """The ``runtime.loop.Loop`` objects cf-runtime makes, as it makes them."""
    made: list = []

    class Recorded(runtime.loop.Loop):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(runtime.loop, "Loop", Recorded)
    return made


def _wait(condition, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"the run never reached: {what}")
        time.sleep(0.005)


def _signal_when(loops, ready, signals, gap_s: float = 0.0) -> dict:
    """In a thread: once ``ready(loop)`` holds, send ``signals`` to this process (``gap_s``
    apart); the loop's step count at the first one is recorded."""
    seen: dict = {}

    def watch() -> None:
        _wait(lambda: loops and ready(loops[0]), "the state to signal in")
        seen["steps"] = loops[0].steps
        for i, sig in enumerate(signals):
            if i:
                time.sleep(gap_s)
            os.kill(os.getpid(), sig)

    seen["thread"] = threading.Thread(target=watch, daemon=True)
    seen["thread"].start()
    return seen


def _args(events, hang, tmp_path, *extra):
    return ["--source", "replay", "--events", str(events), "--model", str(hang), "--no-progress",
            "--rrd", str(tmp_path / "run.rrd"), "--json", str(tmp_path / "run.json"), *extra]


def _no_temporary_files(folder) -> bool:
    return not [p for p in folder.iterdir() if p.name.endswith(".tmp")]


def test_realtime_keeps_its_rate_and_falls_back_while_the_model_hangs(tmp_path, hanging_model, in_band_events):
    assert main(_args(in_band_events, hanging_model, tmp_path, "--realtime", "--seconds", "2")) == 0
    s = json.loads((tmp_path / "run.json").read_text())
    # every period sent a command: the fallback, since no call ever answered
    assert s["steps"] == 20 and s["fallback_steps"] == 20 and set(s["interventions"]) == {"controller_deadline"}
    # each period the controller was due either abandoned its call at the 20 ms deadline or found the
    # worker still held by an abandoned one (the first period has no observation yet)
    late = s["interventions"]["controller_deadline"]
    assert late >= 15 and s["controller_abandoned"] >= 1
    assert s["controller_abandoned"] + s["controller_skipped_steps"] == late
    assert s["controller_errors"] == 0 and s["collisions"] == 0 and s["rrd"] == str(tmp_path / "run.rrd")
    assert (tmp_path / "run.rrd").stat().st_size > 0 and _no_temporary_files(tmp_path)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP, signal.SIGINT])
def test_a_stop_signal_ends_a_realtime_run_while_the_call_hangs(tmp_path, hanging_model, in_band_events, loops,
                                                                sig):
    seen = _signal_when(loops, lambda loop: loop.steps >= 3 and loop._call.in_flight, [sig])
    assert main(_args(in_band_events, hanging_model, tmp_path, "--realtime")) == 128 + sig
    s = json.loads((tmp_path / "run.json").read_text())
    assert s["interrupted"] is True and s["interrupted_by"] == sig.name
    assert seen["steps"] <= s["steps"] <= seen["steps"] + STOP_PERIODS
    assert s["fallback_steps"] == s["steps"] and s["rrd"] == str(tmp_path / "run.rrd")
    assert (tmp_path / "run.rrd").stat().st_size > 0 and _no_temporary_files(tmp_path)


def test_sigterm_ends_a_fast_run_stuck_in_a_call_without_a_deadline(tmp_path, hanging_model, in_band_events, loops):
    """As fast as possible there is no deadline: the first call hangs for ever; SIGTERM still ends the run."""
    seen = _signal_when(loops, lambda loop: loop._call.in_flight, [signal.SIGTERM])
    assert main(_args(in_band_events, hanging_model, tmp_path)) == 128 + signal.SIGTERM
    s = json.loads((tmp_path / "run.json").read_text())
    assert s["interrupted_by"] == "SIGTERM" and s["steps"] == seen["steps"] == 0
    assert (tmp_path / "run.rrd").is_file() and _no_temporary_files(tmp_path)


def test_a_burst_of_sigterms_loses_nothing(tmp_path, hanging_model, in_band_events, loops):
    """Five SIGTERMs 10 ms apart: the first stops the run, the rest wait for its results."""
    # cf-runtime restores the handlers it found when it returns: those of the burst that come after
    # that reach this one, not the default action (which would end the test process itself)
    after_return = []
    previous = signal.signal(signal.SIGTERM, lambda *_: after_return.append(1))
    try:
        seen = _signal_when(loops, lambda loop: loop.steps >= 3, [signal.SIGTERM] * 5, gap_s=0.010)
        assert main(_args(in_band_events, hanging_model, tmp_path, "--realtime")) == 128 + signal.SIGTERM
        seen["thread"].join(10)
    finally:
        signal.signal(signal.SIGTERM, previous)
    s = json.loads((tmp_path / "run.json").read_text())
    assert s["interrupted_by"] == "SIGTERM" and all(math.isfinite(s[k]) for k in ("steps", "wall_s"))
    assert (tmp_path / "run.rrd").stat().st_size > 0 and _no_temporary_files(tmp_path)
