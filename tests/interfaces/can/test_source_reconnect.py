"""The bus server goes away in the middle of a run: the CAN source reports the bus fault (the
loop falls back), reopens the bus in the background with backoff when the server returns, and
the run still ends with its summary and --json, the error in it, and no traceback at exit."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import can

from interfaces.can.codec import SENSOR_FRAME_ID, default_codec
from interfaces.can.endpoint import shutdown_quietly
from interfaces.can.source import CanSource
from tests.interfaces.can.test_source_two_process import free_port, wait_for_port

BIN = Path(sys.executable).parent
WAIT_S = 20.0


def start_server(port: int, log: Path) -> subprocess.Popen:
    proc = subprocess.Popen([str(BIN / "cf-bus-server"), "--port", str(port)], stdout=log.open("a"),
                            stderr=subprocess.STDOUT)
    wait_for_port(port, proc)
    return proc


def frame(counter: int) -> can.Message:
    data = default_codec().encode("CF_SENSOR", counter, gap_m=30.0, ego_speed_mps=10.0, rel_speed_mps=0.0,
                                  lead_valid=True)
    return can.Message(arbitration_id=SENSOR_FRAME_ID, is_extended_id=False, data=data)


def test_the_source_falls_back_then_reconnects_when_the_server_returns(tmp_path, capfd):
    port = free_port()
    url = f"ws://127.0.0.1:{port}/"
    server = start_server(port, tmp_path / "server.log")
    try:
        src = CanSource(url, "remote")
        vehicle = can.Bus(interface="remote", channel=url)
        for k in range(3):
            vehicle.send(frame(k))
            time.sleep(0.05)
            assert src.read().fresh
        server.kill()
        server.wait(10)
        faults = []
        for _ in range(5):
            time.sleep(0.1)
            faults.append(src.read().fault)
        assert set(faults) == {"bus"}  # never raises; the loop falls back on it
        assert "WebsocketClosed" in src.summary()["bus_error"]
        shutdown_quietly(vehicle)
        server = start_server(port, tmp_path / "server.log")
        vehicle = can.Bus(interface="remote", channel=url)
        fresh, k, t_end = False, 3, time.monotonic() + WAIT_S
        while not fresh and time.monotonic() < t_end:
            vehicle.send(frame(k))
            k += 1
            time.sleep(0.1)
            fresh = src.read().fresh
        s = src.summary()
        assert fresh and s["bus_reconnects"] == 1 and s["bus_down_periods"] >= 4
        src.close()
        src.close()
        vehicle.shutdown()
    finally:
        server.kill()
        server.wait(10)
    import gc

    gc.collect()
    assert "Exception ignored" not in capfd.readouterr().err


def test_a_run_whose_bus_server_dies_still_ends_with_its_summary(tmp_path):
    """The bus server killed while cf-runtime runs, then started again. Exit 0, the
    summary printed and written, the bus error in it, a reconnect, no traceback."""
    port = free_port()
    url = f"ws://127.0.0.1:{port}/"
    log = tmp_path / "server.log"
    server = start_server(port, log)
    out = tmp_path / "OUT.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    runtime = subprocess.Popen([str(BIN / "cf-runtime"), "--source", url, "--can-interface", "remote", "--seconds",
                                "12", "--no-rerun", "--controller", "idm", "--json", str(out)],
                               cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        t_end = time.monotonic() + 60
        while "connected" not in log.read_text() and time.monotonic() < t_end and runtime.poll() is None:
            time.sleep(0.05)  # the runtime is on the bus
        time.sleep(1.0)
        server.kill()
        server.wait(10)
        time.sleep(1.0)
        server = start_server(port, log)
        stdout, stderr = runtime.communicate(timeout=120)
    finally:
        runtime.kill()
        server.kill()
        server.wait(10)
    assert runtime.returncode == 0, stderr
    assert "Traceback" not in stderr and "Exception ignored" not in stderr, stderr
    assert "collisions" in stdout and "steps 120" in stdout and "CAN bus error: WebsocketClosed" in stdout
    s = json.loads(out.read_text())
    assert s["steps"] == 120 and "bus" in s["interventions"], s
    assert s["can"]["bus_error"] and s["can"]["bus_reconnects"] == 1 and s["can"]["bus_down_periods"] >= 5, s["can"]
