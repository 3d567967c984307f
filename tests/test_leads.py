"""Leads: following the policy's sightings during a search (pure logic)."""

from __future__ import annotations

import math

import numpy as np

from flightapp.freqnav.sighting import mask_sighting, mask_sightings
from mission.leads import (
    LEAD_DROPPED,
    LEAD_STARTED,
    LeadsConfig,
    LeadTracker,
    Sighting,
)
from sim.camera import DOWN_CAMERA, FRONT_CAMERA

LEADS = LeadsConfig()


def _s(n: float, e: float, p: float = 0.8, view: str = "front") -> tuple[Sighting]:
    """One answer that sees one place."""
    return (Sighting(n, e, p, view),)


def test_two_agreeing_sightings_start_a_lead_at_their_mean() -> None:
    t = LeadTracker()
    assert t.update(_s(50.0, 10.0), 0.0, 0.0) is None and t.area() is None
    event = t.update(_s(54.0, 14.0), 5.0, 0.0)
    assert event is not None and event.kind == LEAD_STARTED
    assert event.fields == {"north_m": 52.0, "east_m": 12.0, "view": "front", "prob": 0.8}
    area = t.area()
    assert area is not None and (area.north_m, area.east_m) == (52.0, 12.0) and area.radius_m == 40.0


def test_weak_far_or_scattered_sightings_start_nothing() -> None:
    t = LeadTracker()
    for k in range(6):
        t.update(_s(50.0, 0.0, p=LEADS.sight_prob - 0.05), 0.0, 0.0)
        t.update(_s(300.0, 0.0), 0.0, 0.0)  # beyond sight_max_range_m
        t.update(_s(40.0 + 60.0 * (k % 2), 0.0), 0.0, 0.0)  # alternating 60 m apart
    assert t.area() is None
    t.update((), 0.0, 0.0)
    t.update(_s(40.0, 0.0), 0.0, 0.0)
    t.update((), 0.0, 0.0)  # a gap resets the count
    t.update(_s(40.0, 0.0), 0.0, 0.0)
    assert t.area() is None


def test_a_lead_moves_toward_new_sightings_more_for_the_nadir_view() -> None:
    t = LeadTracker()
    t.update(_s(50.0, 0.0), 0.0, 0.0)
    t.update(_s(50.0, 0.0), 0.0, 0.0)
    t.update(_s(60.0, 0.0, view="front"), 10.0, 0.0)
    assert math.isclose(t.area().north_m, 53.0)  # type: ignore[union-attr]
    t.update(_s(63.0, 0.0, view="down"), 20.0, 0.0)
    assert math.isclose(t.area().north_m, 59.0)  # type: ignore[union-attr]
    t.update(_s(150.0, 0.0), 30.0, 0.0)  # outside the gate: not this object
    assert math.isclose(t.area().north_m, 59.0)  # type: ignore[union-attr]


def test_an_unseen_lead_is_dropped_and_its_place_ignored_afterwards() -> None:
    t = LeadTracker()
    t.update(_s(50.0, 0.0), 0.0, 0.0)
    t.update(_s(50.0, 0.0), 0.0, 0.0)
    events = [t.update((), 0.0, 0.0) for _ in range(LEADS.patience_steps)]
    assert all(x is None for x in events[:-1]) and events[-1] is not None and events[-1].kind == LEAD_DROPPED
    assert events[-1].fields == {"north_m": 50.0, "east_m": 0.0, "reason": "unseen",
                                 "answers": LEADS.patience_steps}
    assert t.area() is None and t.rejected == [(50.0, 0.0)]
    for _ in range(4):
        t.update(_s(55.0, 5.0), 0.0, 0.0)  # the same place again: ignored
    assert t.area() is None
    t.update(_s(-50.0, 0.0), 0.0, 0.0)
    t.update(_s(-50.0, 0.0), 0.0, 0.0)  # somewhere else: followed
    assert t.area() is not None


def test_a_lead_hovered_over_without_a_stop_is_dropped() -> None:
    t = LeadTracker()
    t.update(_s(50.0, 0.0), 0.0, 0.0)
    t.update(_s(50.0, 0.0), 0.0, 0.0)
    events = [t.update(_s(50.0, 0.0, view="down"), 48.0, 0.0) for _ in range(LEADS.overhead_steps)]
    assert events[-1] is not None and events[-1].kind == LEAD_DROPPED
    assert events[-1].fields["reason"] == "no_stop" and events[-1].fields["answers"] == LEADS.overhead_steps
    assert t.area() is None


