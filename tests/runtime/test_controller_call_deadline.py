"""The controller has a deadline: a late call falls back instead of delaying the command.

A call over its budget makes that period fall back (``controller_deadline``); a model whose
load-time probe would never end is stopped by a timeout and by Ctrl-C/SIGTERM; a model's
control period is bounded. The slow and never-ending models are real ONNX models (an ONNX
``Loop``, ``spinning_model`` in conftest) run by onnxruntime.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from interfaces.replay import ReplaySource
from runtime.cli import main
from runtime.contracts import ControllerBase, ControllerState
from runtime.controllers import make_controller
from runtime.controllers.onnx_policy import OnnxPolicy, PolicyLoadError
from runtime.loop import CONTROLLER_BUDGET_S, Loop
from runtime.scenarios import hard_braking
from tests.conftest import MODEL_CALLED, command_announcing_model_calls, read_until, sigint_as_at_a_terminal

REPO = Path(__file__).resolve().parents[2]
FOREVER = 2**62
"""Loop iterations of a model that never answers (~300 years at 2 us each)."""


class SometimesLate(ControllerBase):
    """IDM whose every 4th call takes 30 ms of (fake) wall time: over the 20 ms default budget."""

    name = "sometimes-late"

    def __init__(self, clock) -> None:
        self.clock = clock
        self.idm = make_controller("idm")
        self.calls = 0

    def act_one(self, gap, v, rel):
        self.calls += 1
        if self.calls % 4 == 0:
            self.clock.t += 0.030
        return self.idm.act_one(gap, v, rel)


def test_a_late_call_falls_back_that_period_in_real_time(fake_clock):
    clk = fake_clock()
    loop = Loop(SometimesLate(clk), realtime=True, clock=clk, sleep=clk.sleep, keep_commands=True)
    with ReplaySource(hard_braking()) as src:
        loop.run(src, max_steps=60)
    s = loop.summary()
    late = s["interventions"].get("controller_deadline", 0)
    assert late >= 5 and s["fallback_steps"] >= late
    assert s["controller_budget_ms"] == pytest.approx(CONTROLLER_BUDGET_S * 1e3)
    assert all(math.isfinite(c) and -3 <= c <= 3 for c in loop.commands)
    # a late period's command is the fallback ramp, never the late controller's
    assert any(state == ControllerState.FALLBACK for state in loop.states)


def test_as_fast_as_possible_there_is_no_wall_clock_deadline_unless_given(fake_clock):
    clk = fake_clock()
    fast = Loop(SometimesLate(clk), clock=clk, sleep=clk.sleep)
    with ReplaySource(hard_braking()) as src:
        fast.run(src, max_steps=60)
    assert "controller_deadline" not in fast.summary()["interventions"]
    assert fast.summary()["controller_budget_ms"] is None
    clk2 = fake_clock()
    given = Loop(SometimesLate(clk2), clock=clk2, sleep=clk2.sleep, controller_budget_s=0.02)
    with ReplaySource(hard_braking()) as src:
        given.run(src, max_steps=60)
    assert given.summary()["interventions"]["controller_deadline"] >= 5


def test_cf_runtime_budget_option_with_a_really_slow_model(tmp_path, spinning_model):
    slow = spinning_model(10_000)  # ~20 ms per call on this machine's CPU, far over 1 ms
    out = tmp_path / "s.json"
    assert main(["--source", "replay", "--controller-budget-ms", "1", "--model", str(slow), "--seconds", "2",
                 "--no-rerun", "--no-progress", "--json", str(out)]) == 0
    s = json.loads(out.read_text())
    assert s["controller_budget_ms"] == 1.0
    # every call was abandoned at its 1 ms deadline, and while an abandoned call still held the worker the
    # periods did not call: the controller never acts; the rest are the recovery frames
    assert s["controller_abandoned"] >= 1 and s["controller_abandoned"] + s["controller_skipped_steps"] >= 5
    assert s["interventions"]["controller_deadline"] >= 5 and s["fallback_steps"] == s["steps"]


@pytest.mark.parametrize("value", ["0", "-5", "nan"])
def test_bad_budget_is_one_line(capsys, value):
    assert main(["--source", "replay", "--controller-budget-ms", value, "--no-rerun"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--controller-budget-ms" in err[0]


def test_a_probe_that_never_ends_is_stopped_by_its_timeout(spinning_model):
    forever = spinning_model(FOREVER)
    t0 = time.perf_counter()
    with pytest.raises(PolicyLoadError, match="did not finish a probe batch of 8 states within 0.5 s"):
        OnnxPolicy(forever, probe_timeout_s=0.5)
    assert time.perf_counter() - t0 < 4.0  # the timeout plus the stop grace, not forever
    assert OnnxPolicy(spinning_model(10)).act_one(20.0, 10.0, 0.0) == 0.0  # a short Loop is fine


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_and_sigterm_stop_a_probe_that_never_ends(spinning_model, wait_for_stop_handlers, sig):
    forever = spinning_model(FOREVER)
    proc = subprocess.Popen([*command_announcing_model_calls("runtime.cli", "run", 1), "--source", "replay",
                             "--no-rerun", "--model", str(forever)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            preexec_fn=sigint_as_at_a_terminal)
    try:
        wait_for_stop_handlers(proc.pid)
        read_until(proc, proc.stdout, MODEL_CALLED)  # the probe has begun (its timeout is 5 s)
        assert proc.poll() is None
        proc.send_signal(sig)
        # Ended by the signal, not by the probe's 5 s timeout (that exits 2 with its own line).
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "interrupted" in lines[0] and sig.name in lines[0]


def test_cf_runtime_refuses_a_never_ending_model_in_one_line(capsys, spinning_model, monkeypatch):
    import runtime.controllers.onnx_policy as onnx_policy

    monkeypatch.setattr(onnx_policy, "PROBE_TIMEOUT_S", 0.5)
    assert main(["--source", "replay", "--no-rerun", "--model", str(spinning_model(FOREVER))]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cf-runtime: error: --model:") and "probe" in err[0]


@pytest.mark.parametrize("dt", ["inf", "1e-6", "3600"])
def test_cf_runtime_refuses_an_unbounded_control_period(tmp_path, capsys, dt):
    import onnx

    from runtime.controllers.onnx_policy import default_model_path

    model = onnx.load(str(default_model_path()))
    for prop in model.metadata_props:
        if prop.key == "dt_s":
            prop.value = dt
    path = tmp_path / "dt.onnx"
    path.write_bytes(model.SerializeToString())
    assert main(["--source", "replay", "--no-rerun", "--model", str(path), "--seconds", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dt_s" in err[0] and "0.001" in err[0]

