"""Shared fixtures. A test whose tools or data are missing (the NGSIM files, the C toolchains,
a tmpfs) skips locally and fails in CI (CI=true, set by .ci/run, which must have provided them):
``skip_or_fail_in_ci``. ``event_from_leader`` builds synthetic events for the controller tests."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

import train  # noqa: F401  (first: MKL's reproducible branch is set before any test's matrix product)
from runtime.data import EventSet, load_events
from runtime.data.ngsim import NGSIM_FILES, default_data_dir, default_event_files

IN_CI = os.environ.get("CI", "").lower() == "true"
"""True under .ci/run: a missing tool or data set is then a failure, never a skip."""


def pytest_configure(config):
    """Under CI: failures, slow tests and a changed checkout said as they happen (tests/ci_watch.py)."""
    if IN_CI:
        from tests import ci_watch

        ci_watch.register(config)


def skip_or_fail_in_ci(reason: str, allow_module_level: bool = False):
    """Skip (locally, where a tool may be absent) or fail (in CI, where .ci/run must provide it)."""
    if IN_CI:
        pytest.fail(f"{reason} (CI=true: .ci/run must provide it)", pytrace=False)
    pytest.skip(reason, allow_module_level=allow_module_level)


def assert_sequences_equal(got, expected, what: str = "entries", shown: int = 5) -> None:
    """``list(got) == list(expected)``; on failure one short message: the lengths, how many entries
    differ and the first ``shown`` of them (index, both values). Not pytest's diff of two long
    lists, which for thousands of entries runs for minutes and looks like a hang."""
    got, expected = list(got), list(expected)
    if got == expected:
        return
    differ = [i for i, (a, b) in enumerate(zip(got, expected)) if a != b]
    first = "; ".join(f"[{i}] {got[i]!r} != {expected[i]!r}" for i in differ[:shown])
    raise AssertionError(f"{what}: {len(differ)} of the first {min(len(got), len(expected))} differ, lengths "
                         f"{len(got)} and {len(expected)}" + (f"; first: {first}" if first else ""))


@pytest.fixture(scope="session")
def ngsim_files():
    files = default_event_files()
    if len(files) < len(NGSIM_FILES):
        skip_or_fail_in_ci(f"NGSIM event files not found in {default_data_dir()} (run `cf-data download`; "
                           "CI links them from ../shared/ngsim)")
    return files


@pytest.fixture(scope="session")
def ngsim_events(ngsim_files) -> EventSet:
    return load_events(ngsim_files)


def _event_from_leader(leader_mps, follower_mps: float, spacing_m: float) -> np.ndarray:
    """An event matrix (spacing_m, follower_speed_mps, relative_speed_mps, leader_speed_mps), one
    row per leader speed in ``leader_mps``; the recorded follower columns are held at their start
    values (a closed-loop rollout uses only the first row and the leader's speeds)."""
    m = np.empty((len(leader_mps), 4))
    m[:, 0] = spacing_m
    m[:, 1] = follower_mps
    m[:, 3] = leader_mps
    m[:, 2] = m[:, 3] - m[:, 1]
    return m


@pytest.fixture
def event_from_leader():
    """``event_from_leader(leader_mps, follower_mps, spacing_m)`` -> an event matrix (a fixture, so
    test modules share it without importing each other)."""
    return _event_from_leader


def _loop_model(path, trip_nodes: list, trip_inits: list):
    """A model that meets the runtime's contract (output 0 m/s^2, the shipped model's metadata)
    after an ONNX ``Loop`` of 16x16 matrix products (~2 us each), as many as the int64 scalar
    ``trips`` that ``trip_nodes`` compute (from the input ``state`` and ``trip_inits``)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    from runtime.controllers.onnx_policy import INPUT_NAME, OUTPUT_NAME, OnnxPolicy, default_model_path

    f32 = TensorProto.FLOAT
    body = helper.make_graph(
        [helper.make_node("MatMul", ["acc_in", "w_loop"], ["acc_out"]), helper.make_node("Identity", ["c_in"], ["c_out"])],
        "spin", [helper.make_tensor_value_info("i", TensorProto.INT64, []),
                 helper.make_tensor_value_info("c_in", TensorProto.BOOL, []),
                 helper.make_tensor_value_info("acc_in", f32, [16, 16])],
        [helper.make_tensor_value_info("c_out", TensorProto.BOOL, []), helper.make_tensor_value_info("acc_out", f32, [16, 16])],
        initializer=[numpy_helper.from_array(np.eye(16, dtype=np.float32) * 0.5, "w_loop")])
    inits = [*trip_inits, numpy_helper.from_array(np.array(True), "go"),
             numpy_helper.from_array(np.ones((16, 16), np.float32), "acc0"),
             numpy_helper.from_array(np.zeros((3, 1), np.float32), "w"), numpy_helper.from_array(np.float32(0.0), "zero")]
    nodes = [*trip_nodes, helper.make_node("Loop", ["trips", "go", "acc0"], ["acc"], body=body),
             helper.make_node("ReduceSum", ["acc"], ["total"], keepdims=0),
             helper.make_node("Mul", ["total", "zero"], ["nothing"]),
             helper.make_node("MatMul", [INPUT_NAME, "w"], ["y"]),
             helper.make_node("Add", ["y", "nothing"], [OUTPUT_NAME])]
    graph = helper.make_graph(nodes, "g", [helper.make_tensor_value_info(INPUT_NAME, f32, ["N", 3])],
                              [helper.make_tensor_value_info(OUTPUT_NAME, f32, ["N", 1])], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    helper.set_model_props(model, OnnxPolicy(default_model_path()).metadata)
    onnx.checker.check_model(model, full_check=True)
    path.write_bytes(model.SerializeToString())
    return path


def _spinning_model(path, iterations: int):
    """``iterations`` Loop steps per call: 1e4 is a ~20 ms call and 2**62 a call that never ends."""
    from onnx import numpy_helper

    return _loop_model(path, [], [numpy_helper.from_array(np.array(iterations, np.int64), "trips")])


HANG_BAND_M = (10.0, 25.0)
"""The gaps at which ``hanging_model`` never answers: none of the load-time probe's states
(a batch whose largest gap is 1000 m) is in it, and every car-following event passes it."""
HANG_ITERATIONS = 10**15
"""~60 years of 16x16 matrix products."""


def _hanging_model(path):
    """``HANG_ITERATIONS`` Loop steps when the batch's largest gap lies strictly within
    ``HANG_BAND_M``, none otherwise: it passes the load-time probe and hangs mid-run."""
    from onnx import helper, numpy_helper

    from runtime.controllers.onnx_policy import INPUT_NAME

    lo, hi = HANG_BAND_M
    inits = [numpy_helper.from_array(np.array([0], np.int64), "col_gap"),
             numpy_helper.from_array(np.float32(lo), "lo"), numpy_helper.from_array(np.float32(hi), "hi"),
             numpy_helper.from_array(np.array(HANG_ITERATIONS, np.int64), "many"),
             numpy_helper.from_array(np.array(0, np.int64), "none")]
    nodes = [helper.make_node("Gather", [INPUT_NAME, "col_gap"], ["gaps"], axis=1),
             helper.make_node("ReduceMax", ["gaps"], ["gap"], keepdims=0),
             helper.make_node("Greater", ["gap", "lo"], ["above"]),
             helper.make_node("Less", ["gap", "hi"], ["below"]),
             helper.make_node("And", ["above", "below"], ["in_band"]),
             helper.make_node("Where", ["in_band", "many", "none"], ["trips"])]
    return _loop_model(path, nodes, inits)


@pytest.fixture
def hanging_model(tmp_path):
    """The path of a model that passes the load-time probe and never answers at a gap within
    ``HANG_BAND_M`` (10-25 m)."""
    return _hanging_model(tmp_path / "hang.onnx")


@pytest.fixture
def spinning_model(tmp_path):
    """``spinning_model(iterations)`` -> the path of a contract-abiding model that spends
    ``iterations`` Loop steps per call (a slow or a never-ending controller)."""
    return lambda iterations: _spinning_model(tmp_path / f"spin{iterations}.onnx", iterations)


def _wait_for_stop_handlers(pid: int, timeout_s: float = 60.0) -> None:
    """Until process ``pid`` catches SIGTERM and SIGHUP (``runtime.common.os_signals.stop_on_signals`` is
    on): bits 15 and 1 of SigCgt in /proc/PID/status."""
    import signal
    import time
    from pathlib import Path

    want = (1 << (signal.SIGTERM - 1)) | (1 << (signal.SIGHUP - 1))
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("SigCgt:") and int(line.split()[1], 16) & want == want:
                return
        time.sleep(0.05)
    raise AssertionError(f"process {pid} never installed its SIGTERM/SIGHUP handlers")


MODEL_CALLED = b"cf-test: the model is computing"
"""What ``command_announcing_model_calls`` prints when the announced call begins."""

_ANNOUNCE = """
import runpy, sys
import onnxruntime
method, nth = sys.argv.pop(1), int(sys.argv.pop(1))
real, calls = getattr(onnxruntime.InferenceSession, method), [0]
def announced(self, *args, **kwargs):
    calls[0] += 1
    if calls[0] == nth:
        print({marker!r}, flush=True)
    return real(self, *args, **kwargs)
setattr(onnxruntime.InferenceSession, method, announced)
runpy.run_module(sys.argv.pop(1), run_name="__main__", alter_sys=True)
""".format(marker=MODEL_CALLED.decode())


def command_announcing_model_calls(module: str, method: str, nth: int) -> list[str]:
    """argv of ``python -m module``, unchanged but for one line on stdout, ``MODEL_CALLED``, as its
    ``nth`` call of onnxruntime's ``InferenceSession.<method>`` begins: the probe at load ("run", 1),
    or the loop's second controller step ("run_with_iobinding", 2). A test waits for that state
    (``read_until``) instead of sleeping for a time meant to land there."""
    return [sys.executable, "-c", _ANNOUNCE, method, str(nth), module]


def read_until(proc, stream, marker: bytes, timeout_s: float = 120.0) -> bytes:
    """What ``proc`` wrote on ``stream`` (its pipe) up to ``marker``. Fails once ``timeout_s`` has passed
    or the pipe closed without it (the process ended)."""
    import select
    import time

    seen, fd = b"", stream.fileno()
    deadline = time.monotonic() + timeout_s
    while marker not in seen:
        left = deadline - time.monotonic()
        assert left > 0, f"no {marker!r} within {timeout_s} s: {seen[-2000:]!r}"
        if select.select([fd], [], [], left)[0]:
            chunk = os.read(fd, 4096)
            assert chunk, f"the pipe closed before {marker!r} (exit {proc.poll()}): {seen[-2000:]!r}"
            seen += chunk
    return seen


@pytest.fixture
def wait_for_stop_handlers():
    """``wait_for_stop_handlers(pid)``: returns once the command's stop-signal handlers are in place."""
    return _wait_for_stop_handlers


class FakeClock:
    """A wall clock that moves only when slept on (or when a test moves it): the loop's timing
    with no real time passing."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.t += s


@pytest.fixture
def fake_clock():
    """``fake_clock()`` -> a new :class:`FakeClock` (pass it as ``clock=`` and its ``sleep`` as ``sleep=``)."""
    return FakeClock


def sigint_as_at_a_terminal() -> None:
    """``preexec_fn`` for a command a test interrupts with SIGINT: SIGINT back to its default.

    A shell starts background jobs with SIGINT ignored (and ``make test &`` or a CI runner may
    do so); a child inherits that, and Python then installs no KeyboardInterrupt handler, so
    the test's Ctrl-C would be ignored. At a terminal, Ctrl-C reaches the command."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


COVERAGE_START_VARIABLES = ("COVERAGE_PROCESS_START", "COVERAGE_PROCESS_CONFIG")
"""What makes a Python child measure itself under ``make test`` (``patch = ["subprocess"]``)."""


def env_unmeasured() -> dict[str, str]:
    """The environment for a child that coverage must not measure: one run under a file-size limit
    (RLIMIT_FSIZE) below the size of coverage's data file, which it writes at exit, could not save
    it, and would print coverage's traceback beside the one line the test reads."""
    return {k: v for k, v in os.environ.items() if k not in COVERAGE_START_VARIABLES}


@pytest.fixture(scope="session")
def need_tools():
    """``need_tools("qemu-system-arm", ...)``: skip (one line) without the tools, fail under CI=true,
    where .ci/run must have installed them."""
    import shutil

    def check(*tools: str) -> None:
        missing = [t for t in tools if shutil.which(t) is None]
        if missing:
            msg = f"not installed: {', '.join(missing)} (bash .ci/run installs them)"
            if os.environ.get("CI", "").lower() == "true":
                pytest.fail(msg)
            pytest.skip(msg)

    return check
