"""`flightapp monitor [--port P]`: the terminal dashboard attached to a running mission."""

from __future__ import annotations

import socket

from flightapp.cli.arguments import ArgumentParser, int_in
from flightapp.common.errors import UserError
from flightapp.logs.monitor_link import DEFAULT_PORT
from flightapp.logs.tui import run_monitor


def main(argv: list[str]) -> int:
    p = ArgumentParser(
        prog="flightapp monitor",
        description="attach the dashboard to a running mission (started with a monitor port) over loopback",
    )
    p.add_argument("--port", type=int_in(1, 65535), default=DEFAULT_PORT,
                   help=f"monitor port (default {DEFAULT_PORT})")
    args = p.parse_args(argv)
    try:
        socket.create_connection(("127.0.0.1", args.port), timeout=2.0).close()
    except OSError:
        raise UserError(
            f"no mission monitor on 127.0.0.1:{args.port} (start the mission with a monitor port)"
        ) from None
    run_monitor(args.port)
    return 0
