"""A sweep's local Ray ends with its driver, even a driver killed with SIGKILL.

Ray's own reaper ends the processes ``ray.init`` started when the driver goes, but the dashboard
and runtime-env agents that the raylet starts notice its end only by their own polling: after a
``kill -9`` of cf-sweep's driver they stayed about 60 s (measured here, the tiny sweep). So
cf-sweep starts this watchdog before Ray, in a session of its own (a Ctrl-C to the terminal's
process group does not reach it; the driver's own handling does). It waits on a pidfd of the
driver and notes the driver's descendants every ``SNAPSHOT_S``; once the driver is gone it ends
those it noted and their descendants: SIGTERM, then SIGKILL after ``GRACE_S``. A process is known
by its pid and its start time, so a pid the kernel gave to another process since is never
signalled. On a normal end the driver has shut Ray down already and the watchdog finds nothing.

Run as ``python -m train.sweep.reaper DRIVER_PID`` (``start`` does that); Linux only (/proc, pidfd).
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

SNAPSHOT_S = 0.5
"""How often the watchdog notes the driver's descendants while the driver lives."""
GRACE_S = 5.0
"""How long the processes left behind get between SIGTERM and SIGKILL."""

Identity = int
"""A process's start time in clock ticks since boot (/proc/PID/stat field 22): with its pid, who it is."""


def _stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (which may hold spaces), or None if gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    return text.rsplit(")", 1)[1].split()


def command_line(pid: int) -> str:
    """The command line of process ``pid`` (its arguments joined by spaces), "" if gone."""
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def start_time(pid: int) -> Identity | None:
    """When process ``pid`` started, or None if there is no such process."""
    fields = _stat(pid)
    return int(fields[19]) if fields else None


def descendants(root: int) -> dict[int, Identity]:
    """Every live process below ``root`` in the process tree, as {pid: start time} (one pass over /proc)."""
    children: dict[int, list[tuple[int, Identity]]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (fields := _stat(int(entry))) is not None:
            children.setdefault(int(fields[1]), []).append((int(entry), int(fields[19])))
    found: dict[int, Identity] = {}
    stack = list(children.get(root, []))
    while stack:
        pid, started = stack.pop()
        if pid not in found:
            found[pid] = started
            stack.extend(children.get(pid, []))
    return found


def alive(known: dict[int, Identity]) -> dict[int, Identity]:
    """Those of ``known`` that still run as the same process (not a zombie)."""
    return {pid: started for pid, started in known.items()
            if (fields := _stat(pid)) is not None and int(fields[19]) == started and fields[0] != "Z"}


def end(known: dict[int, Identity], grace_s: float = GRACE_S) -> dict[int, Identity]:
    """SIGTERM each process of ``known`` still alive as itself, SIGKILL those left after ``grace_s``;
    returns those that were signalled."""
    targets = alive(known)
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in alive(targets):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + grace_s
        while alive(targets) and time.monotonic() < deadline:
            time.sleep(0.05)
        if not alive(targets):
            break
    return targets


def watch(driver_pid: int, snapshot_s: float = SNAPSHOT_S) -> dict[int, Identity]:
    """Until ``driver_pid`` ends; then end what it left behind (returned)."""
    try:
        driver = os.pidfd_open(driver_pid)
    except ProcessLookupError:
        return {}
    me = os.getpid()
    known: dict[int, Identity] = {}
    while True:
        known.update(descendants(driver_pid))
        known.pop(me, None)
        if select.select([driver], [], [], snapshot_s)[0]:
            break
    os.close(driver)
    left = alive(known)
    for pid in list(left):  # what they started since the last snapshot
        left.update(descendants(pid))
    left.pop(me, None)
    return end(left)


def start(driver_pid: int | None = None) -> subprocess.Popen:
    """The watchdog of ``driver_pid`` (this process by default), in a session of its own."""
    return subprocess.Popen([sys.executable, "-m", "train.sweep.reaper", str(driver_pid or os.getpid())],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)


if __name__ == "__main__":
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the driver's Ctrl-C is the driver's to handle
    watch(int(sys.argv[1]))
