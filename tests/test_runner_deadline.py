"""Policy deadline on a real-time link: a late policy makes the vehicle hover, a silent one yields."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest

from flightapp.flight.runner import MissionRunner
from flightapp.flight.vehicles.mavsdk_vehicle import MavsdkVehicle
from flightapp.logs.reader import read_messages
from flightapp.logs.writer import FlightLog
from flightapp.policies.protocol import Observation, PolicyResult
from flightapp.sitl.camera import SimCameraSource
from mission.action import Waypoint
from mission.spec import MissionSpec, Timeouts
from sim.scenario import default_scenario
from sim.sitl import SitlConfig, SitlThread
from sim.vehicle import SimVehicle

pytestmark = [pytest.mark.sitl, pytest.mark.flaky(reruns=1)]  # see tests/test_mission_sitl.py


class StallingPolicy:
    """Answers the first `fast` calls at once (flying forward), then takes far longer than the deadline."""

    name = "stalling"

    def __init__(self, fast: int, stall_s: float) -> None:
        self.calls = 0
        self.fast = fast
        self.stall_s = stall_s

    def reset(self, instruction: str) -> None:
        pass

    def predict(self, obs: Observation) -> PolicyResult:
        self.calls += 1
        if self.calls > self.fast:
            time.sleep(self.stall_s)
        return PolicyResult(Waypoint(4.0, 0.0, 0.0), 0.0, False)


def test_late_policy_hovers_then_silent_policy_yields_to_the_operator(tmp_path: Path, free_port) -> None:  # type: ignore[no-untyped-def]
    scenario = default_scenario()
    sim = SimVehicle()
    port = free_port("udp")
    sitl = SitlThread(SitlConfig(speed=1.0, mavlink_port=port, bind_port=0, qgc_port=None, control_port=0), sim)
    sitl.start()
    spec = MissionSpec("land on the red truck", takeoff_altitude_m=6.0,
                       # 4 s of silence: three missed steps (~1.3 s each) fit with a second to spare on a loaded box
                       timeouts=Timeouts(policy_deadline_s=0.3, policy_yield_s=4.0))
    policy = StallingPolicy(fast=3, stall_s=10.0)
    log = FlightLog.open(tmp_path, "deadline")
    try:
        runner = MissionRunner(MavsdkVehicle(f"udpin://127.0.0.1:{port}"),
                               SimCameraSource(scenario.world(), lambda: sim.pose_snapshot[:2]), policy, spec, log)

        async def fly():  # type: ignore[no-untyped-def]
            try:
                return await runner.run()
            finally:
                await runner.vehicle.close()

        result = asyncio.run(fly())
    finally:
        log.close()
        sitl.stop()
    assert result.outcome.phase.value == "takeover" and result.reason == "policy silent"
    assert result.deadline_misses >= 3
    outputs = [m.data for m in read_messages(log.path, ["/policy/output"])]
    missed = [o for o in outputs if not o["answered"]]
    # the runner waited at most the deadline
    assert missed and all(o["latency_s"] < 0.3 + 0.2 for o in missed)
    # While the policy was late the vehicle was told to hover: zero setpoints after the first miss.
    setpoints = [m for m in read_messages(log.path, ["/setpoint", "/policy/output"])]
    first_miss = next(i for i, m in enumerate(setpoints) if m.topic == "/policy/output" and not m.data["answered"])
    after = [m.data["sent"] for m in setpoints[first_miss:] if m.topic == "/setpoint"]
    assert after and all(np.allclose(list(s.values()), 0.0) for s in after)
    assert policy.calls <= policy.fast + 2  # a stalled call is never doubled up
