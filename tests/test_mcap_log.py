"""Flight log (MCAP) writer/reader: round trip, crash recovery, repair, error cases."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from flightapp.common.jpeg import encode_jpeg
from flightapp.logs.reader import NotMcapError, inspect, read_events, read_messages, repair
from flightapp.logs.schema import EventKind, Topics
from flightapp.logs.writer import FlightLog, LogError, ned_to_enu, slugify

T0 = 1_700_000_000_000_000_000  # fixed epoch ns so assertions are exact


def _rgb(seed: int, size: int = 224) -> np.ndarray:
    """Deterministic, mildly textured test image (compresses like a real camera frame)."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:size, 0:size]
    img = np.stack([(x + seed) % 256, (y * 2) % 256, (x + y) % 256], axis=-1).astype(np.int16)
    img += rng.integers(-20, 20, img.shape, dtype=np.int16)
    return np.clip(img, 0, 255).astype(np.uint8)


def _open(tmp_path: Path) -> FlightLog:
    return FlightLog.open(tmp_path / "logs", "Land on the RED truck!")


def test_slug_and_file_name(tmp_path: Path) -> None:
    assert slugify("Land on the RED truck!") == "land-on-the-red-truck"
    assert slugify("***") == "flight"
    with _open(tmp_path) as a, _open(tmp_path) as b:
        assert a.path.parent == tmp_path / "logs"
        assert a.path.name.endswith("-land-on-the-red-truck.mcap")
        assert len(a.path.name.split("-")[0]) == len("20240101T120000Z")
        assert a.path != b.path  # same second: a suffix, never an overwrite


def test_round_trip_every_kind(tmp_path: Path) -> None:
    red = np.zeros((64, 64, 3), np.uint8)
    red[..., 0] = 255
    bgr = cv2.imdecode(np.frombuffer(encode_jpeg(red), np.uint8), cv2.IMREAD_COLOR)
    assert bgr[..., 2].mean() > 240 and bgr[..., 0].mean() < 15  # RGB in: red stays red
    jpeg = encode_jpeg(_rgb(1), quality=90)

    obs = {
        "step": 3,
        "vec": np.array([1.0, np.nan, np.inf]),
        "f32": np.float32(0.25),
        "i64": np.int64(7),
        "nested": {"bad": float("nan"), "ok": [1, 2]},
    }
    with _open(tmp_path) as log:
        log.json(Topics.MISSION_SPEC, {"instruction": "land on the red truck"}, t_ns=T0)
        log.image("/camera/down", jpeg, "camera_down", t_ns=T0 + 1)
        log.pose([10.0, 20.0, -5.0], [1.0, 0.0, 0.0, 0.0], t_ns=T0 + 2)
        log.location(47.397, 8.545, 488.0, t_ns=T0 + 3)
        log.json(Topics.OBSERVATION, obs, t_ns=T0 + 4)
        log.event(EventKind.VEHICLE_STATUS, "armed", level="warning", t_ns=T0 + 5, status_text="armed")
        path = log.path
    assert log.closed
    log.close()  # idempotent
    log.json(Topics.OBSERVATION, {"late": 1})  # dropped after close, no error

    msgs = list(read_messages(path))
    assert [m.topic for m in msgs] == [
        "/mission/spec", "/camera/down", "/vehicle/pose", "/tf", "/vehicle/gps", "/observation", "/events",
        "/event",
    ]
    by_topic = {m.topic: m for m in msgs}
    assert by_topic["/mission/spec"].data == {"instruction": "land on the red truck"}
    img = by_topic["/camera/down"]
    assert img.log_time_ns == T0 + 1
    assert img.data.data == jpeg and img.data.format == "jpeg" and img.data.frame_id == "camera_down"
    assert img.data.timestamp.seconds * 10**9 + img.data.timestamp.nanos == T0 + 1

    # NED (10 N, 20 E, 5 m up) -> ENU (20, 10, 5); level nose-north -> +90 deg yaw about z.
    pose = by_topic["/vehicle/pose"].data
    assert pose.frame_id == "map"
    assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == (20.0, 10.0, 5.0)
    q = pose.pose.orientation
    assert (q.w, q.x, q.y, q.z) == pytest.approx((math.sqrt(0.5), 0, 0, math.sqrt(0.5)))
    tf = by_topic["/tf"].data
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "base_link")
    assert tf.translation.x == 20.0 and tf.rotation.w == pytest.approx(q.w)

    gps = by_topic["/vehicle/gps"].data
    assert (gps.latitude, gps.longitude, gps.altitude) == (47.397, 8.545, 488.0)
    assert by_topic["/observation"].data == {
        "step": 3, "vec": [1.0, None, None], "f32": 0.25, "i64": 7, "nested": {"bad": None, "ok": [1, 2]}
    }
    ev = by_topic["/events"].data
    assert ev.message == "armed" and ev.level == 3  # foxglove.Log.WARNING
    # the same event for programs: its kind, one spelling of its level, and its fields
    assert by_topic["/event"].data == {"kind": "vehicle_status", "level": "WARN", "text": "armed",
                                       "status_text": "armed"}
    [event] = read_events(path)
    assert event == (T0 + 5, EventKind.VEHICLE_STATUS, "WARN", "armed", {"status_text": "armed"})
    assert isinstance(event.kind, EventKind)

    info = inspect(path)
    assert info.finalised and info.truncated_note is None
    assert info.message_count == 8 and info.topics["/tf"] == 1
    assert (info.start_ns, info.end_ns) == (T0, T0 + 5)

    # Standard mcap reader: summary, Foxglove-recognised schemas and encodings.
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == 8
        schemas = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        encodings = {c.topic: c.message_encoding for c in summary.channels.values()}
    assert schemas["/camera/down"].name == "foxglove.CompressedImage"
    assert schemas["/vehicle/pose"].name == "foxglove.PoseInFrame"
    assert schemas["/tf"].name == "foxglove.FrameTransform"
    assert schemas["/vehicle/gps"].name == "foxglove.LocationFix"
    assert schemas["/events"].name == "foxglove.Log"
    assert schemas["/observation"].name == "flightapp.Observation"
    assert schemas["/observation"].encoding == "jsonschema" and encodings["/observation"] == "json"
    assert json.loads(schemas["/observation"].data)["type"] == "object"


