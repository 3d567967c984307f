"""Episodes on the simulator: the evaluation splits' seeds, a scenario's rough target area, and the
one builder of a lockstep world (sim vehicle, in-process vehicle, camera stub) that eval, collect, the
fault matrix and `flightapp mission --lockstep` share."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from flightapp.sitl.camera import SimCameraSource
from flightapp.sitl.inprocess_vehicle import InProcessVehicle
from mission.spec import RoughTarget
from sim.scenario import Scenario, random_scenario
from sim.sitl import scenario_vehicle_kwargs
from sim.vehicle import SimVehicle

SPLIT_SEED_BASE = {"seen": 10_000, "unseen-object": 20_000, "unseen-map": 30_000, "wide": 40_000, "broad": 45_000}
# An evaluation runs episodes 0..MAX_EVAL_EPISODES-1 of a split at most, so its scenario seeds lie in
# [base, base + MAX_EVAL_EPISODES); `flightapp collect` refuses those seeds (flightapp/training/collect.py).
MAX_EVAL_EPISODES = 1000
BENCHMARK_AREA_RADIUS_M = 40.0  # the rough area every benchmark episode gets when its scenario has none
BENCHMARK_AREA_OFFSET_M = 15.0  # standard deviation of that area's centre from the target, per axis


def episode_scenario(split: str, index: int) -> Scenario:
    """The index-th evaluation scenario of a split (disjoint from data collection's seeds)."""
    return random_scenario(SPLIT_SEED_BASE[split] + index, split)


def scenario_area(scenario: Scenario) -> RoughTarget | None:
    """The scenario's own rough target area as the mission's RoughTarget, or None when it has none."""
    rt = scenario.rough_target
    return None if rt is None else RoughTarget(north_m=rt.north_m, east_m=rt.east_m, radius_m=rt.radius_m)


def rough_target_for(scenario: Scenario, seed: int) -> RoughTarget | None:
    """The direction prior every benchmark episode gets (TravelUAV gives one each step): the scenario's
    rough target if it has one, else an area whose centre is off the target by a seeded offset."""
    if scenario.rough_target is not None:
        return scenario_area(scenario)
    world = scenario.world()
    if world.target is None:
        return None
    rng = np.random.default_rng(seed + 99_991)
    off = rng.normal(0.0, BENCHMARK_AREA_OFFSET_M, 2)
    return RoughTarget(north_m=world.target.north + float(off[0]), east_m=world.target.east + float(off[1]),
                       radius_m=BENCHMARK_AREA_RADIUS_M)


@dataclass
class LockstepWorld:
    """A scenario flown in lockstep: the simulated vehicle, the app's view of it, and its cameras."""

    scenario: Scenario
    world: Any  # sim.world.World
    sim: SimVehicle
    vehicle: InProcessVehicle
    camera: SimCameraSource


def lockstep_world(scenario: Scenario, seed: int) -> LockstepWorld:
    """Build the simulated vehicle of a scenario (seeded) with the in-process vehicle and camera stub
    the flight runtime flies; the camera renders the sim's camera faults."""
    world = scenario.world()
    sim = SimVehicle(seed=seed, **scenario_vehicle_kwargs(scenario))
    camera = SimCameraSource(world, lambda: sim.pose_snapshot[:2], sim.camera_fault)
    return LockstepWorld(scenario, world, sim, InProcessVehicle(sim), camera)
