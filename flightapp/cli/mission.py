"""`flightapp mission "land on the red truck"`: fly one mission and print its outcome.

With no --connect it starts the embedded SITL (JSBSim quad + PX4-compatible MAVLink endpoint on
loopback) with the default red-truck scenario and flies it through MAVSDK, exactly as it would fly
a PX4 vehicle. --lockstep flies the in-process vehicle instead, faster than real time.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightapp.cli.arguments import ArgumentParser, int_in
from flightapp.common.errors import UserError
from flightapp.flight.cameras.opencv import VideoCaptureSource
from flightapp.flight.runner import FlightConfig, MissionResult, MissionRunner, OperatorInbox, RunnerConfig
from flightapp.flight.vehicles.mavsdk_vehicle import MavsdkVehicle
from flightapp.flight.vehicles.protocol import ScaledWallClock, VehicleError
from flightapp.logs.monitor_link import MonitorServer
from flightapp.logs.writer import FlightLog, LogError
from flightapp.policies.assisted.config import AssistedConfig
from flightapp.policies.baseline.config import BaselineConfig
from flightapp.policies.landing.checks import LANDING_CHECKS, make_landing_check
from flightapp.policies.landing.config import LandingCheckConfig
from flightapp.policies.overrides import COMPONENTS, check_components, configured
from flightapp.serving.client import RemotePolicy
from flightapp.sitl.camera import SimCameraSource
from flightapp.sitl.embedded import EmbeddedSitl
from flightapp.sitl.policies import make_sim_policy
from flightapp.sitl.pose_client import SimPoseClient
from mission.leads import LeadsConfig
from mission.spec import MissionSpec, MissionSpecError, validate_instruction
from sim.scenario import DEFAULT_SCENARIO_PATH, ScenarioError, default_scenario, load_scenario, parse_target

SUCCESS_RADIUS_M = 20.0
URL_SCHEMES = ("udpin://", "udpout://", "udp://", "tcpin://", "tcpout://", "tcp://", "serial://")


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="flightapp mission", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("instruction", help='what to land on, e.g. "land on the red truck"')
    p.add_argument("--connect", metavar="URL", help="fly an external vehicle, e.g. udpin://0.0.0.0:14540")
    p.add_argument("--scenario", metavar="FILE", help="SITL world (JSON/TOML); default: the red-truck scenario")
    p.add_argument("--mission", metavar="FILE",
                   help="mission spec TOML (envelope, timeouts, thresholds, [config.<component>] tuning)")
    p.add_argument("--policy", default="freqnav-assisted",
                   help="freqnav-assisted (default: FreqNav, with the baseline's search when no area is given), "
                        "freqnav, freqnav-unrouted, baseline, oracle (tests only), random, fixed, "
                        "or ws://HOST:PORT for a `flightapp serve` policy server")
    p.add_argument("--policy-token", metavar="T",
                   help="shared token for a remote policy server (default $FLIGHTAPP_POLICY_TOKEN)")
    p.add_argument("--checkpoint", metavar="DIR", help="FreqNav checkpoint (default: the one shipped in the package)")
    p.add_argument("--landing-check", default="colour", choices=LANDING_CHECKS,
                   help="colour (default): the policy's stop lands only where the colour baseline's detector "
                        "confirms the named object below; learned: only where the learned verifier "
                        "(flightapp train-verifier) sees it below; none: the policy's stop lands as it is")
    p.add_argument("--log-dir", default="logs", help="where the MCAP goes (default logs/)")
    p.add_argument("--json", action="store_true", help="print the outcome as one JSON object")
    p.add_argument("--lockstep", action="store_true", help="in-process sim, faster than real time, no MAVLink")
    p.add_argument("--speed", type=float, default=1.0, help="embedded SITL real-time multiplier (default 1)")
    p.add_argument("--seed", type=int, default=0, help="sim seed (noise, turbulence)")
    p.add_argument("--front-camera", metavar="SRC", help="OpenCV source for the front camera (real vehicle)")
    p.add_argument("--down-camera", metavar="SRC", help="OpenCV source for the down camera (real vehicle)")
    p.add_argument("--sim-control", metavar="PORT", type=int, default=14600,
                   help="control port of an external `flightapp sim` (camera pose), default 14600")
    p.add_argument("--connect-timeout", type=float, default=20.0, help="seconds to reach the vehicle")
    p.add_argument("--max-steps", type=int, help="override the horizon T_max in steps")
    p.add_argument("--take-control", action="store_true",
                   help="take control of a vehicle that is already flying (off by default: after a restart "
                        "the app leaves an airborne vehicle to its pilot)")
    p.add_argument("--tui", action="store_true", help="watch the flight in a terminal dashboard")
    p.add_argument("--monitor-port", type=int_in(1, 65535), metavar="PORT",
                   help="serve the live state on 127.0.0.1:PORT for `flightapp monitor --port PORT`")
    return p


@dataclass
class Target:
    """Ground truth used only to score the outcome (the policy never sees it)."""

    north: float
    east: float
    description: str


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    spec = _spec(args)
    _check_config(spec)
    scenario = _scenario(args.scenario) if (args.connect is None or args.scenario) else None
    if args.connect is not None and not args.connect.startswith(URL_SCHEMES):
        raise UserError(f"unsupported vehicle URL {args.connect!r} (use e.g. udpin://0.0.0.0:14540)")
    if not args.speed > 0:
        raise UserError("--speed must be > 0")

    if args.policy.startswith(REMOTE_SCHEMES):
        policy = _remote_policy(args, spec)
    else:
        policy = make_sim_policy(args.policy, scenario, args.checkpoint, spec.config)
    log = _open_log(args.log_dir, spec.instruction)
    try:
        result, target, log_path = asyncio.run(_fly(args, spec, scenario, policy, log))
        out = outcome_dict(spec, result, target, log_path, world_known=scenario is not None)
        log.json("/mission/outcome", out)
    finally:
        log.close()
        if hasattr(policy, "close"):
            policy.close()
    return _report(args, out)


REMOTE_SCHEMES = ("ws://", "wss://")


def _remote_policy(args: argparse.Namespace, spec: MissionSpec):  # type: ignore[no-untyped-def]
    """A connected client of `flightapp serve` (handshake checked before anything flies)."""
    expect = None
    if args.checkpoint:
        from flightapp.freqnav.checkpoint import CheckpointError, read_meta  # deferred: torch

        try:
            expect = str(read_meta(Path(args.checkpoint)).get("sha256", "")) or None
        except CheckpointError as e:
            raise UserError(str(e)) from None
    token = args.policy_token or os.environ.get("FLIGHTAPP_POLICY_TOKEN")
    # The client gives up a little before the runner's own deadline, so the next step can ask afresh.
    speed = args.speed if args.connect is None and not args.lockstep else 1.0  # see ScaledWallClock
    policy = RemotePolicy(args.policy, token=token, timeout_s=0.9 * spec.timeouts.policy_deadline_s / speed,
                          expect_sha256=expect)
    policy.connect()
    return policy


def _spec(args: argparse.Namespace) -> MissionSpec:
    try:
        validate_instruction(args.instruction)
        if args.mission:
            path = Path(args.mission)
            if not path.is_file():
                raise UserError(f"mission file not found: {path}")
            spec = MissionSpec.load(path)
            spec = MissionSpec.from_dict({**spec.to_dict(), "instruction": args.instruction})
        else:
            spec = MissionSpec(args.instruction)
        if args.max_steps is not None:
            d = spec.to_dict()
            d.setdefault("timeouts", {})["max_steps"] = args.max_steps
            spec = MissionSpec.from_dict(d)
        return spec
    except MissionSpecError as e:
        raise UserError(str(e)) from None


def _check_config(spec: MissionSpec) -> None:
    """Check every [config.<component>] table before anything is built, also those of components the
    chosen policy does not have: a mistake is a one-line UserError, never a silently ignored line."""
    check_components(spec.config)
    defaults = {"baseline": BaselineConfig(), "assisted": AssistedConfig(), "landing": LandingCheckConfig(),
                "leads": LeadsConfig(), "flight": FlightConfig()}
    assert set(defaults) == set(COMPONENTS)
    for name, default in defaults.items():
        configured(default, spec.config, name)


def _scenario(path: str | None):  # type: ignore[no-untyped-def]
    try:
        return load_scenario(path) if path else default_scenario()
    except ScenarioError as e:
        raise UserError(str(e)) from None


def _open_log(log_dir: str, instruction: str):  # type: ignore[no-untyped-def]
    try:
        return FlightLog.open(Path(log_dir), instruction)
    except LogError as e:
        raise UserError(str(e)) from None


def _target_for(scenario, instruction: str) -> Target | None:  # type: ignore[no-untyped-def]
    """The world object the instruction describes (the scenario's target, or a matching object)."""
    world = scenario.world()
    colour, category = parse_target(instruction)
    candidates = [o for o in world.objects if (colour is None or o.colour == colour)
                  and (category is None or o.category == category)]
    if world.target is not None and world.target in candidates:
        best = world.target
    elif candidates:
        best = candidates[0]
    else:
        return None
    return Target(best.north, best.east, f"{best.colour} {best.category}")


def _with_scenario_prior(spec: MissionSpec, scenario) -> MissionSpec:  # type: ignore[no-untyped-def]
    if spec.rough_target is not None or scenario is None or scenario.rough_target is None:
        return spec
    rt = scenario.rough_target
    d = spec.to_dict()
    d["rough_target"] = {"north_m": rt.north_m, "east_m": rt.east_m, "radius_m": rt.radius_m}
    return MissionSpec.from_dict(d)


async def _fly(args, spec, scenario, policy, log) -> tuple[MissionResult, Target | None, str]:  # type: ignore[no-untyped-def]
    spec = _with_scenario_prior(spec, scenario)
    operator = OperatorInbox()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, _on_signal, operator, sig)
    target = _target_for(scenario, spec.instruction) if scenario is not None else None
    sitl = None
    log.json("/mission/config", {"policy": policy.name, "scenario": None if scenario is None else scenario.to_dict(),
                                 "connect": args.connect, "lockstep": args.lockstep, "seed": args.seed,
                                 "landing_check": args.landing_check})
    try:
        if args.lockstep:
            from flightapp.sitl.episodes import lockstep_world  # deferred: pymavlink, the [sim] extra

            sitl_world = lockstep_world(scenario, args.seed)
            vehicle, camera = sitl_world.vehicle, sitl_world.camera
        else:
            if args.connect is None:
                sitl = EmbeddedSitl(_scenario_file(args.scenario), args.speed, args.seed)
                sitl.start()
                url = sitl.url
                pose_client = SimPoseClient(sitl.control_port)
                camera = SimCameraSource(scenario.world(), pose_client.pose, pose_client.camera_fault)
            else:
                url = args.connect
                if args.front_camera or args.down_camera:
                    if not (args.front_camera and args.down_camera):
                        raise UserError("give both --front-camera and --down-camera")
                    camera = VideoCaptureSource(args.front_camera, args.down_camera)
                elif scenario is not None:
                    client = SimPoseClient(args.sim_control)
                    camera = SimCameraSource(scenario.world(), client.pose, client.camera_fault)
                else:
                    raise UserError("no camera: give --front-camera/--down-camera, or --scenario for a flightapp sim")
            # Our own SITL runs --speed times real time: the mission keeps time by the vehicle's seconds.
            vehicle = MavsdkVehicle(url, ScaledWallClock(args.speed) if sitl is not None else None)
        config = RunnerConfig(connect_timeout_s=args.connect_timeout, take_control_airborne=args.take_control,
                              flight=configured(FlightConfig(), spec.config, "flight"),
                              leads=configured(LeadsConfig(), spec.config, "leads"))
        runner = MissionRunner(vehicle, camera, policy, spec, log, operator, config,
                               landing_check=make_landing_check(args.landing_check, spec.config))
        server = None
        try:
            if args.monitor_port is not None:
                server = MonitorServer(runner, operator, port=args.monitor_port)
                port = await server.start()
                print(f"monitor: flightapp monitor --port {port}", file=sys.stderr)
            if args.tui:
                from flightapp.logs.tui import fly_with_monitor  # deferred: textual, the [tui] extra

                result = await fly_with_monitor(runner, operator)
            else:
                result = await runner.run()
        except VehicleError as e:
            raise UserError(str(e)) from None
        except OSError as e:
            raise UserError(f"cannot serve the monitor on port {args.monitor_port}: {e.strerror}") from None
        finally:
            if server is not None:
                await server.close()
            await vehicle.close()
            camera.close()
        return result, target, str(log.path)
    finally:
        if sitl is not None:
            sitl.stop()