def test_ned_to_enu_yaw_east() -> None:
    # Yaw 90 deg in NED (nose east) is yaw 0 in ENU (nose along +x = east).
    c = math.sqrt(0.5)
    pos, q = ned_to_enu([0, 0, 0], [c, 0, 0, c])
    assert q == pytest.approx((1, 0, 0, 0), abs=1e-12)


def test_bad_pose_is_skipped_not_raised(tmp_path: Path) -> None:
    with _open(tmp_path) as log:
        log.pose([0, 0, 0], [0, 0, 0, 0])
        log.pose([0, 0, 0], [float("nan"), 0, 0, 0])
    assert inspect(log.path).message_count == 0


def test_threads_and_deferred_close(tmp_path: Path) -> None:
    log = _open(tmp_path)
    jpeg = encode_jpeg(_rgb(2))

    def camera() -> None:
        for _ in range(200):
            log.image("/camera/front", jpeg, "camera_front")

    th = threading.Thread(target=camera)
    th.start()
    for i in range(200):
        log.json(Topics.VEHICLE_STATE, {"i": i})
    th.join()
    # A signal handler calling close() while this thread is mid-write must not deadlock:
    with log._locked():
        log.close()
        assert not log.closed  # deferred until the write section ends
    assert log.closed
    info = inspect(log.path)
    assert info.finalised and info.topics == {"/camera/front": 200, "/vehicle/state": 200}
    assert [m.data["i"] for m in read_messages(log.path, [Topics.VEHICLE_STATE])] == list(range(200))


