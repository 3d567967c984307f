"""Leads: breaking off a search pattern for what the policy saw (pure logic, no I/O).

FreqNav learned to look for its target inside the area the direction prior points at, because in
training the prior always pointed at the target. During a search (no area given) the prior points
at the pattern's next point instead, so the model flies past a target it sees outside that area.
Its target-mask head still says where it sees the named object; the app projects the mask's peak
onto the ground (a `Sighting`) and, once two sightings in a row agree, re-centres the prior on
them: a lead. The prior then looks as it did in training, and the policy approaches, descends and
stops by itself. A lead that stops being seen, or that the vehicle has hovered over without the
policy stopping, is dropped and remembered, and the search pattern resumes where it was.

The same tracker serves a policy stuck over an object the landing check keeps refusing (with an
area given or not): the refused spots are remembered like dropped leads, and the surest place the
mask sees the named object away from them becomes the lead (flightapp/flight/runner.py).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from mission.spec import RoughTarget

# Event kinds for the flight log: the values of flightapp/logs/schema.py EventKind, which this pure
# module cannot import.
LEAD_STARTED = "lead_started"
LEAD_DROPPED = "lead_dropped"


@dataclass(frozen=True)
class LeadsConfig:
    """The lead tracker's tuning, and how the policy's target mask becomes sightings for it
    (flightapp/freqnav/sighting.py): mission TOML ``[config.leads]``."""

    #: A mask cell scoring below this is not a sighting (a truck 80 m out scores ~0.3-0.5).
    sight_prob: float = 0.3
    #: Ground fixes farther out than this (m) are too coarse to follow: one mask row spans tens of metres.
    sight_max_range_m: float = 120.0
    #: A cell's ray must point at least this far down (z of the unit-less body ray, about 3 deg below
    #: the horizon) to have a ground fix at all.
    sight_min_ray_down: float = 0.05
    #: At most this many places seen per answer, surest first.
    max_sightings: int = 4
    #: Sightings of one object fall within this distance (m) of each other.
    gate_m: float = 30.0
    #: Consecutive agreeing sightings that start a lead during a search.
    confirm_sightings: int = 2
    #: Radius (m) of the prior's area around a lead, as in training.
    area_radius_m: float = 40.0
    #: Answers without a supporting sighting before a lead is dropped.
    patience_steps: int = 8
    #: Within this distance (m) of a lead the vehicle is over it.
    overhead_m: float = 15.0
    #: Answers over a lead without a stop before it is dropped: the policy does not want it.
    overhead_steps: int = 20
    #: Sightings within this distance (m) of a dropped lead or a refused stop are ignored; places seen
    #: in one answer are at least this far apart.
    rejected_m: float = 25.0
    #: Fraction of the way a down-view sighting moves the lead toward it (nadir fixes are sharp).
    down_view_weight: float = 0.6
    #: Fraction of the way a front-view sighting moves the lead toward it.
    front_view_weight: float = 0.3


@dataclass(frozen=True)
class Sighting:
    """Where the policy's target mask puts the named object on the ground, and how sure it is."""

    north_m: float
    east_m: float
    prob: float
    view: str  # "front" or "down"


@dataclass(frozen=True)
class LeadEvent:
    """A lead started or dropped, for the flight log: its kind, a line for people, and its fields."""

    kind: str  # LEAD_STARTED or LEAD_DROPPED
    text: str
    fields: dict[str, object]


@dataclass
class Lead:
    north_m: float
    east_m: float
    missed: int = 0
    overhead: int = 0


