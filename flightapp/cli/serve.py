"""`flightapp serve`: serve a policy to vehicles over the network (websockets + msgpack)."""

from __future__ import annotations

import argparse
import logging

from flightapp.cli.arguments import ArgumentParser, int_in
from flightapp.common.errors import UserError
from flightapp.common.net import is_loopback
from flightapp.serving import server
from flightapp.serving.server import DEFAULT_PORT, ServerConfig


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp serve", description=server.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="127.0.0.1", help="bind address (default loopback; others need --token)")
    p.add_argument("--port", type=int_in(0, 65535), default=DEFAULT_PORT)
    p.add_argument("--policy", default="freqnav",
                   help="freqnav (default), freqnav-unrouted, freqnav-assisted, baseline, random, fixed")
    p.add_argument("--checkpoint", metavar="DIR", help="FreqNav checkpoint (default: the shipped one)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--token", help="shared token the vehicles must present (required off loopback)")
    p.add_argument("--max-batch", type=int_in(1), default=8)
    a = p.parse_args(argv)
    if a.device == "cuda":
        import torch  # deferred: torch, only to check for a GPU

        if not torch.cuda.is_available():
            raise UserError("--device cuda: no CUDA device here")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    config = ServerConfig(a.host, a.port, a.token, max_batch=a.max_batch)
    if not is_loopback(a.host) and not a.token:
        raise UserError(f"listening on {a.host} needs a shared token (--token); without one the server "
                        "binds to loopback only")
    return server.serve(a.policy, a.checkpoint, a.device, config)
