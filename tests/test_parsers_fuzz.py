"""Fuzzing the parsers that take outside input: scenario files, fault tables, mission specs.

Whatever the bytes or the structure, each parser either returns a value or raises its own one-line
error type (which the CLI turns into `error: ...`, exit 2); nothing else may escape.
"""

from __future__ import annotations

import json

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mission.spec import MissionSpec, MissionSpecError
from sim.faults import FaultError, parse_faults
from sim.scenario import ScenarioError, load_scenario, scenario_from_dict

leaves = (st.none() | st.booleans() | st.integers(-(10**30), 10**30) | st.floats() | st.text(max_size=12))
values = st.recursive(leaves, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=10), c, max_size=5),
                      max_leaves=20)
SCENARIO_KEYS = ["name", "seed", "split", "style", "instruction", "target", "start", "home", "rough_target", "faults",
                 "world", "size_m", "objects", "north_m", "east_m", "yaw_deg", "kind", "at_s", "duration_s"]
FAULT_KINDS = ["wind", "gps_glitch", "gps_loss", "position_drift", "motor", "battery", "link_loss", "link_degrade",
               "camera_freeze", "camera_black", "pilot_switch", "meteor"]
FAULT_KEYS = ["kind", "at_s", "duration_s", "north_mps", "east_mps", "down_mps", "turbulence", "offset_ned",
              "rate_ned", "index", "health", "remaining", "latency_s", "loss", "mode", "extra"]
SPEC_KEYS = ["instruction", "takeoff_altitude_m", "abort_action", "envelope", "timeouts", "thresholds",
             "rough_target", "max_steps", "policy_deadline_s", "ceiling_m", "stop_threshold"]
SETTINGS = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def one_line(e: Exception) -> None:
    assert str(e) and "\n" not in str(e) and len(str(e)) < 400, repr(e)


@SETTINGS
@given(st.lists(st.dictionaries(st.sampled_from(FAULT_KEYS), values, max_size=6)
                .map(lambda d: d) | st.fixed_dictionaries({"kind": st.sampled_from(FAULT_KINDS)},
                                                          optional={k: values for k in FAULT_KEYS[1:]}),
                max_size=4) | values)
def test_fault_tables(data) -> None:  # type: ignore[no-untyped-def]
    try:
        parse_faults(data)
    except FaultError as e:
        one_line(e)


@SETTINGS
@given(st.dictionaries(st.sampled_from(SCENARIO_KEYS), values, max_size=8) | values)
def test_scenario_tables(data) -> None:  # type: ignore[no-untyped-def]
    try:
        scenario_from_dict(data)
    except ScenarioError as e:
        one_line(e)


@SETTINGS
@given(st.binary(max_size=400) | st.text(max_size=400).map(str.encode)
       | st.dictionaries(st.sampled_from(SCENARIO_KEYS), values, max_size=8).map(
           lambda d: json.dumps(d, default=str).encode()))
def test_scenario_files(tmp_path_factory, data: bytes) -> None:  # type: ignore[no-untyped-def]
    for suffix in (".json", ".toml"):
        path = tmp_path_factory.mktemp("fuzz") / f"s{suffix}"
        path.write_bytes(data)
        try:
            load_scenario(path)
        except ScenarioError as e:
            one_line(e)


@SETTINGS
@given(st.dictionaries(st.sampled_from(SPEC_KEYS), values, max_size=8))
def test_mission_spec_tables(data) -> None:  # type: ignore[no-untyped-def]
    try:
        MissionSpec.from_dict(data)
    except MissionSpecError as e:
        one_line(e)


@SETTINGS
@given(st.text(max_size=300))
def test_mission_spec_toml_text(text: str) -> None:
    try:
        MissionSpec.from_toml(text)
    except MissionSpecError as e:
        one_line(e)
