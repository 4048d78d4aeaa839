"""``cf-bus-server``: the command line of :mod:`interfaces.bus_server.server`."""

from __future__ import annotations

import argparse
import logging
import sys

from interfaces.bus_server.server import (
    DEFAULT_CHANNEL,
    DEFAULT_HOST,
    DEFAULT_INTERFACE,
    DEFAULT_PORT,
    MAX_CLIENTS,
    SERVER_NAME,
    BusServer,
)

PROG = SERVER_NAME


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=PROG,
        description="Share one CAN bus between processes (cf-vehicle-sim and cf-runtime with --can-interface "
                    "remote): relays CAN frames between websocket clients and does nothing else (no files, no "
                    "client-chosen bus configuration or timestamps). Clients connect to ws://HOST:PORT/.")
    p.add_argument("--host", default=DEFAULT_HOST,
                   help=f"address to listen on (default {DEFAULT_HOST}: this machine only; 0.0.0.0 exposes the bus "
                        "to the network, unauthenticated)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT,
                   help=f"TCP port (default {DEFAULT_PORT}; 0: any free port)")
    p.add_argument("--interface", default=DEFAULT_INTERFACE,
                   help=f"python-can interface of the server's bus (default {DEFAULT_INTERFACE}: a bus inside the "
                        "server; socketcan to bridge a kernel CAN device)")
    p.add_argument("--channel", default=DEFAULT_CHANNEL, help=f"channel of that bus (default {DEFAULT_CHANNEL})")
    p.add_argument("--max-clients", type=int, default=MAX_CLIENTS,
                   help=f"clients connected at once, at most (default {MAX_CLIENTS})")
    p.add_argument("--quiet", action="store_true", help="do not log connections")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0 <= args.port <= 65535:
        print(f"{PROG}: --port: must be in 0..65535, got {args.port}", file=sys.stderr)
        return 2
    if args.max_clients < 1:
        print(f"{PROG}: --max-clients: must be >= 1, got {args.max_clients}", file=sys.stderr)
        return 2
    logging.basicConfig(format="%(asctime)s %(message)s", level=logging.WARNING if args.quiet else logging.INFO)
    try:
        server = BusServer(args.host, args.port, interface=args.interface, channel=args.channel,
                           max_clients=args.max_clients)
    except OSError as exc:
        print(f"{PROG}: cannot listen on {args.host}:{args.port}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"{PROG}: {args.interface}:{args.channel} on {server.url}", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
