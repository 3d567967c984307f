"""The mission monitor on a real lockstep mission: keys reach the runner's OperatorInbox, the
dashboard shows the phase, and the loopback monitor link carries snapshots and commands."""

from __future__ import annotations

import asyncio
import time

import pytest
from textual.widgets import Static

from flightapp.cli.mission import _with_scenario_prior
from flightapp.flight.runner import MissionRunner, OperatorInbox
from flightapp.logs.monitor_link import MonitorClient, MonitorServer, decode_thumbnail
from flightapp.logs.tui import LocalSource, MissionMonitor, RemoteSource, image_to_text, policy_text
from flightapp.sitl.episodes import lockstep_world
from flightapp.sitl.policies import make_sim_policy
from mission.spec import MissionSpec
from mission.state_machine import Phase
from sim.scenario import SCENARIO_DIR, load_scenario


def lockstep_runner(scenario_file: str = "red_truck.json", policy: str = "oracle"
                    ) -> tuple[MissionRunner, OperatorInbox]:
    """A real in-process mission (as `flightapp mission --lockstep --policy P` builds it), no log."""
    scenario = load_scenario(SCENARIO_DIR / scenario_file)
    spec = _with_scenario_prior(MissionSpec(scenario.instruction), scenario)
    world = lockstep_world(scenario, 0)
    operator = OperatorInbox()
    runner = MissionRunner(world.vehicle, world.camera, make_sim_policy(policy, scenario), spec, None, operator)
    return runner, operator


async def wait_for(cond, timeout_s: float = 30.0, pilot=None) -> None:  # type: ignore[no-untyped-def]
    t0 = time.monotonic()
    while not cond():
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError("condition not reached in time")
        if pilot is not None:
            await pilot.pause(0.02)
        else:
            await asyncio.sleep(0.02)


def panel(app: MissionMonitor, wid: str) -> str:
    return str(app.query_one(f"#{wid}", Static).content)


def test_keys_reach_the_runner_and_dashboard_shows_phase() -> None:
    asyncio.run(_keys_reach_the_runner_and_dashboard_shows_phase())


async def _keys_reach_the_runner_and_dashboard_shows_phase() -> None:
    runner, operator = lockstep_runner("absent_target.json")
    task = asyncio.ensure_future(runner.run())
    app = MissionMonitor(LocalSource(runner, operator, task), refresh_s=0.05)
    try:
        async with app.run_test(size=(140, 50)) as pilot:
            await wait_for(lambda: runner.sm.phase == Phase.SEARCH, pilot=pilot)
            await pilot.pause(0.1)
            assert "SEARCH" in panel(app, "phase")
            assert "land on the red truck" in panel(app, "phase")
            await pilot.press("h")
            await wait_for(lambda: runner.sm.phase == Phase.HOLD, pilot=pilot)
            await pilot.pause(0.1)
            assert "HOLD" in panel(app, "phase")
            await pilot.press("r")
            await wait_for(lambda: runner.sm.phase == Phase.SEARCH, pilot=pilot)
            await pilot.press("t")
            await wait_for(task.done, pilot=pilot)
            await pilot.pause(0.1)
            assert "TAKEOVER" in panel(app, "phase")
            assert "finished" in panel(app, "status")
            assert "altitude" in panel(app, "vehicle")
            await pilot.press("q")
    finally:
        if not task.done():
            operator.post("takeover")
        result = await asyncio.wait_for(task, 60)
    assert [e for _, e in operator.log] == ["hold", "resume", "takeover"]
    assert app.sent == ["hold", "resume", "takeover"]
    assert result.outcome.phase == Phase.TAKEOVER
    # The app stopped commanding: the vehicle was handed over, not flown on.
    assert runner._commanding is False
    tos = [t.to_phase for t in runner.sm.history]
    assert Phase.HOLD in tos and tos[-1] == Phase.TAKEOVER


def test_monitor_link_round_trip() -> None:
    asyncio.run(_monitor_link_round_trip())


