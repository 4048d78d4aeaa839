"""A pytest plugin for CI runs (CI=true; conftest loads it): what a run cut off by CI's time limit
still tells.

CI keeps only part of a run's output, and a run that CI stops at its time limit never reaches
pytest's summary. So, as they happen, on lines of their own:

* every failure or error, with its node id, phase and the exception's one-line message;
* every test that took longer than ``SLOW_TEST_S``, with its time;
* the first test after which the shared state that later tests read is gone or changed: the
  working folder, the checkout's files the suite reads by path (README, the shipped model), the
  NGSIM files, the standard streams. One such change fails every later test that reads it, and
  the line names the test to look at instead of the hundred that follow.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

SLOW_TEST_S = 60.0
ROOT = Path(__file__).resolve().parents[1]


def _snapshot(data_files: list[Path]) -> dict[str, object]:
    """What later tests rely on, as comparable values (a missing file or stream says why)."""
    def stat(path: Path):
        try:
            st = path.stat()
        except OSError as exc:
            return f"missing ({exc.strerror})"
        return (st.st_size, st.st_mtime_ns, st.st_mode)

    try:
        cwd: object = os.getcwd()
    except OSError as exc:
        cwd = f"gone ({exc.strerror})"
    state = {"working folder": cwd}
    for path in [ROOT / "README.md", ROOT / "runtime" / "assets" / "ddpg_default.onnx", *data_files]:
        state[str(path.relative_to(ROOT) if path.is_relative_to(ROOT) else path)] = stat(path)
    for fd, name in ((0, "stdin"), (1, "stdout"), (2, "stderr")):
        try:
            state[name] = os.fstat(fd).st_ino
        except OSError as exc:
            state[name] = f"closed ({exc.strerror})"
    return state


class CiWatch:
    def __init__(self, config: pytest.Config) -> None:
        from runtime.data.ngsim import default_event_files

        self.config = config
        self.data_files = default_event_files()
        self.state = _snapshot(self.data_files)
        self.started: dict[str, float] = {}

    def _say(self, line: str) -> None:
        reporter = self.config.pluginmanager.get_plugin("terminalreporter")
        if reporter is not None:
            reporter.write_line(line)

    @pytest.hookimpl(tryfirst=True)
    def pytest_runtest_logstart(self, nodeid: str, location) -> None:
        self.started[nodeid] = time.monotonic()

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        if report.failed:
            crash = getattr(report.longrepr, "reprcrash", None)
            message = crash.message if crash is not None else str(report.longrepr).strip().splitlines()[-1:]
            first = str(message).strip().splitlines()[0][:300] if str(message).strip() else ""
            self._say(f"\nFAILED {report.nodeid} ({report.when}): {first}")

    def pytest_runtest_logfinish(self, nodeid: str, location) -> None:
        took_s = time.monotonic() - self.started.pop(nodeid, time.monotonic())
        if took_s > SLOW_TEST_S:
            self._say(f"\nSLOW {nodeid}: {took_s:.0f} s")
        now = _snapshot(self.data_files)
        changed = [f"{k}: {self.state[k]} -> {v}" for k, v in now.items() if self.state.get(k) != v]
        if changed:
            self._say(f"\nCHANGED after {nodeid}: " + "; ".join(changed))
            self.state = now


def register(config: pytest.Config) -> None:
    config.pluginmanager.register(CiWatch(config), "ci_watch")