def _on_signal(operator: OperatorInbox, sig: int) -> None:
    print(f"\nflightapp mission: {signal.Signals(sig).name}: hovering, then landing", file=sys.stderr)
    operator.post("shutdown")


def _scenario_file(path: str | None) -> Path:
    return Path(path) if path else Path(DEFAULT_SCENARIO_PATH)


def outcome_dict(spec: MissionSpec, result: MissionResult, target: Target | None, log_path: str,
                 world_known: bool = False) -> dict[str, Any]:
    """The outcome as the CLI prints it with --json (and as the log records it).

    With a known world (a simulated scenario) and nothing in it that the instruction names, no
    landing is a success; on a real vehicle (target unknown) a landing the policy chose is."""
    dist = None
    if target is not None:
        p = result.final_position_ned
        dist = float(math.hypot(p[0] - target.north, p[1] - target.east))
    landed_on_target = result.landed and result.policy_stopped and dist is not None and dist <= SUCCESS_RADIUS_M
    if target is not None:
        success = landed_on_target
    else:
        success = not world_known and result.landed and result.policy_stopped
    return {
        "success": bool(success),
        "landed": bool(result.landed),
        "distance_to_target_m": None if dist is None else round(dist, 2),
        "path_length_m": round(result.path_length_m, 1),
        "duration_s": round(result.duration_s, 1),
        "reason": result.reason,
        "phase": result.outcome.phase.value,
        "steps": result.steps,
        "policy_stopped": result.policy_stopped,
        "deadline_misses": result.deadline_misses,
        "final_position_ned": [round(float(x), 2) for x in np.asarray(result.final_position_ned)],
        "target": None if target is None else {"north_m": target.north, "east_m": target.east,
                                               "description": target.description},
        "instruction": spec.instruction,
        "log_path": log_path,
    }


def _report(args: argparse.Namespace, out: dict[str, Any]) -> int:
    if args.json:
        print(json.dumps(out))
    else:
        verdict = "SUCCESS" if out["success"] else "FAILED"
        where = "" if out["distance_to_target_m"] is None else f", {out['distance_to_target_m']:.1f} m from the target"
        state = "landed" if out["landed"] else "not landed"
        print(f"{verdict}: {state}{where}")
        print(f"  path {out['path_length_m']:.0f} m, {out['duration_s']:.0f} s, {out['steps']} steps; "
              f"final phase {out['phase']}: {out['reason']}")
        print(f"  log: {out['log_path']}")
    return 0 if out["success"] else 1