async def _monitor_link_round_trip() -> None:
    runner, operator = lockstep_runner("absent_target.json")
    server = MonitorServer(runner, operator, port=0, rate_hz=20)
    port = await server.start()
    task = asyncio.ensure_future(runner.run())
    try:
        async with MonitorClient(port) as client:
            await wait_for(
                lambda: runner.sm.phase == Phase.SEARCH and runner.latest.get("result") is not None
            )
            snap = await client.next_snapshot()
            snap = await client.next_snapshot()  # one taken after SEARCH began
            assert snap["phase"] in ("search", "hold")
            assert snap["instruction"] == "land on the red truck"
            assert [h["to"] for h in snap["phase_history"]][:2] == ["takeoff", "search"]
            assert snap["vehicle"]["altitude_m"] > 5
            assert snap["setpoint"]["status"] in ("ok", "clipped", "hard_violation")
            assert snap["policy"]["latency_s"] is not None and snap["policy"]["stop_prob"] is not None
            front = decode_thumbnail(snap["images"]["front"])
            assert front is not None and front.shape[2] == 3
            await client.send("hold")
            await wait_for(lambda: runner.sm.phase == Phase.HOLD)
            await wait_for(lambda: client.latest is not None and client.latest["phase"] == "hold")
            await client.send("bogus")
            await wait_for(lambda: any("error" in r for r in client.replies))
            await client.send("takeover")
            await asyncio.wait_for(task, 60)
            assert {"ack": "hold"} in client.replies and {"ack": "takeover"} in client.replies
    finally:
        if not task.done():
            operator.post("takeover")
            await asyncio.wait_for(task, 60)
        await server.close()
    assert [e for _, e in operator.log] == ["hold", "takeover"]
    assert runner.sm.phase == Phase.TAKEOVER


def test_dashboard_over_the_monitor_link() -> None:
    asyncio.run(_dashboard_over_the_monitor_link())


async def _dashboard_over_the_monitor_link() -> None:
    runner, operator = lockstep_runner("absent_target.json")
    server = MonitorServer(runner, operator, port=0)
    port = await server.start()
    task = asyncio.ensure_future(runner.run())
    app = MissionMonitor(RemoteSource(port), refresh_s=0.05)
    try:
        async with app.run_test(size=(140, 50)) as pilot:
            await wait_for(lambda: runner.sm.phase == Phase.SEARCH, pilot=pilot)
            await wait_for(lambda: "SEARCH" in panel(app, "phase"), pilot=pilot)
            await wait_for(lambda: app._image_step is not None, pilot=pilot)
            await pilot.press("l")
            await wait_for(lambda: runner.sm.phase in (Phase.LAND, Phase.LANDED), pilot=pilot)
            await wait_for(lambda: "LAND" in panel(app, "phase"), pilot=pilot)
            await pilot.press("q")
    finally:
        if not task.done() and runner.sm.phase not in (Phase.LAND, Phase.LANDED):  # still landing: leave it
            operator.post("land")
        await asyncio.wait_for(task, 120)
        await server.close()
    assert [e for _, e in operator.log] == ["land"]
    assert runner.sm.phase == Phase.LANDED


def test_loopback_only() -> None:
    runner, operator = lockstep_runner()
    with pytest.raises(ValueError, match="loopback"):
        MonitorServer(runner, operator, host="0.0.0.0")
    with pytest.raises(ValueError, match="loopback"):
        MonitorClient(1234, host="192.168.1.2")


def test_image_to_text_half_blocks() -> None:
    import numpy as np

    img = np.zeros((64, 64, 3), np.uint8)
    img[:32] = (255, 0, 0)
    text = image_to_text(img, cols=8, rows=4)
    lines = text.plain.split("\n")
    assert len(lines) == 4 and all(ln == "▀" * 8 for ln in lines)
    top_span = text.spans[0].style
    assert "rgb(255,0,0)" in str(top_span.color.name if hasattr(top_span, "color") else top_span)


def test_the_policy_panel_says_who_flies_the_default_policy() -> None:
    asyncio.run(_the_policy_panel_says_who_flies())


async def _the_policy_panel_says_who_flies() -> None:
    # The default mission (freqnav-assisted) without an area: the baseline searches first.
    runner, operator = lockstep_runner(policy="freqnav-assisted")
    server = MonitorServer(runner, operator, port=0)
    await server.start()
    task = asyncio.ensure_future(runner.run())
    try:
        await wait_for(lambda: runner.latest.get("result") is not None, timeout_s=60)
        snap = server.snapshot()
        assert snap["policy_name"] == "freqnav-assisted"
        assert snap["policy"]["flying"] == "search"
        assert "flying search" in str(policy_text(snap))
    finally:
        operator.post("takeover")
        await asyncio.wait_for(task, 60)
        await server.close()
    # A policy without the notion shows no such field.
    assert "flying" not in str(policy_text({"policy": {"stop_prob": 0.1, "bank": None}}))
