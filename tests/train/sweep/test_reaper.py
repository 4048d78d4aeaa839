"""train.sweep.reaper: what a driver started ends with it, even when the driver is killed with
SIGKILL; a process that ignores SIGTERM gets SIGKILL; a pid the kernel reused is never signalled.
Real processes throughout (the watchdog cf-sweep starts, sleepers, a child in a session of its own
as Ray's agents are)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

from train.sweep import reaper

DRIVER = """
import signal, subprocess, sys, time
from train.sweep import reaper
reaper.start()
ignores_term = "import signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); print(flush=True); time.sleep(600)"
kids = [subprocess.Popen(["sleep", "600"]),
        subprocess.Popen(["sleep", "600"], start_new_session=True),
        subprocess.Popen(["bash", "-c", "sleep 600 & wait"]),
        subprocess.Popen([sys.executable, "-c", ignores_term], stdout=subprocess.PIPE)]
kids[-1].stdout.readline()  # its SIGTERM handler is in place
time.sleep(1.0)  # two of the watchdog's snapshots
print("ready", flush=True)
time.sleep(600)
"""


def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def test_what_a_sigkilled_driver_started_ends_with_it():
    driver = subprocess.Popen([sys.executable, "-c", DRIVER], stdout=subprocess.PIPE, text=True,
                              start_new_session=True)
    tree: dict[int, int] = {}
    try:
        assert driver.stdout.readline().strip() == "ready"
        tree = reaper.descendants(driver.pid)
        watchdog = [pid for pid in tree if "train.sweep.reaper" in reaper.command_line(pid)]
        left = {pid: started for pid, started in tree.items() if pid not in watchdog}
        assert len(watchdog) == 1 and len(left) >= 5  # 4 children and bash's sleep
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(10)
        # SIGTERM at once, SIGKILL for the one that ignores it GRACE_S later
        assert _wait_until(lambda: not reaper.alive(left), reaper.GRACE_S + 10), reaper.alive(left)
        assert _wait_until(lambda: not reaper.alive({watchdog[0]: tree[watchdog[0]]}), 10)  # and it leaves
    finally:
        driver.kill()
        driver.wait(10)
        reaper.end(tree, grace_s=0.1)  # nothing is left running whatever failed


def test_a_pid_known_by_another_start_time_is_never_signalled():
    sleeper = subprocess.Popen(["sleep", "600"])
    try:
        started = reaper.start_time(sleeper.pid)
        assert started is not None and reaper.alive({sleeper.pid: started}) == {sleeper.pid: started}
        assert reaper.end({sleeper.pid: started + 1}, grace_s=0.1) == {}  # another process by that pid
        assert sleeper.poll() is None
        assert reaper.end({sleeper.pid: started}, grace_s=5) == {sleeper.pid: started}
        assert sleeper.wait(5) == -signal.SIGTERM
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_watchdog_of_a_driver_already_gone_ends_at_once():
    gone = subprocess.Popen(["true"])
    gone.wait()
    assert reaper.watch(gone.pid) == {}
