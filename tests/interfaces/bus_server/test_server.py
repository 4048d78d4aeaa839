"""``cf-bus-server``: CAN frames between websocket clients, and nothing else (no files, no
client-chosen bus configuration or timestamps, loopback unless told otherwise)."""

from __future__ import annotations

import http.client
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from interfaces.bus_server.server import BusServer
from tests.interfaces.can.test_source_two_process import free_port, wait_for_port

BIN = Path(sys.executable).parent


@pytest.fixture
def server():
    srv = BusServer(port=0)
    thread = threading.Thread(target=srv.serve_forever, daemon=True)
    thread.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()
        thread.join(5)


def get(port: int, path: str) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.putrequest("GET", path, skip_host=False)  # the path as it is: no normalisation
    conn.endheaders()
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, body


def test_the_command_serves_no_file_and_listens_on_loopback(tmp_path):
    """A GET whose path climbs out of the web folder (python-can-remote's server returns the
    file) gets 404 and no byte of it."""
    port = free_port()
    proc = subprocess.Popen([str(BIN / "cf-bus-server"), "--port", str(port), "--quiet"], stderr=subprocess.PIPE,
                            text=True)
    try:
        wait_for_port(port, proc)
        secret = Path("/etc/hostname").read_bytes().strip() or b"localhost"
        deep = "/.." * 16 + "/etc/hostname"  # enough to climb out of any site-packages (python -m can_remote serves it)
        for path in ("/../../../../../../../../etc/hostname", deep, "/", "/index.html", "/%2e%2e/%2e%2e/etc/hostname"):
            status, body = get(port, path)
            assert status == 404 and secret not in body, (path, status)
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=10)
    assert f"on ws://127.0.0.1:{port}/" in err


def test_it_binds_to_loopback_unless_told_otherwise(server):
    assert server.server_address[0] == "127.0.0.1"


def test_frames_go_between_clients_stamped_by_the_server_whatever_the_client_asks(server):
    url = server.url
    # a client asking for another interface, another channel and its own timestamps
    with can.Bus(interface="remote", channel=url, preserve_timestamps=True, receive_own_messages=True) as a, \
            can.Bus(interface="remote", channel=url) as b:
        assert "vcan0" in a.channel_info and "Virtual" in a.channel_info
        a.send(can.Message(arbitration_id=0x200, data=bytes(range(8)), is_extended_id=False,
                           timestamp=time.time() + 1000.0))
        msg = b.recv(5)
        assert msg is not None and bytes(msg.data) == bytes(range(8))
        assert abs(msg.timestamp - time.time()) < 5.0  # the server's stamp, not the client's +1000 s
        assert a.recv(0.3) is None  # its own frame does not come back: the client's config was ignored
        fd = can.Message(arbitration_id=0x220, data=bytes(20), is_fd=True, is_extended_id=False)
        a.send(fd)
        got = b.recv(5)
        assert got.is_fd and len(got.data) == 20  # CAN FD frames pass (the authenticated frames)


def test_periodic_tasks_and_other_requests_are_refused(server):
    with can.Bus(interface="remote", channel=server.url) as a, can.Bus(interface="remote", channel=server.url) as b:
        a.send_periodic(can.Message(arbitration_id=0x1, data=b"x", is_extended_id=False), 0.001)
        with pytest.raises(can.CanError, match="CAN frames only"):
            a.recv(2)
        assert b.recv(0.3) is None  # nothing was sent for it
