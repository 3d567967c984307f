"""The mission monitor: a Textual dashboard for a mission in flight.

Shows the mission phase and its history, the instruction, position/altitude/speed/heading, battery,
the current setpoint and its envelope verdict, policy latency and stop probability, the chosen
frequency bank (and, with the default policy, who is flying), small live front/down camera views
(half-block text, the grounding heatmap blended in) and an event log. Keys: h hold, r resume, l
land, t take over (the app stops commanding at once: the runner leaves its setpoint loop within one
tick and hands over), q quit the monitor (the mission itself carries on).

It reads from a *source*: :class:`LocalSource` (a runner in this process, for
``flightapp mission ... --tui``; see :func:`fly_with_monitor`) or :class:`RemoteSource` (a
:class:`flightapp.logs.monitor_link.MonitorClient`, for ``flightapp monitor --port P``).
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Any, ClassVar, Protocol

import cv2
import numpy as np
from rich.style import Style
from rich.text import Text
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.widgets import Footer, Header, RichLog, Static

from flightapp.logs.monitor_link import (
    MonitorClient,
    _ImageCache,
    build_snapshot,
    decode_thumbnail,
)

__all__ = [
    "LocalSource",
    "MissionMonitor",
    "MonitorSource",
    "RemoteSource",
    "fly_with_monitor",
    "image_to_text",
    "run_monitor",
]

VIEW_COLS, VIEW_ROWS = 32, 16  # characters; each character is two pixels tall ("▀": fg top, bg bottom)
_PHASE_STYLE = {
    "preflight": "grey70",
    "takeoff": "bold cyan",
    "search": "bold dark_orange",
    "reach": "bold green",
    "land": "bold magenta",
    "landed": "bold white on dark_green",
    "hold": "bold black on yellow",
    "takeover": "bold white on red",
    "abort": "bold white on magenta",
}
_ENV_STYLE = {"ok": "green", "clipped": "yellow", "hard_violation": "bold white on red"}


class MonitorSource(Protocol):
    """Where the dashboard's data comes from and where its keys go."""

    async def start(self) -> None: ...

    def snapshot(self) -> dict[str, Any] | None: ...

    async def command(self, cmd: str) -> None: ...

    @property
    def finished(self) -> bool: ...

    @property
    def description(self) -> str: ...

    async def stop(self) -> None: ...


class LocalSource:
    """A MissionRunner in this process (same event loop): snapshots read straight from the runner."""

    def __init__(self, runner: Any, operator: Any = None, mission_task: asyncio.Future | None = None) -> None:
        self.runner = runner
        self.operator = operator if operator is not None else runner.operator
        self.mission_task = mission_task
        self._cache = _ImageCache()

    async def start(self) -> None:
        pass

    def snapshot(self) -> dict[str, Any] | None:
        return build_snapshot(self.runner, self.operator, self._cache)

    async def command(self, cmd: str) -> None:
        self.operator.post(cmd)

    @property
    def finished(self) -> bool:
        return self.mission_task is not None and self.mission_task.done()

    @property
    def description(self) -> str:
        return "local mission"

    async def stop(self) -> None:
        pass


