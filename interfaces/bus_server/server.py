"""``cf-bus-server``: a CAN bus shared between processes over websockets, and nothing else.

python-can-remote's server (``python -m can_remote``) is the transport of ``--can-interface
remote``: each client opens a websocket and the server relays its frames to every other
client. Its server also serves any file of the machine over plain HTTP (the path of a GET is
joined to its web folder unchecked: ``/../../etc/hostname`` works), listens on every interface
unless told otherwise, opens a python-can bus with whatever configuration the client sends
(any interface, any channel, ``preserve_timestamps`` so that the client chooses the
timestamps), and runs periodic send tasks for clients. This module keeps its websocket
protocol (so python-can-remote's client, ``can.Bus(interface="remote")``, connects unchanged)
and removes the rest:

* **Binds to 127.0.0.1** unless ``--host`` says otherwise.
* **Frames only**: a GET that is not a websocket upgrade is answered 404, with no file read;
  other methods 501. On the websocket only CAN frames are relayed; periodic tasks and other
  requests are refused (the client gets an error event).
* **The server's bus configuration only**: the interface and channel are the server's
  command line (default ``virtual`` / ``vcan0``); what a client asks for in its bus request
  is ignored. Frames are stamped by the server when they enter its bus
  (``preserve_timestamps`` off), so no client chooses a receive time.
* At most ``--max-clients`` clients (16) at once; more are refused.
"""

from __future__ import annotations

import logging
import threading
from http.server import HTTPServer
from socketserver import ThreadingMixIn
from typing import Any

import can
from can_remote.protocol import RemoteProtocolBase
from can_remote.server import ClientRequestHandler, RemoteServerError, RemoteServerProtocol
from can_remote.websocket import WebSocket, WebsocketClosed, get_accept_key

SERVER_NAME = "cf-bus-server"
"""How the server names itself to a client it refuses."""
DEFAULT_HOST = "127.0.0.1"
"""Loopback: the two processes of the demo are on one machine; another host is an explicit choice."""
DEFAULT_PORT = 54701
DEFAULT_INTERFACE = "virtual"
DEFAULT_CHANNEL = "vcan0"
MAX_CLIENTS = 16
"""A vehicle, a runtime and a few tools; each client costs a thread and a bus."""
BUS_REQUEST_TIMEOUT_S = 5.0
"""How long a new websocket may take to send its bus request."""

logger = logging.getLogger(__name__)


class FrameOnlyProtocol(RemoteServerProtocol):
    """One client's websocket: CAN frames relayed both ways on the server's own bus."""

    def __init__(self, bus_config: dict[str, Any], websocket: Any) -> None:
        RemoteProtocolBase.__init__(self, websocket)  # the parent's __init__ opens the client's bus
        event = self.recv(BUS_REQUEST_TIMEOUT_S)
        if not isinstance(event, dict) or event.get("type") != "bus_request":
            self.terminate(RemoteServerError("expected a bus request"))
            raise RemoteServerError("client did not send a bus request")
        # the client's config (event["payload"]["config"]) is ignored: the server's bus only
        self.config = dict(bus_config)
        try:
            self.bus = can.Bus(**self.config)
        except Exception as exc:
            self.terminate(exc)
            raise
        self.send_bus_response(self.bus.channel_info)
        self.running = True
        self._send_tasks: dict[int, Any] = {}
        self._send_thread = threading.Thread(target=self._send_to_client, daemon=True)

    def _receive_from_client(self) -> None:
        """Relay the client's frames to the bus; refuse everything else."""
        while self.running:
            try:
                event = self.recv()
            except WebsocketClosed:
                break
            if event is None:
                continue
            if isinstance(event, can.Message):
                event.timestamp = 0.0  # the bus stamps it (preserve_timestamps is off)
                self.bus.send(event)
            else:
                self.send_error(RemoteServerError(f"{SERVER_NAME} relays CAN frames only, not {event.get('type')!r}"))


class FrameOnlyHandler(ClientRequestHandler):
    """HTTP: websocket upgrades only; no files."""

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        if self.headers.get("Upgrade", "").lower() != "websocket":
            self.send_error(404, "this server relays CAN frames over websockets only")
            return
        if len(self.server.clients) >= self.server.max_clients:
            self.send_error(503, "too many clients")
            return
        self.start_websocket()

    def start_websocket(self) -> None:
        # python-can-remote's handshake, with the frame-only protocol
        key = self.headers.get("Sec-WebSocket-Key")
        if not key:
            self.send_error(400, "no Sec-WebSocket-Key")
            return
        self.send_response(101)
        self.send_header("Upgrade", "WebSocket")
        self.send_header("Connection", "Upgrade")
        self.send_header("Sec-WebSocket-Accept", get_accept_key(key))
        offered = [p.strip() for p in self.headers.get("Sec-WebSocket-Protocol", "can.json.v1").split(",")]
        protocol_name = "can.binary+json.v1" if "can.binary+json.v1" in offered else "can.json.v1"
        self.send_header("Sec-WebSocket-Protocol", protocol_name)
        self.end_headers()
        websocket = WebSocket(None, protocol_name, sock=self.request)
        try:
            protocol = FrameOnlyProtocol(self.server.config, websocket)
        except Exception as exc:  # a client that never asked for a bus, or a bus that failed
            logger.info("refused %s: %s", self.address_string(), exc)
            return
        self.server.clients.append(protocol)
        logger.info("client %s connected", self.address_string())
        try:
            protocol.run()
        finally:
            self.server.clients.remove(protocol)
            self.close_connection = True

    def do_HEAD(self) -> None:  # noqa: N802
        self.send_error(404)


class BusServer(ThreadingMixIn, HTTPServer):
    """A threaded HTTP server (one thread per client, like python-can-remote's
    ``RemoteServer``) with :class:`FrameOnlyHandler` and the server's own bus configuration."""

    daemon_threads = True

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, *, interface: str = DEFAULT_INTERFACE,
                 channel: str = DEFAULT_CHANNEL, max_clients: int = MAX_CLIENTS) -> None:
        self.max_clients = max_clients
        self.config: dict[str, Any] = {"interface": interface, "channel": channel}
        if interface == "virtual":
            self.config["preserve_timestamps"] = False  # the bus stamps every frame on entry
        self.clients: list[FrameOnlyProtocol] = []
        super().__init__((host, port), FrameOnlyHandler)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"ws://{host}:{port}/"