def test_mask_sighting_projects_the_peak_cell_onto_the_ground() -> None:
    # Nadir view: straight below, offset to the right (east at yaw 0) and back (south).
    mask = np.zeros((16, 8))
    mask[8 + 3, 6] = 0.9
    s = mask_sighting(mask, np.array([10.0, 20.0, -30.0]), 0.0, 30.0)
    assert s is not None and s.view == "down" and s.prob == 0.9
    u, v = 6.5 * 28 - 0.5, 3.5 * 28 - 0.5
    assert math.isclose(s.east_m - 20.0, (u - DOWN_CAMERA.cx) / DOWN_CAMERA.fx * 30.0, rel_tol=1e-6)
    assert math.isclose(s.north_m - 10.0, -(v - DOWN_CAMERA.cy) / DOWN_CAMERA.fy * 30.0, rel_tol=1e-6)
    # Front view, heading east, the cell just left of centre one row below the optical axis: ahead
    # (east) at the range the depression angle gives, a little to the left (north).
    mask = np.zeros((16, 8))
    mask[4, 3] = 0.7
    s = mask_sighting(mask, np.zeros(3), math.pi / 2, 25.0)
    assert s is not None and s.view == "front"
    depression = math.radians(25.0) + math.atan2(4.5 * 28 - 0.5 - FRONT_CAMERA.cy, FRONT_CAMERA.fy)
    assert math.isclose(s.east_m, 25.0 / math.tan(depression), rel_tol=0.02)
    assert 0.1 * s.east_m < s.north_m < 0.2 * s.east_m  # half a cell: atan(14 / 112) off the axis


def test_mask_sighting_skips_cells_beyond_range_for_a_nearer_one() -> None:
    mask = np.zeros((16, 8))
    mask[0, 2] = 0.95  # above the horizon: no ground fix
    mask[2, 4] = 0.9  # a few degrees below it: hundreds of metres out at 25 m altitude
    mask[5, 1] = 0.4
    s = mask_sighting(mask, np.zeros(3), 0.0, 25.0)
    assert s is not None and s.prob == 0.4 and 0.0 < s.north_m < 40.0 and s.east_m < 0.0
    assert mask_sighting(np.where(np.arange(16)[:, None] < 3, 0.9, 0.0), np.zeros(3), 0.0, 25.0).prob == 0.0


def test_a_refused_spot_is_passed_over_for_the_next_place_the_mask_sees() -> None:
    t = LeadTracker()
    t.refuse(50.0, 0.0)
    car, truck = Sighting(52.0, 3.0, 0.9, "front"), Sighting(10.0, 80.0, 0.5, "front")
    t.update((car, truck), 0.0, 0.0)
    text = t.update((car, truck), 0.0, 0.0)
    area = t.area()
    assert text is not None and area is not None and (area.north_m, area.east_m) == (10.0, 80.0)
    # one sighting is enough when asked (a vehicle stuck over a refused object rarely sees another twice)
    t = LeadTracker()
    t.refuse(50.0, 0.0)
    assert t.update((car,), 0.0, 0.0, confirm=1) is None and t.area() is None  # the refused place: ignored
    assert t.update((car, truck), 0.0, 0.0, confirm=1) is not None and t.area() is not None
    # without the refusal the surer place is followed
    t = LeadTracker()
    t.update((car, truck), 0.0, 0.0)
    t.update((car, truck), 0.0, 0.0)
    assert t.area() is not None and (t.area().north_m, t.area().east_m) == (52.0, 3.0)


def test_mask_sightings_lists_each_place_once_surest_first() -> None:
    mask = np.zeros((16, 8))
    mask[8 + 1, 1], mask[8 + 1, 2] = 0.9, 0.8  # one object over two nadir cells, north-west of the vehicle
    mask[8 + 6, 6] = 0.5  # another, south-east
    mask[8 + 7, 0] = LEADS.sight_prob - 0.01  # too unsure
    seen = mask_sightings(mask, np.zeros(3), 0.0, 30.0)
    assert [s.prob for s in seen] == [0.9, 0.5] and all(s.view == "down" for s in seen)
    assert seen[0].north_m > 0 > seen[0].east_m and seen[1].north_m < 0 < seen[1].east_m
    assert math.dist((seen[0].north_m, seen[0].east_m), (seen[1].north_m, seen[1].east_m)) >= LEADS.rejected_m
    best = mask_sighting(mask, np.zeros(3), 0.0, 30.0)
    assert best is not None and (best.north_m, best.east_m) == (seen[0].north_m, seen[0].east_m)
    assert mask_sightings(mask, np.zeros(3), 0.0, float("nan")) == ()