def test_truncated_at_any_offset_reads_a_prefix(tmp_path: Path) -> None:
    with _open(tmp_path) as log:
        for i in range(60):
            log.image("/camera/down", encode_jpeg(_rgb(i, 96)), "camera_down")
            log.json(Topics.OBSERVATION, {"step": i})
    full = log.path.read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in list(range(8, len(full), max(1, len(full) // 97))) + [len(full) - 1]:
        cut.write_bytes(full[:n])
        steps = [m.data["step"] for m in read_messages(cut, [Topics.OBSERVATION])]
        assert steps == list(range(len(steps)))
        info = inspect(cut)
        assert not info.finalised and info.truncated_note
        assert info.topics.get(Topics.OBSERVATION, 0) == len(steps)


_CHILD = r"""
import sys, time
import numpy as np
sys.path.insert(0, sys.argv[2])
from flightapp.common.jpeg import encode_jpeg
from flightapp.logs.writer import FlightLog
log = FlightLog.open(sys.argv[1], "killed flight")
print(log.path, flush=True)
rng = np.random.default_rng(0)
base = np.mgrid[0:224, 0:224].sum(axis=0)[..., None] + np.arange(3)[None, None, :] * 40
frames = [encode_jpeg(np.clip(base % 256 + rng.integers(-20, 20, (224, 224, 3)), 0, 255).astype(np.uint8))
          for i in range(8)]
for step in range(300):
    log.image("/camera/front", frames[step % 8], "camera_front")
    log.image("/camera/down", frames[(step + 3) % 8], "camera_down")
    log.json("/observation", {"step": step, "alt": np.float64(10.0 - step * 0.01)})
    log.json("/policy/output", {"step": step, "waypoint": np.zeros(3), "stop_prob": float("nan")})
    log.pose([step * 0.1, 0.0, -10.0], [1.0, 0.0, 0.0, 0.0])
    print(step, flush=True)
    time.sleep(0.003)
log.close()
"""


def test_sigkilled_writer_is_recoverable_and_repairable(tmp_path: Path) -> None:
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(tmp_path / "logs"), str(root)],
        stdout=subprocess.PIPE, text=True, cwd=root,
    )
    try:
        assert proc.stdout is not None
        path = Path(proc.stdout.readline().strip())
        killed_after = -1
        deadline = time.monotonic() + 10
        while killed_after < 150 and time.monotonic() < deadline:
            killed_after = int(proc.stdout.readline())
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert killed_after >= 150 and proc.returncode == -signal.SIGKILL

    steps = [m.data["step"] for m in read_messages(path, ["/observation"])]
    assert steps == list(range(len(steps)))  # consecutive from step 0, nothing garbled
    # Only the open 64 KiB chunk (a few steps of two ~10 KB frames) may be lost.
    assert killed_after - 15 <= steps[-1] < 300, (killed_after, steps[-1])
    print(f"killed after step {killed_after}, recovered 0..{steps[-1]}, {path.stat().st_size} bytes")
    images = [m for m in read_messages(path, ["/camera/front"])]
    assert len(images) >= len(steps) and all(m.data.format == "jpeg" for m in images)

    info = inspect(path)
    assert not info.finalised and "killed" in (info.truncated_note or "")
    assert info.topics["/observation"] == len(steps)
    with pytest.raises(Exception):  # the standard seeking reader cannot use it as is
        with open(path, "rb") as f:
            make_reader(f).get_summary()

    fixed = tmp_path / "fixed.mcap"
    fixed_info = repair(path, fixed)
    assert fixed_info.finalised and fixed_info.topics == info.topics
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.message_count == info.message_count
        assert len(summary.chunk_indexes) > 0
        topics = [ch.topic for _, ch, _ in reader.iter_messages(log_time_order=False)]
    assert len(topics) == info.message_count
    assert [m.data["step"] for m in read_messages(fixed, ["/observation"])] == steps


def test_not_mcap(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a flight log\n")
    with pytest.raises(NotMcapError, match="not an MCAP file"):
        list(read_messages(bad))
    with pytest.raises(NotMcapError):
        inspect(bad)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(NotMcapError, match="empty"):
        inspect(empty)


def test_unwritable_log_dir(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(LogError, match="cannot create log directory") as exc:
        FlightLog.open(blocker / "logs", "slug")
    assert isinstance(exc.value, OSError) and "\n" not in str(exc.value)


def test_slow_topics_reach_disk_within_max_chunk_age(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from flightapp.logs import writer as mcap_log

    monkeypatch.setattr(mcap_log, "MAX_CHUNK_AGE_S", 0.05)
    log = _open(tmp_path)
    log.json(Topics.VEHICLE_STATE, {"i": 0})
    time.sleep(0.06)
    log.json(Topics.VEHICLE_STATE, {"i": 1})  # chunk is older than the bound: written now
    # Read while the writer is still open (as after a kill): both small messages are on disk.
    assert [m.data["i"] for m in read_messages(log.path)] == [0, 1]
    log.close()


def test_disk_error_is_recorded_not_raised(tmp_path: Path) -> None:
    log = _open(tmp_path)

    def enospc(data: bytes) -> int:
        raise OSError(28, "No space left on device")

    log._file.write = enospc  # type: ignore[method-assign]
    for i in range(20):  # enough to complete a chunk and hit the failing write
        log.image("/camera/down", encode_jpeg(_rgb(i)), "camera_down")
    assert log.failed is not None and "No space left" in log.failed
    log.close()  # no raise
    assert log.closed


def test_log_info_into_a_reader_that_stops_early_is_no_error(tmp_path: Path) -> None:
    # `flightapp log info FILE | head -1`: the reader closes the pipe before the tool has written.
    with _open(tmp_path) as log:
        log.json("/mission/spec", {"instruction": "land on the red truck"})
    proc = subprocess.Popen([sys.executable, "-m", "flightapp.cli.main", "log", "info", str(log.path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=Path(__file__).resolve().parents[1])
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read()
    assert proc.wait(60) == 141 and err == "", err  # as a tool killed by SIGPIPE; nothing on stderr
