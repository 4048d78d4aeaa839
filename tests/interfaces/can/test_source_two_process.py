"""A real two-process CAN bus without a kernel vcan: the project's bus server (``cf-bus-server``,
python-can-remote's websocket protocol, frames only) on a free loopback port, ``cf-vehicle-sim``
in one OS process and ``cf-runtime`` in another, both with ``--can-interface remote`` and the
server's URL as the channel — the commands of the README's demo, run as they are typed."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import sigint_as_at_a_terminal

BIN = Path(sys.executable).parent
RUNTIME_SECONDS = 10


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if proc.poll() is not None:
            raise RuntimeError(f"the bus server exited with {proc.returncode}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"no bus server on 127.0.0.1:{port}")


def wait_for_line(proc: subprocess.Popen, text: str, timeout_s: float = 60.0) -> str:
    """The first line of ``proc``'s stderr holding ``text`` (a process that says it is on the bus):
    a loaded machine takes seconds to start a Python process, and a run started before its peer
    is on the bus counts those seconds as stale periods."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        line = proc.stderr.readline()
        if text in line:
            return line
        assert line or proc.poll() is None, f"exited with {proc.returncode} before saying {text!r}"
    raise TimeoutError(f"no line with {text!r} in {timeout_s} s")


@pytest.fixture
def bus_server(tmp_path):
    """``cf-bus-server --port PORT``; yields the channel URL."""
    port = free_port()
    log = (tmp_path / "server.log").open("w")
    proc = subprocess.Popen([str(BIN / "cf-bus-server"), "--port", str(port)], stdout=log, stderr=subprocess.STDOUT)
    try:
        wait_for_port(port, proc)
        yield f"ws://127.0.0.1:{port}/"
    finally:
        proc.terminate()
        proc.wait(10)
        log.close()


