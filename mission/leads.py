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

SIGHT_PROB = 0.3  # a mask peak below this is not a sighting (a truck 80 m out scores ~0.3-0.5)
SIGHT_MAX_RANGE_M = 120.0  # front-view fixes farther out are too coarse (one mask row spans tens of m)
LEAD_GATE_M = 30.0  # sightings of one object fall within this of each other
LEAD_CONFIRM = 2  # consecutive agreeing sightings to follow one
LEAD_AREA_RADIUS_M = 40.0  # the prior's area radius, as in training
LEAD_PATIENCE_STEPS = 8  # answers without a supporting sighting before the lead is dropped
LEAD_OVERHEAD_M = 15.0
LEAD_OVERHEAD_STEPS = 20  # answers this close to the lead without a stop: the policy does not want it
REJECTED_M = 25.0  # sightings this close to a dropped lead or a refused stop are ignored
LEAD_EVENT = "following a sighting"  # how a lead's event begins (flightapp review counts them)
MAX_SIGHTINGS = 4  # places per answer (flightapp/freqnav/sighting.py mask_sightings)
NEAR_WEIGHT, FAR_WEIGHT = 0.6, 0.3  # how far a new sighting moves the lead: nadir fixes are sharper


@dataclass(frozen=True)
class Sighting:
    """Where the policy's target mask puts the named object on the ground, and how sure it is."""

    north_m: float
    east_m: float
    prob: float
    view: str  # "front" or "down"


@dataclass
class Lead:
    north_m: float
    east_m: float
    missed: int = 0
    overhead: int = 0


@dataclass
class LeadTracker:
    """Turns the policy's sightings into at most one lead at a time; `update` once per answer."""

    lead: Lead | None = None
    rejected: list[tuple[float, float]] = field(default_factory=list)
    _candidate: Sighting | None = None
    _agreeing: int = 0

    def area(self) -> RoughTarget | None:
        """The lead as a rough target area for the prior, or None while there is none."""
        if self.lead is None:
            return None
        return RoughTarget(north_m=self.lead.north_m, east_m=self.lead.east_m, radius_m=LEAD_AREA_RADIUS_M)

    def update(self, sightings: Sequence[Sighting], north_m: float, east_m: float,
               confirm: int = LEAD_CONFIRM) -> str | None:
        """Take one answer's sightings (surest first; none: nothing seen) at the vehicle's position: the
        first usable one counts, and ``confirm`` agreeing ones in a row start a lead. Returns an event
        text when a lead starts or is dropped."""
        s = next((x for x in sightings if self._usable(x, north_m, east_m)), None)
        if self.lead is None:
            return self._confirm(s, confirm)
        lead = self.lead
        if s is not None and math.dist((s.north_m, s.east_m), (lead.north_m, lead.east_m)) < LEAD_GATE_M:
            w = NEAR_WEIGHT if s.view == "down" else FAR_WEIGHT
            lead.north_m += w * (s.north_m - lead.north_m)
            lead.east_m += w * (s.east_m - lead.east_m)
            lead.missed = 0
        else:
            lead.missed += 1
        close = math.dist((north_m, east_m), (lead.north_m, lead.east_m)) < LEAD_OVERHEAD_M
        lead.overhead = lead.overhead + 1 if close else 0
        if lead.missed >= LEAD_PATIENCE_STEPS:
            return self._drop(f"not seen for {lead.missed} answers")
        if lead.overhead >= LEAD_OVERHEAD_STEPS:
            return self._drop(f"{lead.overhead} answers over it without a stop")
        return None

    def refuse(self, north_m: float, east_m: float) -> None:
        """A stop here was refused by the landing check: sightings near it are not followed any more."""
        self.rejected.append((north_m, east_m))

    def _usable(self, s: Sighting, north_m: float, east_m: float) -> bool:
        if not (s.prob >= SIGHT_PROB and math.isfinite(s.north_m) and math.isfinite(s.east_m)):
            return False
        if math.dist((s.north_m, s.east_m), (north_m, east_m)) > SIGHT_MAX_RANGE_M:
            return False
        return all(math.dist((s.north_m, s.east_m), (n, e)) >= REJECTED_M for n, e in self.rejected)

    def _confirm(self, s: Sighting | None, confirm: int) -> str | None:
        c = self._candidate
        if s is None:
            self._candidate, self._agreeing = None, 0
            return None
        if c is not None and math.dist((s.north_m, s.east_m), (c.north_m, c.east_m)) < LEAD_GATE_M:
            self._agreeing += 1
            s = Sighting((c.north_m + s.north_m) / 2, (c.east_m + s.east_m) / 2, s.prob, s.view)
        else:
            self._agreeing = 1
        self._candidate = s
        if self._agreeing < confirm:
            return None
        self.lead = Lead(s.north_m, s.east_m)
        self._candidate, self._agreeing = None, 0
        return (f"{LEAD_EVENT} of the target at ({s.north_m:.0f}, {s.east_m:.0f}) m "
                f"({s.view} view, p={s.prob:.2f})")

    def _drop(self, why: str) -> str:
        assert self.lead is not None
        n, e = self.lead.north_m, self.lead.east_m
        self.rejected.append((n, e))
        self.lead = None
        return f"sighting at ({n:.0f}, {e:.0f}) m dropped: {why}; back to the search pattern"