@dataclass
class LeadTracker:
    """Turns the policy's sightings into at most one lead at a time; `update` once per answer."""

    config: LeadsConfig = LeadsConfig()
    lead: Lead | None = None
    rejected: list[tuple[float, float]] = field(default_factory=list)
    _candidate: Sighting | None = None
    _agreeing: int = 0

    def area(self) -> RoughTarget | None:
        """The lead as a rough target area for the prior, or None while there is none."""
        if self.lead is None:
            return None
        return RoughTarget(north_m=self.lead.north_m, east_m=self.lead.east_m,
                           radius_m=self.config.area_radius_m)

    def update(self, sightings: Sequence[Sighting], north_m: float, east_m: float,
               confirm: int | None = None) -> LeadEvent | None:
        """Take one answer's sightings (surest first; none: nothing seen) at the vehicle's position: the
        first usable one counts, and ``confirm`` agreeing ones in a row (default: the config's
        confirm_sightings) start a lead. Returns the event when a lead starts or is dropped."""
        cfg = self.config
        if confirm is None:
            confirm = cfg.confirm_sightings
        s = next((x for x in sightings if self._usable(x, north_m, east_m)), None)
        if self.lead is None:
            return self._confirm(s, confirm)
        lead = self.lead
        if s is not None and math.dist((s.north_m, s.east_m), (lead.north_m, lead.east_m)) < cfg.gate_m:
            w = cfg.down_view_weight if s.view == "down" else cfg.front_view_weight
            lead.north_m += w * (s.north_m - lead.north_m)
            lead.east_m += w * (s.east_m - lead.east_m)
            lead.missed = 0
        else:
            lead.missed += 1
        close = math.dist((north_m, east_m), (lead.north_m, lead.east_m)) < cfg.overhead_m
        lead.overhead = lead.overhead + 1 if close else 0
        if lead.missed >= cfg.patience_steps:
            return self._drop(f"not seen for {lead.missed} answers", "unseen", lead.missed)
        if lead.overhead >= cfg.overhead_steps:
            return self._drop(f"{lead.overhead} answers over it without a stop", "no_stop", lead.overhead)
        return None

    def refuse(self, north_m: float, east_m: float) -> None:
        """A stop here was refused by the landing check: sightings near it are not followed any more."""
        self.rejected.append((north_m, east_m))

    def _usable(self, s: Sighting, north_m: float, east_m: float) -> bool:
        cfg = self.config
        if not (s.prob >= cfg.sight_prob and math.isfinite(s.north_m) and math.isfinite(s.east_m)):
            return False
        if math.dist((s.north_m, s.east_m), (north_m, east_m)) > cfg.sight_max_range_m:
            return False
        return all(math.dist((s.north_m, s.east_m), (n, e)) >= cfg.rejected_m for n, e in self.rejected)

    def _confirm(self, s: Sighting | None, confirm: int) -> LeadEvent | None:
        c = self._candidate
        if s is None:
            self._candidate, self._agreeing = None, 0
            return None
        if c is not None and math.dist((s.north_m, s.east_m), (c.north_m, c.east_m)) < self.config.gate_m:
            self._agreeing += 1
            s = Sighting((c.north_m + s.north_m) / 2, (c.east_m + s.east_m) / 2, s.prob, s.view)
        else:
            self._agreeing = 1
        self._candidate = s
        if self._agreeing < confirm:
            return None
        self.lead = Lead(s.north_m, s.east_m)
        self._candidate, self._agreeing = None, 0
        return LeadEvent(LEAD_STARTED,
                         f"following a sighting of the target at ({s.north_m:.0f}, {s.east_m:.0f}) m "
                         f"({s.view} view, p={s.prob:.2f})",
                         {"north_m": s.north_m, "east_m": s.east_m, "view": s.view, "prob": s.prob})

    def _drop(self, why: str, reason: str, answers: int) -> LeadEvent:
        """reason: "unseen" (not seen for `answers` answers) or "no_stop" (`answers` answers over it)."""
        assert self.lead is not None
        n, e = self.lead.north_m, self.lead.east_m
        self.rejected.append((n, e))
        self.lead = None
        return LeadEvent(LEAD_DROPPED,
                         f"sighting at ({n:.0f}, {e:.0f}) m dropped: {why}; back to the search pattern",
                         {"north_m": n, "east_m": e, "reason": reason, "answers": answers})