def test_vehicle_sim_and_runtime_in_two_processes_over_the_remote_bus(bus_server, tmp_path):
    url = bus_server
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sim_json, out_json = tmp_path / "sim.json", tmp_path / "OUT.json"
    sim = subprocess.Popen([str(BIN / "cf-vehicle-sim"), "--can-interface", "remote", "--channel", url,
                            "--event", "3", "--quiet", "--json", str(sim_json)],
                           cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           preexec_fn=sigint_as_at_a_terminal)
    try:
        on_bus = wait_for_line(sim, " on remote:")
        runtime = subprocess.run([str(BIN / "cf-runtime"), "--source", url, "--can-interface", "remote",
                                  "--seconds", str(RUNTIME_SECONDS), "--json", str(out_json)],
                                 cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    finally:
        sim.send_signal(signal.SIGINT)  # Ctrl-C: the sim stops and writes its summary
        sim_out, sim_err = sim.communicate(timeout=30)
    assert runtime.returncode == 0, runtime.stderr
    assert sim.returncode == 0, sim_err
    s = json.loads(out_json.read_text())
    steps = RUNTIME_SECONDS * 10
    assert s["steps"] == steps and s["pacing"] == "realtime" and s["collisions"] == 0
    can_counts = s["can"]
    # the vehicle's frames reached the runtime across the two processes, fresh, none lost. A
    # loaded machine stalls a process now and then: the sender then catches up with two frames
    # in one period, which the receiver refuses as two senders' (a fault, never fresh data)
    counts = {k: v for k, v in can_counts.items() if v}
    stalls = s["interventions"].get("two_senders", 0) + s["interventions"].get("stale_age", 0)
    assert can_counts["rx_accepted"] >= steps - 3 - 3 * stalls and can_counts["rx_frames_lost"] == 0, counts
    assert can_counts["rx_crc"] == can_counts["rx_replayed"] == can_counts["rx_impossible_loss"] == 0, counts
    assert can_counts["rx_max_accepted_age_ms"] < 100.0 and can_counts["tx_frames"] == steps
    # at most the first read before the first frame; a loaded machine may add a late controller call
    assert set(s["interventions"]) <= {"stale", "controller_deadline", "two_senders", "stale_age"}, s["interventions"]
    assert s["interventions"].get("stale", 0) <= 3 + stalls and stalls <= 20, (s["interventions"], counts)
    v = json.loads(sim_json.read_text())
    # and the runtime's commands moved the vehicle (a stalled runtime catches up with commands
    # close together, which the vehicle refuses the same way)
    late = v["commands"]["two_senders"] + v["commands"]["aged"]
    assert v["interrupted"] and v["commands"]["accepted"] >= steps - 3 - late and v["commands"]["crc"] == 0, v
    assert late <= 25, v["commands"]
    assert v["moved_steps"] >= steps - 5 and v["collisions"] == 0
    assert "on remote:ws://127.0.0.1:" in on_bus


@pytest.mark.parametrize("authenticated", [False, True], ids=["plain", "authenticated"])
def test_the_piggyback_attack_across_processes(bus_server, tmp_path, authenticated):
    """A fourth process copies every sensor frame as it passes, counter one ahead and gap 200 m.
    Authenticated (--can-key on both ends): every forged frame refused, the real ones taken, no
    collision. Plain: every forged frame a two-senders fault in the period it came, and the
    vehicle, braked by the fallback, does not collide either."""
    from interfaces.can.secoc import write_new_key

    url = bus_server
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    key = ["--can-key", str(write_new_key(tmp_path / "can.key"))] if authenticated else []
    sim_json, out_json, attack_json = tmp_path / "sim.json", tmp_path / "OUT.json", tmp_path / "attack.json"
    sim = subprocess.Popen([str(BIN / "cf-vehicle-sim"), "--can-interface", "remote", "--channel", url, "--event", "3",
                            "--quiet", "--json", str(sim_json), *key], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True, preexec_fn=sigint_as_at_a_terminal)
    attacker = subprocess.Popen([str(BIN / "cf-bench"), "can-attacks", "--piggyback-client", url, "--seconds", "600",
                                 "--json", str(attack_json)], cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, preexec_fn=sigint_as_at_a_terminal)
    try:
        wait_for_line(sim, " on remote:")
        wait_for_line(attacker, "on the bus")
        runtime = subprocess.run([str(BIN / "cf-runtime"), "--source", url, "--can-interface", "remote", "--seconds",
                                  str(RUNTIME_SECONDS), "--json", str(out_json), "--no-rerun", *key],
                                 cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    finally:
        for proc in (attacker, sim):
            proc.send_signal(signal.SIGINT)
        try:
            attacker.communicate(timeout=30)
            _, sim_err = sim.communicate(timeout=30)
        finally:  # never left running (the attacker would flood the next test's bus for 600 s)
            for proc in (attacker, sim):
                proc.kill()
    assert runtime.returncode == 0, runtime.stderr
    s, v = json.loads(out_json.read_text()), json.loads(sim_json.read_text())
    forged = json.loads(attack_json.read_text())["forged_frames"]
    steps = RUNTIME_SECONDS * 10
    can_counts = s["can"]
    assert forged >= steps - 10, forged  # the attacker copied every sensor frame (from before the runtime started)
    assert v["collisions"] == 0 and v["min_gap_m"] > 0 and s["collisions"] == 0
    if authenticated:
        # every forged frame was checked and refused; every accepted frame carried the key's MAC. A
        # genuine frame that the loaded machine delivered in its neighbour's period is still a
        # two-senders period (docs/can.md: a sender catching up looks like two): a few, never most
        assert can_counts["rx_auth"] >= steps - 10 and can_counts["rx_two_senders"] <= 10, can_counts
        assert can_counts["rx_accepted"] >= steps - 20, can_counts
        assert s["interventions"].get("two_senders", 0) <= 10, s["interventions"]
    else:
        # each forged frame was caught in its own period, as a second sender's frame
        caught = can_counts["rx_two_senders"] + can_counts["rx_replayed"]
        assert caught >= steps - 10, can_counts
        assert s["interventions"].get("two_senders", 0) + s["interventions"].get("replayed", 0) >= 1
        assert s["fallback_steps"] >= steps - 20