class RemoteSource:
    """A mission in another process, reached over the loopback monitor link."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        self.client = MonitorClient(port, host)

    async def start(self) -> None:
        await self.client.connect()

    def snapshot(self) -> dict[str, Any] | None:
        return self.client.latest

    async def command(self, cmd: str) -> None:
        await self.client.send(cmd)

    @property
    def finished(self) -> bool:
        return not self.client.connected

    @property
    def description(self) -> str:
        return f"monitor link {self.client.host}:{self.client.port}"

    async def stop(self) -> None:
        await self.client.close()


# ----------------------------------------------------------------------------- rendering helpers
def image_to_text(rgb: np.ndarray | None, cols: int = VIEW_COLS, rows: int = VIEW_ROWS) -> Text:
    """An RGB image as ``rows`` lines of ``cols`` half-block characters (two pixels per character)."""
    if rgb is None:
        return Text("\n".join(" " * cols for _ in range(rows)), style="on grey11")

    px = cv2.resize(np.asarray(rgb, dtype=np.uint8), (cols, 2 * rows), interpolation=cv2.INTER_AREA)
    text = Text()
    for r in range(rows):
        top, bottom = px[2 * r], px[2 * r + 1]
        for c in range(cols):
            t, b = top[c], bottom[c]
            text.append("▀", Style(color=f"rgb({t[0]},{t[1]},{t[2]})", bgcolor=f"rgb({b[0]},{b[1]},{b[2]})"))
        if r < rows - 1:
            text.append("\n")
    return text


def _v(x: Any, fmt: str = "{:.1f}", unit: str = "") -> str:
    return "--" if x is None else fmt.format(x) + unit


def phase_text(snap: dict[str, Any] | None) -> Text:
    if not snap:
        return Text("waiting for the mission...", style="italic")
    phase = snap.get("phase", "?")
    t = Text()
    t.append(f" {phase.upper()} ", _PHASE_STYLE.get(phase, "bold"))
    t.append(f"  step {snap.get('step')}  t={_v(snap.get('mission_time_s'))} s")
    if not snap.get("commanding", True):
        t.append("  APP NOT COMMANDING", "bold red")
    t.append(f'\n"{snap.get("instruction")}"  policy {snap.get("policy_name")}\n', "bold")
    for h in snap.get("phase_history", [])[-6:]:
        t.append(f"{_v(h.get('time_s'), '{:6.1f}')} s  {h['from']:>9} -> ", "grey70")
        t.append(f"{h['to']:<9}", _PHASE_STYLE.get(h["to"], ""))
        t.append(f" {h['reason']}\n")
    t.rstrip()
    return t


def vehicle_text(snap: dict[str, Any] | None) -> Text:
    v = (snap or {}).get("vehicle")
    if not v:
        return Text("no telemetry yet", style="italic")
    p = v["position_ned"]
    batt = v.get("battery")
    t = Text()
    t.append("position  ", "grey70")
    t.append(f"N {_v(p[0])}  E {_v(p[1])}  D {_v(p[2])} m\n")
    t.append("altitude  ", "grey70")
    t.append(f"{_v(v.get('altitude_m'))} m   climb {_v(v.get('climb_m_s'))} m/s\n")
    t.append("speed     ", "grey70")
    t.append(f"{_v(v.get('speed_m_s'))} m/s   heading {_v(v.get('heading_deg'), '{:.0f}')} deg\n")
    t.append("battery   ", "grey70")
    t.append(
        _v(None if batt is None else 100 * batt, "{:.0f}", " %"),
        "bold red" if batt is not None and batt < 0.25 else "",
    )
    t.append(f"  {_v(v.get('battery_v'), '{:.2f}', ' V')}\n")
    t.append("mode      ", "grey70")
    t.append(
        f"{v.get('flight_mode')}  {'armed' if v.get('armed') else 'disarmed'}  "
        f"{'in air' if v.get('in_air') else 'on ground'}"
    )
    return t


def setpoint_text(snap: dict[str, Any] | None) -> Text:
    sp = (snap or {}).get("setpoint")
    if not sp:
        return Text("no setpoint yet", style="italic")
    t = Text()
    t.append("setpoint  ", "grey70")
    t.append(
        f"fwd {_v(sp['forward_m_s'])}  right {_v(sp['right_m_s'])}  down {_v(sp['down_m_s'])} m/s  "
        f"yaw {_v(sp['yaw_rate_deg_s'])} deg/s\n"
    )
    t.append("envelope  ", "grey70")
    t.append(f" {sp['status'].upper()} ", _ENV_STYLE.get(sp["status"], ""))
    if sp.get("reasons"):
        t.append("  " + "; ".join(sp["reasons"])[:120], "yellow")
    return t


def policy_text(snap: dict[str, Any] | None) -> Text:
    p = (snap or {}).get("policy")
    if not p:
        return Text("policy not asked yet", style="italic")
    lat, dl = p.get("latency_s"), p.get("deadline_s")
    t = Text()
    t.append("latency   ", "grey70")
    t.append(
        _v(None if lat is None else 1000 * lat, "{:.1f}", " ms"),
        "bold red" if lat is not None and dl is not None and lat > dl else "",
    )
    t.append(
        f"  (deadline {_v(None if dl is None else 1000 * dl, '{:.0f}', ' ms')}, "
        f"misses {p.get('deadline_misses')})\n"
    )
    sp = p.get("stop_prob")
    t.append("stop p    ", "grey70")
    t.append(_v(sp, "{:.2f}"), "bold magenta" if sp is not None and sp > 0.5 else "")
    t.append(f"   grounded {p.get('grounded')}   conf {_v(p.get('confidence'), '{:.2f}')}\n")
    t.append("bank      ", "grey70")
    t.append(f"{'--' if p.get('bank') is None else p.get('bank')}")
    if p.get("flying"):
        t.append("   flying ", "grey70")
        t.append(str(p["flying"]), "bold")
    wp = p.get("waypoint")
    if wp:
        t.append(f"   waypoint dx {_v(wp['dx'])} dz {_v(wp['dz'])} dyaw {_v(wp['dyaw'], '{:.2f}')}")
    r = p.get("remote")
    if r:
        def ms(v: Any) -> str:
            return _v(None if v is None else 1000 * v, "{:.1f}", " ms")

        t.append("\nremote    ", "grey70")
        t.append(f"rtt {ms(r.get('rtt_s'))}  server {ms(r.get('infer_s'))}  link {ms(r.get('comm_s'))}"
                 f"  reconnects {r.get('reconnects')}")
    return t


# ---------------------------------------------------------------------------------------- the app
class MissionMonitor(App):
    """The dashboard. ``MissionMonitor(source)``; works headless with ``App.run_test()``."""

    TITLE = "flightapp mission monitor"
    CSS = """
    #main { height: 1fr; }
    #left { width: 1fr; min-width: 40; overflow-y: auto; }
    #right { width: 74; }
    .panel { border: round $accent; padding: 0 1; height: auto; }
    #views { height: 18; }
    .view { border: round $secondary; width: 36; height: 18; padding: 0 1; }
    #events { border: round $accent; height: 1fr; min-height: 5; }
    #status { height: 1; background: $boost; }
    """
    BINDINGS: ClassVar[list[Binding]] = [
        Binding("h", "command('hold')", "hold"),
        Binding("r", "command('resume')", "resume"),
        Binding("l", "command('land')", "land"),
        Binding("t", "command('takeover')", "take over"),
        Binding("q", "quit", "quit monitor"),
    ]

    def __init__(self, source: MonitorSource, refresh_s: float = 0.25) -> None:
        super().__init__()
        self.source = source
        self.refresh_s = refresh_s
        self.last_snapshot: dict[str, Any] | None = None
        self.sent: list[str] = []
        self._seen_events: set[tuple[Any, ...]] = set()
        self._image_step: int | None = None
        self._source_error: str | None = None

    def compose(self) -> ComposeResult:
        yield Header()
        with Horizontal(id="main"):
            with Vertical(id="left"):
                yield Static(id="phase", classes="panel")
                yield Static(id="vehicle", classes="panel")
                yield Static(id="setpoint", classes="panel")
                yield Static(id="policy", classes="panel")
            with Vertical(id="right"):
                with Horizontal(id="views"):
                    yield Static(image_to_text(None), id="front", classes="view")
                    yield Static(image_to_text(None), id="down", classes="view")
                yield RichLog(id="events", markup=False, wrap=True, max_lines=500)
        yield Static(id="status")
        yield Footer()

    async def on_mount(self) -> None:
        self.query_one("#front", Static).border_title = "front"
        self.query_one("#down", Static).border_title = "down"
        self.query_one("#events", RichLog).border_title = "events"
        try:
            await self.source.start()
        except (TimeoutError, OSError) as e:
            self._source_error = f"cannot reach the mission: {e}"
        self.refresh_view()
        self.set_interval(self.refresh_s, self.refresh_view)

    def refresh_view(self) -> None:
        snap = self.source.snapshot()
        if snap is not None:
            self.last_snapshot = snap
        snap = self.last_snapshot
        self.query_one("#phase", Static).update(phase_text(snap))
        self.query_one("#vehicle", Static).update(vehicle_text(snap))
        self.query_one("#setpoint", Static).update(setpoint_text(snap))
        self.query_one("#policy", Static).update(policy_text(snap))
        images = (snap or {}).get("images")
        if images and images.get("step") != self._image_step:
            self._image_step = images.get("step")
            for key in ("front", "down"):
                view = self.query_one(f"#{key}", Static)
                view.update(image_to_text(decode_thumbnail(images[key])))
                view.border_subtitle = f"step {images.get('step')}" + (
                    " +heatmap" if images.get("heatmap") else ""
                )
        log = self.query_one("#events", RichLog)
        for e in (snap or {}).get("events", []):
            key = (e.get("time_s"), e.get("level"), e.get("text"))
            if key in self._seen_events:
                continue
            self._seen_events.add(key)
            style = {"WARN": "yellow", "ERROR": "bold red"}.get(str(e.get("level")), "")
            log.write(
                Text(f"{_v(e.get('time_s'), '{:7.1f}')} s  {e.get('level'):<5} {e.get('text')}", style=style)
            )
        status = self._source_error or (
            "mission finished (q to close)" if self.source.finished else f"{self.source.description}"
        )
        sent = f"  | sent: {', '.join(self.sent[-4:])}" if self.sent else ""
        self.query_one("#status", Static).update(
            Text(f" {status}{sent}", style="bold" if self.source.finished else "")
        )

    async def action_command(self, cmd: str) -> None:
        if self.source.finished:
            self.notify(f"{cmd}: the mission is not running", severity="warning")
            return
        try:
            await self.source.command(cmd)
        except (ConnectionError, OSError, ValueError) as e:
            self.notify(f"{cmd} not sent: {e}", severity="error")
            return
        self.sent.append(cmd)
        self.refresh_view()

    async def action_quit(self) -> None:
        with contextlib.suppress(Exception):
            await self.source.stop()
        self.exit()


# ---------------------------------------------------------------------------------- entry points
async def fly_with_monitor(runner: Any, operator: Any = None):  # type: ignore[no-untyped-def]
    """Fly ``runner`` with the dashboard in this event loop (``flightapp mission ... --tui``).

    Quitting the monitor does not stop the mission: it flies on, and this returns its result.
    """
    task = asyncio.ensure_future(runner.run())
    app = MissionMonitor(LocalSource(runner, operator, task))
    try:
        await app.run_async()
    finally:
        result = await task
    return result


def run_monitor(port: int, host: str = "127.0.0.1") -> None:
    """The dashboard for a mission in another process (``flightapp monitor --port P``)."""
    MissionMonitor(RemoteSource(port, host)).run()
