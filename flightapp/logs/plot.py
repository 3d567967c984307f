"""A one-page flight figure in the manner of PX4 Flight Review (matplotlib, Agg: no display needed).

Left: the top-down trajectory coloured by mission phase, with the target, the distractors and
where safety events happened. Right: altitude, horizontal speed and vertical speed over time
(setpoint requested / sent after the envelope vs the vehicle's actual), the phases shaded behind
and red marks at safety events (envelope clips and hard violations, takeovers, deadline misses);
below, the policy latency histogram with its deadline, and the ten-second summary as text.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from flightapp.common.errors import UserError
from flightapp.logs import review

__all__ = ["PHASE_COLOURS", "plot"]

PHASE_COLOURS = {
    "preflight": "#9e9e9e",
    "takeoff": "#1f77b4",
    "search": "#ff7f0e",
    "reach": "#2ca02c",
    "land": "#9467bd",
    "landed": "#8c564b",
    "hold": "#e6b800",
    "takeover": "#d62728",
    "abort": "#e377c2",
}
_OBJECT_COLOURS = {
    "red": "#d62728",
    "blue": "#1f77b4",
    "green": "#2ca02c",
    "white": "#f0f0f0",
    "black": "#202020",
    "yellow": "#ffd700",
    "orange": "#ff8c00",
    "silver": "#b0b0b0",
    "grey": "#808080",
    "gray": "#808080",
}


def _phase_spans(data, start_t: float, end_t: float) -> list[tuple[float, float, str]]:  # type: ignore[no-untyped-def]
    """(t0, t1, phase) over the log, from the transitions (time relative to the mission start)."""
    spans: list[tuple[float, float, str]] = []
    cur, t_cur = "preflight", start_t
    for t, m in data.transitions:
        if t > t_cur:
            spans.append((t_cur - start_t, t - start_t, cur))
        cur, t_cur = str(m.get("to")), t
    if end_t > t_cur:
        spans.append((t_cur - start_t, end_t - start_t, cur))
    return spans


def _shade(ax, spans) -> None:  # type: ignore[no-untyped-def]
    for t0, t1, ph in spans:
        ax.axvspan(t0, t1, color=PHASE_COLOURS.get(ph, "#cccccc"), alpha=0.12, lw=0)


def _event_times(data, start_t: float) -> dict[str, list[float]]:  # type: ignore[no-untyped-def]
    ev: dict[str, list[float]] = {"hard_violation": [], "clipped": [], "takeover": [], "deadline miss": []}
    for t, sp in data.setpoints:
        status = sp.get("status")
        if status in ("hard_violation", "clipped"):
            ev[status].append(t - start_t)
    for t, _ in data.operator:
        ev["takeover"].append(t - start_t)
    for t, p in data.policy:
        if not p.get("answered"):
            ev["deadline miss"].append(t - start_t)
    return ev


def _marks(ax, ev: dict[str, list[float]], legend: bool = False) -> None:  # type: ignore[no-untyped-def]
    """Safety events as red marks along the bottom of a time axis (clips small, the rest tall)."""
    styles = {
        "clipped": {"marker": "|", "ms": 6, "alpha": 0.5},
        "hard_violation": {"marker": "X", "ms": 9},
        "takeover": {"marker": "v", "ms": 10},
        "deadline miss": {"marker": "D", "ms": 6},
    }
    for kind, ts in ev.items():
        if ts:
            ax.plot(
                ts,
                np.zeros(len(ts)),
                ls="none",
                color="red",
                transform=ax.get_xaxis_transform(),
                clip_on=False,
                label=f"{kind} ({len(ts)})" if legend else None,
                **styles[kind],
            )


def plot(data_or_path, out: str | Path, summary: dict[str, Any] | None = None) -> Path:  # type: ignore[no-untyped-def]
    """Draw the review figure of a log (path or flightapp.logs.review.FlightData) into ``out`` (PNG)."""
    # deferred: matplotlib is the [review] extra, and it must be told its backend before pyplot loads
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Patch

    data = review.load(data_or_path) if isinstance(data_or_path, (str, Path)) else data_or_path
    summary = summary or review.summarise_data(data)
    out = Path(out)
    if out.parent and not out.parent.exists():
        raise UserError(f"cannot write plot {out}: directory {out.parent} does not exist")

    start_t = data.topic_times.get("/mission/spec", [0.0])[0]
    end_t = data.t(data.end_ns)
    spans = _phase_spans(data, start_t, end_t)
    ev = _event_times(data, start_t)

    st_t = np.array([t - start_t for t, _ in data.states])
    pos = (
        np.array([s["position_ned"] for _, s in data.states], dtype=float)
        if data.states
        else np.zeros((0, 3))
    )
    vel = (
        np.array([s["velocity_ned"] for _, s in data.states], dtype=float)
        if data.states
        else np.zeros((0, 3))
    )
    alt = np.array(
        [review._altitude(s) if review._altitude(s) is not None else np.nan for _, s in data.states]
    )
    phase_of = [str(s.get("phase", "")) for _, s in data.states]

    fig = plt.figure(figsize=(17, 10), dpi=100)
    gs = fig.add_gridspec(
        4,
        2,
        width_ratios=[1.05, 1.4],
        height_ratios=[1, 1, 1, 1.05],
        hspace=0.42,
        wspace=0.16,
        left=0.05,
        right=0.98,
        top=0.92,
        bottom=0.06,
    )
    verdict = "SUCCESS" if summary.get("success") else "FAILED"
    title = (
        f'{verdict}: "{summary.get("instruction")}" | policy {summary.get("policy")} | '
        f"{summary.get('final_phase')}: {summary.get('reason')}"
    )
    fig.suptitle(
        title, fontsize=14, fontweight="bold", color="#1a7f1a" if summary.get("success") else "#b00000"
    )
    if not summary.get("finalised"):
        fig.text(
            0.5,
            0.945,
            "SALVAGED LOG (not finalised): reviewed up to where it ends",
            ha="center",
            fontsize=11,
            color="#b00000",
        )

    # ---- top-down trajectory --------------------------------------------------------------------
    ax = fig.add_subplot(gs[0:3, 0])
    ax.set_title("Trajectory (top-down, north up)")
    scenario = data.scenario
    world = None
    if scenario is not None:
        try:
            world = scenario.world()
        except Exception:  # noqa: BLE001 - a world that cannot be rebuilt only loses the map background
            world = None
    extent_pts = [pos[:, :2]] if len(pos) else []
    if world is not None:
        for o in world.objects:
            c = _OBJECT_COLOURS.get(o.colour, "#777777")
            if o.is_target:
                continue
            ax.plot(o.east, o.north, "s", ms=6, mfc=c, mec="black", mew=0.6, alpha=0.8)
        ax.plot([], [], "s", ms=6, mfc="#bbbbbb", mec="black", label="distractors")
    target = summary.get("target")
    if target is not None:
        tn, te = target["north_m"], target["east_m"]
        ax.add_patch(Circle((te, tn), review.SUCCESS_RADIUS_M, fill=False, ls="--", ec="#d62728", lw=1.2))
        ax.plot(te, tn, "*", ms=20, mfc="#d62728", mec="black", label=f"target: {target['description']}")
        extent_pts.append(np.array([[tn, te]]))
    elif world is not None and not world.target_present:
        ax.plot(
            world.target_east,
            world.target_north,
            "x",
            ms=12,
            color="#d62728",
            label="target position (absent)",
        )
        extent_pts.append(np.array([[world.target_north, world.target_east]]))
    if len(pos) > 1:
        seg = np.stack([pos[:-1, [1, 0]], pos[1:, [1, 0]]], axis=1)
        colours = [PHASE_COLOURS.get(p, "#333333") for p in phase_of[1:]]
        ax.add_collection(LineCollection(seg, colors=colours, linewidths=2.4))
        ax.plot(pos[0, 1], pos[0, 0], "o", ms=9, mfc="white", mec="black", label="start")
        ax.plot(pos[-1, 1], pos[-1, 0], "o", ms=9, mfc="black", mec="black", label="end")
        # safety events on the path: nearest vehicle state in time
        bad = sorted(ev["hard_violation"] + ev["takeover"] + ev["deadline miss"])
        if bad and len(st_t):
            idx = np.clip(np.searchsorted(st_t, bad), 0, len(st_t) - 1)
            ax.plot(pos[idx, 1], pos[idx, 0], "X", ms=10, color="red", mec="black", label="safety event")
    if extent_pts:
        allp = np.concatenate(extent_pts)
        lo, hi = allp.min(axis=0) - 30, allp.max(axis=0) + 30
        c, half = (lo + hi) / 2, max(hi - lo) / 2
        ax.set_xlim(c[1] - half, c[1] + half)
        ax.set_ylim(c[0] - half, c[0] + half)
    ax.set_aspect("equal")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.grid(alpha=0.3)
    seen = [p for p in PHASE_COLOURS if p in set(phase_of)]
    handles, _ = ax.get_legend_handles_labels()
    handles += [Line2D([0], [0], color=PHASE_COLOURS[p], lw=3, label=p) for p in seen]
    ax.legend(handles=handles, loc="best", fontsize=9, framealpha=0.85)

    # ---- time series ----------------------------------------------------------------------------
    sp_t = np.array([t - start_t for t, _ in data.setpoints])

    def sp(key: str, which: str) -> np.ndarray:
        return np.array([float(s.get(which, {}).get(key, np.nan) or 0.0) for _, s in data.setpoints])

    ax_alt = fig.add_subplot(gs[0, 1])
    _shade(ax_alt, spans)
    ax_alt.plot(st_t, alt, color="black", lw=1.6, label="altitude (actual)")
    spec_env = (data.spec or {}).get("envelope", {})
    if spec_env.get("ceiling_m"):
        ax_alt.axhline(spec_env["ceiling_m"], color="red", ls=":", lw=1, label="ceiling")
    if spec_env.get("altitude_floor_m"):
        ax_alt.axhline(spec_env["altitude_floor_m"], color="red", ls="--", lw=0.8, alpha=0.6, label="floor")
    ax_alt.set_ylabel("altitude [m]")
    ax_alt.set_title("Altitude")
    _marks(ax_alt, ev)
    ax_alt.legend(loc="upper right", fontsize=8, ncol=3)

    ax_spd = fig.add_subplot(gs[1, 1], sharex=ax_alt)
    _shade(ax_spd, spans)
    if len(sp_t):
        ax_spd.plot(
            sp_t,
            np.hypot(sp("forward_m_s", "requested"), sp("right_m_s", "requested")),
            color="#ff7f0e",
            lw=1,
            ls="--",
            alpha=0.8,
            label="requested",
        )
        ax_spd.plot(
            sp_t,
            np.hypot(sp("forward_m_s", "sent"), sp("right_m_s", "sent")),
            color="#1f77b4",
            lw=1.4,
            label="setpoint sent",
        )
    if len(vel):
        ax_spd.plot(st_t, np.hypot(vel[:, 0], vel[:, 1]), color="black", lw=1.4, label="actual")
    if spec_env.get("max_horizontal_speed_m_s"):
        ax_spd.axhline(spec_env["max_horizontal_speed_m_s"], color="red", ls=":", lw=1, label="limit")
    ax_spd.set_ylabel("[m/s]")
    ax_spd.set_title("Horizontal speed: setpoint vs actual")
    top = spec_env.get("max_horizontal_speed_m_s")
    if top:
        ax_spd.set_ylim(0, top * 2.2)  # a runaway request would squash the plot; it still shows as clipped
    _marks(ax_spd, ev, legend=True)
    ax_spd.legend(loc="upper right", fontsize=8, ncol=4)

    ax_vz = fig.add_subplot(gs[2, 1], sharex=ax_alt)
    _shade(ax_vz, spans)
    if len(sp_t):
        ax_vz.plot(
            sp_t, -sp("down_m_s", "requested"), color="#ff7f0e", lw=1, ls="--", alpha=0.8, label="requested"
        )
        ax_vz.plot(sp_t, -sp("down_m_s", "sent"), color="#1f77b4", lw=1.4, label="setpoint sent")
    if len(vel):
        ax_vz.plot(st_t, -vel[:, 2], color="black", lw=1.4, label="actual")
    ax_vz.set_ylabel("climb [m/s]")
    ax_vz.set_xlabel("time since mission start [s]")
    ax_vz.set_title("Vertical speed (up positive): setpoint vs actual")
    if spec_env.get("max_climb_speed_m_s") and spec_env.get("max_descent_speed_m_s"):
        ax_vz.set_ylim(-2.2 * spec_env["max_descent_speed_m_s"], 2.2 * spec_env["max_climb_speed_m_s"])
    _marks(ax_vz, ev)
    ax_vz.legend(loc="upper right", fontsize=8, ncol=3)
    phase_handles = [
        Patch(color=PHASE_COLOURS[p], alpha=0.35, label=p)
        for p, _ in dict.fromkeys((s[2], None) for s in spans)
    ]
    ax_alt.legend(
        handles=ax_alt.get_legend_handles_labels()[0] + phase_handles, loc="upper right", fontsize=8, ncol=4
    )
    for a in (ax_alt, ax_spd, ax_vz):
        a.grid(alpha=0.3)
        a.set_xlim(0, max(end_t - start_t, 1.0))

    # ---- latency histogram ----------------------------------------------------------------------
    ax_lat = fig.add_subplot(gs[3, 1])
    lat_ms = np.array(
        [1000 * float(p["latency_s"]) for _, p in data.policy if p.get("latency_s") is not None]
    )
    lat = summary["latency"]
    deadline_ms = None if lat.get("deadline_s") is None else 1000 * float(lat["deadline_s"])
    off_scale = False
    if len(lat_ms):
        top = float(lat_ms.max())
        # Far below the deadline, a shared axis would squash every bar into one: zoom, say where it is.
        off_scale = deadline_ms is not None and top < 0.25 * deadline_ms
        hi = (top * 1.1 if off_scale else max(top, deadline_ms or 0.0) * 1.05) or 1.0
        ax_lat.hist(lat_ms, bins=np.linspace(0, hi, 40), color="#1f77b4", edgecolor="white")
    if deadline_ms is not None and not off_scale:
        ax_lat.axvline(deadline_ms, color="red", lw=2, label=f"deadline {deadline_ms:.0f} ms")
    elif deadline_ms is not None:
        ax_lat.plot([], [], color="red", lw=2, label=f"deadline {deadline_ms:.0f} ms (off scale, right)")
        ax_lat.annotate(
            "",
            xy=(1.0, 0.5),
            xytext=(0.93, 0.5),
            xycoords="axes fraction",
            arrowprops={"arrowstyle": "->", "color": "red", "lw": 2},
        )
    ax_lat.set_title(
        f"Policy latency: p50 {_ms(lat.get('p50'))}, p95 {_ms(lat.get('p95'))}, "
        f"max {_ms(lat.get('max'))}; {lat.get('deadline_misses', 0)} deadline misses of {lat.get('n')}"
    )
    ax_lat.set_xlabel("latency [ms]")
    ax_lat.set_ylabel("steps")
    ax_lat.grid(alpha=0.3)
    if deadline_ms is not None:
        ax_lat.legend(loc="upper right", fontsize=8)

    # ---- the ten-second summary -----------------------------------------------------------------
    ax_txt = fig.add_subplot(gs[3, 0])
    ax_txt.axis("off")
    b = summary["battery"]
    env = summary["envelope"]
    rows = [
        ("distance to target", _m(summary.get("distance_to_target_m"))),
        ("landing error", _m(summary.get("landing_error_m"))),
        ("duration / path", f"{_num(summary.get('duration_s'))} s / {_num(summary.get('path_length_m'))} m"),
        (
            "max altitude / speed",
            f"{_num(summary.get('max_altitude_m'))} m / {_num(summary.get('max_speed_m_s'))} m/s",
        ),
        ("battery", f"{_pct(b.get('start'))} -> {_pct(b.get('end'))}"),
        (
            "envelope",
            f"{env['clipped']} clipped, {env['hard_violation']} hard of {env['setpoints']} setpoints",
        ),
        ("takeovers", str(len(summary.get("takeovers", [])))),
        ("log", "finalised" if summary.get("finalised") else "SALVAGED (truncated)"),
    ]
    for i, (k, v) in enumerate(rows):
        y = 0.95 - i * 0.12
        ax_txt.text(0.0, y, k, fontsize=11, color="#555555", transform=ax_txt.transAxes, va="top")
        ax_txt.text(0.36, y, v, fontsize=11, fontweight="bold", transform=ax_txt.transAxes, va="top")

    try:
        fig.savefig(out, format="png")
    except OSError as e:
        raise UserError(f"cannot write plot {out}: {e.strerror or e}") from None
    finally:
        plt.close(fig)
    return out


def _ms(v: float | None) -> str:
    if v is None:
        return "n/a"
    return f"{1000 * v:.1f} ms" if v >= 0.001 else f"{1000 * v:.3f} ms"


def _m(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.1f} m"


def _num(v: float | None) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.1f}"


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.0f} %"
