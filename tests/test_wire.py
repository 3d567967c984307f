"""The policy wire format: valid messages round-trip; no input makes decode raise anything but WireError."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from flightapp.serving import wire

JPEG = b"\xff\xd8\xff\xe0" + b"\x00" * 20


def valid_infer(**over):  # type: ignore[no-untyped-def]
    fields = {"seq": 1, "capture_time_s": 2.5, "front_jpeg": JPEG, "down_jpeg": JPEG, "instruction": "land",
              "prior": [0.1, None, "front", None], "position_ned": [0.0, 1.0, -10.0],
              "velocity_ned": [0.0, 0.0, 0.0], "yaw_rad": 0.0, "altitude_m": 10.0, "step": 0, "want_heatmap": True}
    return {**fields, **over}


def test_valid_messages_round_trip() -> None:
    msg = wire.decode(wire.encode("infer", **valid_infer()))
    assert msg["type"] == "infer" and msg["front_jpeg"] == JPEG and msg["prior"][2] == "front"
    heat = np.arange(128, dtype=np.float32).reshape(16, 8)
    res = wire.decode(wire.encode("result", seq=1, capture_time_s=2.5, waypoint=[1.0, 0.0, 0.1], stop_prob=0.2,
                                  grounded=False, confidence=None, bank=3, info={"k": [1, 2]},
                                  heatmap=wire.array_field(heat), timing={}))
    assert np.array_equal(wire.array_from_field(res["heatmap"]), heat)


@pytest.mark.parametrize("over, why", [
    ({"seq": True}, "seq"), ({"seq": 2**63}, "seq"), ({"yaw_rad": float("inf")}, "yaw_rad"),
    ({"position_ned": [0.0, 1.0]}, "position_ned"), ({"front_jpeg": b"GIF89a"}, "front_jpeg"),
    ({"instruction": "x" * 10_000}, "instruction"), ({"prior": [0.1, "far", "front", None]}, "prior"),
    ({"want_heatmap": 1}, "want_heatmap"),
])
def test_bad_fields_are_named(over, why) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(wire.WireError, match=why):
        wire.decode(wire.encode("infer", **valid_infer(**over)))


def test_heatmap_shape_must_match_its_bytes() -> None:
    bad = {"shape": [16, 8], "data": b"\x00" * 12}
    with pytest.raises(wire.WireError, match="heatmap"):
        wire.decode(wire.encode("result", seq=1, capture_time_s=0.0, waypoint=[0.0, 0.0, 0.0], stop_prob=0.0,
                                grounded=False, confidence=None, bank=None, info={}, heatmap=bad, timing={}))


@pytest.mark.parametrize("sighting, ok", [
    ([12.5, -40.0, 0.8, "front"], True), ([0.0, 0.0, 1.0, "down"], True), ([0.0, 0.0, 1.5, "down"], False),
    ([float("nan"), 0.0, 0.5, "down"], False), ([0.0, 0.0, 0.5, "side"], False), ([0.0, 0.0, 0.5], False),
])
def test_a_result_may_carry_a_checked_sighting(sighting, ok) -> None:  # type: ignore[no-untyped-def]
    data = wire.encode("result", seq=1, capture_time_s=0.0, waypoint=[0.0, 0.0, 0.0], stop_prob=0.0, grounded=False,
                       confidence=None, bank=None, info={}, heatmap=None, timing={}, sighting=sighting)
    if ok:
        assert wire.decode(data)["sighting"] == sighting
    else:
        with pytest.raises(wire.WireError, match="sighting"):
            wire.decode(data)


@pytest.mark.parametrize("sightings, ok", [
    ([[12.5, -40.0, 0.8, "front"], [0.0, 0.0, 0.5, "down"]], True), ([], True),
    ([[0.0, 0.0, 1.5, "down"]], False), ([[0.0, 0.0, 0.5, "down"]] * 17, False),
    ([0.0, 0.0, 0.5, "down"], False),
])
def test_a_result_may_carry_every_place_the_mask_sees(sightings, ok) -> None:  # type: ignore[no-untyped-def]
    data = wire.encode("result", seq=1, capture_time_s=0.0, waypoint=[0.0, 0.0, 0.0], stop_prob=0.0,
                       grounded=False, confidence=None, bank=None, info={}, heatmap=None, timing={},
                       sightings=sightings)
    if ok:
        assert wire.decode(data)["sightings"] == sightings
    else:
        with pytest.raises(wire.WireError, match="sightings"):
            wire.decode(data)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=2048))
def test_random_bytes_never_crash_the_parser(data: bytes) -> None:
    try:
        wire.decode(data)
    except wire.WireError:
        pass


values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=20),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12)


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(sorted(wire.SCHEMA)), st.dictionaries(st.sampled_from(
    ["seq", "capture_time_s", "front_jpeg", "down_jpeg", "instruction", "prior", "position_ned", "velocity_ned",
     "yaw_rad", "altitude_m", "step", "want_heatmap", "token", "client", "heatmap", "waypoint", "error", "fatal",
     "timing", "info", "v"]), values, max_size=12))
def test_structured_garbage_never_crashes_the_parser(kind: str, fields: dict) -> None:
    data = msgpack.packb({"v": 1, "type": kind, **fields}, use_bin_type=True)
    try:
        msg = wire.decode(data)
    except wire.WireError:
        return
    # whatever passes validation has every required field of its type
    required = [k for k in wire.SCHEMA[msg["type"]] if not k.endswith("?")]
    assert all(k in msg for k in required)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 2**31), st.binary(min_size=1, max_size=8))
def test_truncated_or_corrupted_valid_messages_never_crash(cut: int, junk: bytes) -> None:
    good = wire.encode("infer", **valid_infer())
    for data in (good[: cut % len(good)], good[: cut % len(good)] + junk + good[cut % len(good):]):
        try:
            wire.decode(data)
        except wire.WireError:
            pass
