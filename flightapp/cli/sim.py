"""`flightapp sim`: run the SITL (JSBSim quad + PX4-compatible MAVLink endpoint) until Ctrl-C or SIGTERM."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from flightapp.cli.arguments import ArgumentParser, int_in
from sim.sitl import SitlConfig, SitlPorts, run_sitl


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="flightapp sim", description="Run the simulated PX4-like vehicle (SITL).")
    p.add_argument("--scenario", type=Path, default=None, help="scenario file (start pose, home, faults)")
    p.add_argument("--speed", type=float, default=1.0, help="real-time multiplier (default 1)")
    p.add_argument("--host", default="127.0.0.1", help="host MAVSDK listens on (default 127.0.0.1)")
    p.add_argument("--port", type=int_in(1, 65535), default=14540,
                   help="UDP port MAVSDK listens on (default 14540)")
    p.add_argument("--bind-port", type=int_in(0, 65535), default=18570,
                   help="our UDP port (default 18570, 0 = any)")
    p.add_argument("--qgc-port", type=int_in(0, 65535), default=14550,
                   help="UDP port for QGroundControl (0 = off)")
    p.add_argument("--control-port", type=int_in(0, 65535), default=14600,
                   help="TCP pilot/control port (0 = any)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(argv: list[str]) -> int:
    """`flightapp sim`: run until Ctrl-C or SIGTERM; exit 0 on a clean stop."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.speed > 0:
        print("error: --speed must be > 0", file=sys.stderr)
        return 2
    config = SitlConfig(
        scenario=args.scenario, speed=args.speed, mavlink_host=args.host, mavlink_port=args.port,
        bind_port=args.bind_port, qgc_port=args.qgc_port or None, control_port=args.control_port,
        seed=args.seed,
    )
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    if threading.current_thread() is threading.main_thread():  # signal handlers only work there
        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)

    def ready(ports: SitlPorts) -> None:
        qgc = f"QGC udp {config.qgc_port}" if config.qgc_port else "QGC off"
        print(
            f"SITL up: MAVSDK connect {ports.mavsdk_url} ; {qgc} ; "
            f"pilot/control tcp 127.0.0.1:{ports.control} ; speed x{config.speed:g} ; "
            f"mavlink from udp {ports.mavlink_bind}",
            flush=True,
        )

    try:
        run_sitl(config, stop, ready)
    except KeyboardInterrupt:
        pass
    except (OSError, ValueError) as exc:  # port in use, bad scenario file (ScenarioError), ...
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print("SITL stopped", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
