"""Wire messages: every message round-trips; bad bytes of any kind give MessageError only."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import random
import struct
import time
from collections.abc import Callable
from datetime import UTC, datetime

import numpy as np
import orjson
import pytest
import zenoh

from common.data.dataset import encode_boxes, encode_scan_raw
from common.data.frame import CameraBoxes, Frame, GroundTruth, Scan, history_before
from common.data.sensors import Rig
from common.sim.scenarios import preset
from common.sim.simulation import simulate_frames
from common.wire.messages import (
    MAX_CHAIN_LINKS,
    MAX_MANIFEST_BYTES,
    MAX_SIGNED_BODY_BYTES,
    MAX_STATUS_BYTES,
    MAX_STATUS_COUNTERS,
    MAX_WEIGHTS_BYTES,
    Announce,
    AuditEntry,
    BoxesMsg,
    DetectionsMsg,
    FrameAck,
    Keyframe,
    KeyRotation,
    MessageError,
    ModelEvent,
    PinnedVersion,
    RegistryError,
    RegistryReply,
    RegistryRequest,
    RigCache,
    RolloutSummary,
    RoundProgress,
    ScanMsg,
    ServiceStatus,
    SignedMessage,
    SimTruthMsg,
    StagedVersion,
    TracksMsg,
    VersionSummary,
    WeightsBundle,
)

SHA_A = "a" * 64
SHA_B = "0123456789abcdef" * 4


@pytest.fixture(scope="module")
def jrdb() -> tuple[Rig, list[Frame]]:
    p = preset("jrdb-like")
    return p.rig, simulate_frames(p, seed=3, seconds=1.0)


@pytest.fixture(scope="module")
def budget() -> tuple[Rig, list[Frame]]:
    p = preset("budget-robot")
    return p.rig, simulate_frames(p, seed=3, seconds=1.0)


def busiest(frames: list[Frame]) -> Frame:
    return max(frames, key=lambda f: sum(len(b.boxes) for b in f.boxes))


def assert_scans_equal(a: Scan, b: Scan) -> None:
    assert (a.stamp_ns, a.frame_id, a.angle_min, a.angle_increment) == (
        b.stamp_ns,
        b.frame_id,
        b.angle_min,
        b.angle_increment,
    )
    assert (a.range_min, a.range_max) == (b.range_min, b.range_max)
    np.testing.assert_array_equal(a.ranges, b.ranges)  # NaN == NaN here
    assert b.ranges.dtype == np.float32


def assert_boxes_equal(a: CameraBoxes, b: CameraBoxes) -> None:
    assert (a.stamp_ns, a.camera) == (b.stamp_ns, b.camera)
    np.testing.assert_array_equal(a.boxes, b.boxes)
    np.testing.assert_array_equal(a.scores, b.scores)
    assert (a.truth is None) == (b.truth is None)
    if a.truth is not None and b.truth is not None:
        for name in ("box_person_ids", "person_ids", "person_boxes", "visible_fraction"):
            np.testing.assert_array_equal(getattr(a.truth, name), getattr(b.truth, name))


def assert_frames_equal(a: Frame, b: Frame) -> None:
    assert_scans_equal(a.scan, b.scan)
    assert len(a.boxes) == len(b.boxes)
    for x, y in zip(a.boxes, b.boxes, strict=True):
        assert_boxes_equal(x, y)
    assert a.odometry == b.odometry
    assert (a.truth is None) == (b.truth is None)
    if a.truth is not None and b.truth is not None:
        assert a.truth.stamp_ns == b.truth.stamp_ns
        np.testing.assert_array_equal(a.truth.ids, b.truth.ids)
        np.testing.assert_array_equal(a.truth.xy, b.truth.xy)
        np.testing.assert_array_equal(a.truth.num_points, b.truth.num_points)


def with_history(frames: list[Frame], frame: Frame, count: int) -> Frame:
    """``frame`` carrying the ``count`` scans before it, as the edge sends a keyframe."""
    earlier = [f.scan for f in frames if f.scan.stamp_ns < frame.scan.stamp_ns]
    return dataclasses.replace(frame, history=history_before(frame.scan, earlier, count))


def some_scan() -> Scan:
    ranges = np.array([1.0, np.nan, np.inf, 0.0, 29.5], dtype=np.float32)
    return Scan(5, "laser", -1.0, 0.5, 0.05, 30.0, ranges)


# ---------------------------------------------------------------- round trips


def test_scan_message_is_the_dataset_payload(jrdb: tuple[Rig, list[Frame]]) -> None:
    for scan in (some_scan(), jrdb[1][0].scan):
        data = ScanMsg(scan).encode()
        assert data == encode_scan_raw(scan)
        assert_scans_equal(scan, ScanMsg.decode(data, frame_id=scan.frame_id).scan)
    assert ScanMsg.ENCODING == "application/octet-stream;rangeteach.ScanRaw/1"


def test_boxes_message_is_the_dataset_payload(jrdb: tuple[Rig, list[Frame]]) -> None:
    boxes = busiest(jrdb[1]).boxes[0]
    data = BoxesMsg(boxes).encode()
    assert data == encode_boxes(boxes)
    assert_boxes_equal(dataclasses.replace(boxes, truth=None), BoxesMsg.decode(data).boxes)


def _truth_of(frame: Frame) -> GroundTruth:
    assert frame.truth is not None
    return frame.truth


def test_sim_truth_round_trips_the_datasets_people_truth(jrdb: tuple[Rig, list[Frame]]) -> None:
    truth = _truth_of(busiest(jrdb[1]))
    data = SimTruthMsg("sim-1", truth).encode()
    back = SimTruthMsg.decode(data)
    assert back.robot == "sim-1" and back.truth.stamp_ns == truth.stamp_ns
    np.testing.assert_array_equal(back.truth.ids, truth.ids)
    np.testing.assert_array_equal(back.truth.xy, truth.xy)
    np.testing.assert_array_equal(back.truth.num_points, truth.num_points)
    assert SimTruthMsg.ENCODING == "application/json;rangeteach.SimTruth/1"
    with pytest.raises(MessageError, match="robot"):
        SimTruthMsg.decode(orjson.dumps({**orjson.loads(data), "robot": "a/b"}))


def test_detections_round_trip() -> None:
    xy = np.array([[1.5, -2.25], [0.0, 3.0]], dtype=np.float32)
    message = DetectionsMsg("r1", 123, 4, xy, np.array([0.9, 0.1]), 12.5)
    back = DetectionsMsg.decode(message.encode())
    assert (back.robot, back.stamp_ns, back.model_version, back.latency_ms) == ("r1", 123, 4, 12.5)
    np.testing.assert_array_equal(back.xy, xy)
    np.testing.assert_array_equal(back.scores, np.array([0.9, 0.1], dtype=np.float32))
    nothing = DetectionsMsg("r1", 0, None, np.zeros((0, 2)), np.zeros(0), 0)
    empty = DetectionsMsg.decode(nothing.encode())
    assert empty.xy.shape == (0, 2) and empty.scores.shape == (0,) and empty.model_version is None


@pytest.mark.parametrize(
    "changes",
    [
        {"xy": np.array([[np.nan, 0.0]])},
        {"scores": np.array([0.5, 0.5])},
        {"latency_ms": float("nan")},
        {"latency_ms": -1.0},
        {"robot": "a/b"},
        {"stamp_ns": -5},
    ],
)
def test_detections_refuse_bad_values(changes: dict[str, object]) -> None:
    fields: dict[str, object] = {
        "robot": "r1",
        "stamp_ns": 1,
        "model_version": 1,
        "xy": np.zeros((1, 2)),
        "scores": np.ones(1),
        "latency_ms": 1.0,
    }
    with pytest.raises(ValueError):
        DetectionsMsg(**{**fields, **changes})  # type: ignore[arg-type]


def some_tracks(**changes: object) -> TracksMsg:
    fields: dict[str, object] = {
        "robot": "r1",
        "stamp_ns": 123,
        "frame_id": "laser",
        "model_version": 4,
        "odom_pose": (1.0, -2.0, 0.5),
        "ids": np.array([3, 7]),
        "states": ("confirmed", "lost"),
        "scores": np.array([0.9, 0.4]),
        "static": np.array([False, True]),
        "xy": np.array([[1.5, -2.25], [0.0, 3.0]]),
        "velocity": np.array([[0.5, 0.0], [0.0, -1.25]]),
        "covariance": np.stack([np.eye(4) * 0.01, np.eye(4) * 0.25]),
    }
    return TracksMsg(**{**fields, **changes})  # type: ignore[arg-type]


def test_tracks_round_trip() -> None:
    message = some_tracks()
    back = TracksMsg.decode(message.encode())
    assert (back.robot, back.stamp_ns, back.frame_id, back.model_version) == (
        "r1",
        123,
        "laser",
        4,
    )
    assert back.odom_pose == (1.0, -2.0, 0.5) and back.states == ("confirmed", "lost")
    np.testing.assert_array_equal(back.ids, [3, 7])
    np.testing.assert_array_equal(back.static, [False, True])
    for name in ("scores", "xy", "velocity", "covariance"):
        np.testing.assert_array_equal(getattr(back, name), getattr(message, name))
    assert back.covariance.shape == (2, 4, 4)
    nothing = some_tracks(
        odom_pose=None,
        model_version=None,
        ids=np.zeros(0),
        states=(),
        scores=np.zeros(0),
        static=np.zeros(0, dtype=bool),
        xy=np.zeros((0, 2)),
        velocity=np.zeros((0, 2)),
        covariance=np.zeros((0, 4, 4)),
    )
    empty = TracksMsg.decode(nothing.encode())
    assert empty.xy.shape == (0, 2) and empty.covariance.shape == (0, 4, 4)
    assert empty.odom_pose is None and empty.model_version is None and empty.states == ()


@pytest.mark.parametrize(
    "changes",
    [
        {"xy": np.array([[np.nan, 0.0], [0.0, 0.0]])},
        {"covariance": np.full((2, 4, 4), np.inf)},
        {"ids": np.array([3, 3])},
        {"ids": np.array([0, 1])},
        {"states": ("confirmed", "walking")},
        {"states": ("confirmed",)},
        {"static": np.array([0, 1])},
        {"odom_pose": (1.0, float("nan"), 0.0)},
        {"frame_id": "a b"},
        {"robot": "a/b"},
        {"stamp_ns": -5},
    ],
)
def test_tracks_refuse_bad_values(changes: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        some_tracks(**changes)


def test_tracks_fields_of_the_wrong_kind_are_message_errors() -> None:
    valid = orjson.loads(some_tracks().encode())
    for field in valid:
        wrongs: tuple[object, ...] = (None, "x", -1, 1.5, [], {}, True, 10**30, [[1, 2, 3]])
        for wrong in wrongs:
            only_message_errors(TracksMsg.decode, json.dumps({**valid, field: wrong}).encode())
    with pytest.raises(MessageError, match="unknown"):
        TracksMsg.decode(orjson.dumps({**valid, "extra": 1}))
    with pytest.raises(MessageError, match="version"):
        TracksMsg.decode(orjson.dumps({**valid, "v": 2}))
    with pytest.raises(MessageError, match="TracksMsg"):
        TracksMsg.decode(orjson.dumps({**valid, "xy": [[0.0, 1.0]]}))  # 1 position, 2 ids


@pytest.mark.parametrize("which", ["jrdb", "budget"])
def test_keyframe_round_trip_with_truth(which: str, request: pytest.FixtureRequest) -> None:
    rig, frames = request.getfixturevalue(which)
    frame = busiest(frames)
    assert frame.truth is not None and frame.odometry is not None
    assert frame.boxes and frame.boxes[0].truth is not None
    message = Keyframe("r1", "b00t", 41, rig, frame)
    back = Keyframe.decode(message.encode())
    assert (back.robot, back.boot, back.seq, back.rig) == ("r1", "b00t", 41, rig)
    assert_frames_equal(frame, back.frame)


def test_a_keyframe_carries_the_scans_before_it_to_the_millimetre(
    jrdb: tuple[Rig, list[Frame]],
) -> None:
    rig, frames = jrdb
    frame = with_history(frames, frames[12], 9)
    assert frame.history is not None and len(frame.history) == 9
    back = Keyframe.decode(Keyframe("r1", "b", 3, rig, frame).encode()).frame
    assert_frames_equal(frame, back)
    assert back.history is not None
    np.testing.assert_array_equal(back.history.stamps_ns, [f.scan.stamp_ns for f in frames[3:12]])
    np.testing.assert_array_equal(back.history.codes, frame.history.codes)
    for sent, got in zip(frames[3:12], back.history.scans(back.scan), strict=True):
        valid = sent.scan.valid()
        assert valid.sum() > 500 and np.isnan(got.ranges[~valid]).all()
        np.testing.assert_allclose(got.ranges[valid], sent.scan.ranges[valid], atol=5.1e-4)
    assert not np.array_equal(back.history.codes[-1], back.history.codes[0])  # people move


def test_a_version_1_keyframe_still_reads_as_one_without_history(
    jrdb: tuple[Rig, list[Frame]],
) -> None:
    rig, frames = jrdb
    frame = busiest(frames)
    v2 = Keyframe("r1", "b", 3, rig, frame).encode()
    (header_length,) = struct.unpack_from("<I", v2, 6)
    end = 10 + header_length
    v1 = b"RTKF\x01\x00" + v2[6:end] + v2[end + 4 :]  # the ScanRaw bytes without their length
    back = Keyframe.decode(v1).frame
    assert back.history is None
    assert_frames_equal(frame, back)
    with pytest.raises(MessageError, match="ScanRaw"):
        Keyframe.decode(b"RTKF\x01\x00" + v2[6:])  # a version 2 body read as version 1


def test_a_history_that_does_not_fit_its_keyframe_is_refused(
    jrdb: tuple[Rig, list[Frame]], budget: tuple[Rig, list[Frame]]
) -> None:
    rig, frames = jrdb
    frame = with_history(frames, frames[5], 3)
    assert frame.history is not None
    with pytest.raises(ValueError, match="does not precede"):
        dataclasses.replace(frames[2], history=frame.history)  # stamps after the scan
    other = with_history(budget[1], budget[1][5], 3).history
    with pytest.raises(ValueError, match="does not precede"):
        dataclasses.replace(frame, history=other)  # 400 beams for a scan of 1091
    v2 = Keyframe("r1", "b", 3, rig, frame).encode()
    with pytest.raises(MessageError, match="bytes do not hold"):
        Keyframe.decode(v2[:-1])
    (header_length,) = struct.unpack_from("<I", v2, 6)
    history_at = 10 + header_length + 4 + struct.unpack_from("<I", v2, 10 + header_length)[0]
    lying = bytearray(v2)
    struct.pack_into("<H", lying, history_at + 2, 64)  # more scans than a history may hold
    with pytest.raises(MessageError, match="1 to 63"):
        Keyframe.decode(bytes(lying))


def test_keyframe_of_a_real_robot_has_no_truth(jrdb: tuple[Rig, list[Frame]]) -> None:
    rig, frames = jrdb
    frame = busiest(frames)
    bare = Frame(frame.scan, tuple(dataclasses.replace(b, truth=None) for b in frame.boxes))
    back = Keyframe.decode(Keyframe("r1", "b", 0, rig, bare).encode())
    assert back.frame.truth is None and back.frame.odometry is None
    assert all(b.truth is None for b in back.frame.boxes)
    assert_frames_equal(bare, back.frame)


def test_rig_cache_validates_each_rig_once(budget: tuple[Rig, list[Frame]]) -> None:
    rig, frames = budget
    cache = RigCache()
    first, second = (
        Keyframe.decode(Keyframe("r1", "b", i, rig, f).encode(), rigs=cache)
        for i, f in enumerate(frames[:2])
    )
    assert first.rig is second.rig and first.rig == rig


def test_keyframe_checks_its_parts(jrdb: tuple[Rig, list[Frame]]) -> None:
    rig, frames = jrdb
    frame = busiest(frames)
    with pytest.raises(MessageError, match="does not match the rig"):
        Keyframe("r1", "b", 0, rig, Frame(dataclasses.replace(frame.scan, frame_id="other")))
    short = dataclasses.replace(frame.scan, ranges=frame.scan.ranges[:-1])
    with pytest.raises(MessageError, match="does not match the rig"):
        Keyframe("r1", "b", 0, rig, Frame(short))
    stray = dataclasses.replace(frame.boxes[0], camera="nope")
    with pytest.raises(MessageError, match="not in the rig"):
        Keyframe("r1", "b", 0, rig, Frame(frame.scan, (stray,)))
    with pytest.raises(MessageError, match="seq"):
        Keyframe("r1", "b", -1, rig, frame)
    with pytest.raises(ValueError, match="invalid boot"):
        Keyframe("r1", "b/1", 0, rig, frame)


def test_keyframe_encodes_and_decodes_in_well_under_a_millisecond(
    jrdb: tuple[Rig, list[Frame]],
) -> None:
    rig, frames = jrdb
    frame = busiest(frames)
    assert len(frame.scan.ranges) == 1091 and sum(len(b.boxes) for b in frame.boxes) >= 8
    message = Keyframe("r1", "b", 0, rig, frame)
    cache = RigCache()
    times = []
    for _ in range(200):
        start = time.perf_counter()
        Keyframe.decode(message.encode(), rigs=cache)
        times.append(time.perf_counter() - start)
    assert float(np.median(times)) < 1e-3


def announce() -> Announce:
    return Announce("site-a", 3, SHA_A, {"r2": PinnedVersion(1, SHA_B)}, 7, 99, "gpu0")


def summary(version: int) -> VersionSummary:
    return VersionSummary(
        version=version,
        sha256=SHA_A,
        parent=None if version == 1 else version - 1,
        created_at=datetime(2025, 1, 2, 3, 4, 5, tzinfo=UTC),
        metrics={"AP0.5": 0.61, "val_loss": 0.2},
        data_window={"robots": ["r1"], "frames": 120, "first_stamp_ns": 1, "last_stamp_ns": 9},
        active=version == 2,
    )


def staged_announce() -> Announce:
    staged = StagedVersion(4, SHA_B, ("r1", "r3"))
    return dataclasses.replace(announce(), staged=staged, activation=8)


def rollout_summary() -> RolloutSummary:
    return RolloutSummary(
        version=4,
        sha256=SHA_B,
        robots=("r1", "r3"),
        since_ns=100,
        healthy_robot_minutes=12.5,
        needed_robot_minutes=60.0,
        running=("r1",),
        failures={"r3": "probation_refused: AP0.5 -0.1"},
        halt_failures=2,
    )


def control_messages() -> list[object]:
    audit = AuditEntry(8, 100, "alice", "rollback", 3, 2, None, "AP dropped on site A")
    stage = AuditEntry(9, 101, "gpu0", "stage", 2, 4, None, "round from 2", ("r1", "r3"))
    return [
        FrameAck("r1", "b00t", (1, 2, 5)),
        FrameAck("r1", "b00t", ()),
        announce(),
        Announce("c", 1, SHA_B, {}, 0, 0, "t"),
        Announce("c", 1, SHA_B, {}, 4, 0, "t", by_operator=True),
        staged_announce(),
        dataclasses.replace(announce(), recalled=("r1", "r3")),
        dataclasses.replace(announce(), expires_ns=10**18),
        KeyRotation("0123456789abcdef", "A" * 43 + "=", 5, "the old key's laptop was lost"),
        ModelEvent("r1", 5, "refused", 4, SHA_A, "signed by unknown key 0011"),
        ModelEvent("r1", 5, "running", 4, SHA_A, "v4", channel="site-a"),
        ModelEvent("r1", 5, "started", None, None, ""),
        ModelEvent(
            "r1",
            6,
            "probation_refused",
            4,
            SHA_A,
            "AP0.5 0.210 vs 0.402: -0.192 [90% -0.260, -0.120], 60 frames, 400 people",
            channel="site-a",
            figures={"candidate": 0.21, "reference": 0.402, "low": -0.26, "people": 400.0},
        ),
        RoundProgress("demo", "gpu0", 1, 1, "training", 40, 120, None, 7),
        RoundProgress("demo", "gpu0", 2, 2, "published", 2, 2, 3, 8, "AP0.5 0.61 >= active 0.55"),
        RegistryReply("site-a", 2, {"r2": 1}, [summary(1), summary(2)], [audit], None),
        RegistryReply("site-a", 2, {}, [summary(2)], None, {"format_version": 1, "x": [1.5]}),
        RegistryReply("site-a", 2, {}, [summary(2)], [audit, stage], staged=rollout_summary()),
        RegistryReply("site-a", 2, {}, [summary(2)], trainer="gpu0"),
        RegistryError("unknown version 9 on channel site-a"),
        edge_status(),
        ServiceStatus("trainer", "gpu0", 9, 0.0, False, ("thread trainer-ingest died: OSError",)),
    ]


def edge_status() -> ServiceStatus:
    return ServiceStatus(
        role="edge",
        name="r1",
        stamp_ns=10**18,
        uptime_s=12.5,
        healthy=True,
        versions={"site-a": 3, "other": None},
        counters={"scans_detected": 150.0, "outbox_pending": 2.0, "detector_ms_p50": 1.25},
    )


def test_a_service_status_is_bounded_in_every_part_and_as_a_whole() -> None:
    valid = orjson.loads(edge_status().encode())
    too_many = {f"c{i}": 1.0 for i in range(MAX_STATUS_COUNTERS + 1)}
    for bad, reason in (
        ({"counters": too_many}, "counters"),
        ({"counters": {"x": "NaN"}}, "counters"),
        ({"problems": ["p"] * 9}, "problems"),
        ({"versions": {"a/*": 1}}, "versions"),
        ({"name": "r1/*"}, "name"),
        ({"role": "router"}, "role"),
        ({"uptime_s": -1.0}, "uptime_s"),
    ):
        with pytest.raises(MessageError, match=reason):
            ServiceStatus.decode(orjson.dumps({**valid, **bad}))
    with pytest.raises(MessageError, match="exceeds the limit"):
        ServiceStatus.decode(orjson.dumps(valid) + b" " * MAX_STATUS_BYTES)
    # A long problem is cut, not refused: a long exception text still reports the failure.
    long = dataclasses.replace(edge_status(), healthy=False, problems=("x" * 5000,))
    assert ServiceStatus.decode(long.encode()).problems == ("x" * 200,)


@pytest.mark.parametrize("message", control_messages(), ids=lambda m: type(m).__name__)
def test_control_messages_round_trip(message: object) -> None:
    cls = type(message)
    data = message.encode()  # type: ignore[attr-defined]
    version = cls.VERSION  # type: ignore[attr-defined]
    assert orjson.loads(data)["v"] == version
    assert cls.decode(data) == message  # type: ignore[attr-defined]
    expected = f"application/json;rangeteach.{cls.__name__}/{version}"
    assert expected == cls.ENCODING  # type: ignore[attr-defined]


V1_EVENT = {
    "v": 1,
    "robot": "r1",
    "stamp_ns": 5,
    "kind": "refused",
    "version": 4,
    "sha256": SHA_A,
    "reason": "unsigned",
}


def test_a_model_event_of_version_1_still_reads_and_newer_fields_need_version_2() -> None:
    assert ModelEvent.VERSION == 3 and ModelEvent.ENCODING.endswith("ModelEvent/3")
    old = ModelEvent.decode(orjson.dumps(V1_EVENT))  # an edge of the previous release
    assert old == ModelEvent("r1", 5, "refused", 4, SHA_A, "unsigned")
    assert (old.channel, old.figures) == (None, {})
    later = [
        {**V1_EVENT, "channel": "site-a"},
        {**V1_EVENT, "figures": {"low": -0.1}},
        {**V1_EVENT, "kind": "probation_refused"},
        {**V1_EVENT, "v": 4},
        {**V1_EVENT, "v": 0},
        {**V1_EVENT, "v": True},
    ]
    for payload in later:
        with pytest.raises(MessageError, match=r"ModelEvent.*version"):
            ModelEvent.decode(orjson.dumps(payload))
    assert ModelEvent.decode(orjson.dumps({**V1_EVENT, "v": 2, "channel": "site-a"})).channel
    with pytest.raises(MessageError, match="figures"):
        too_many = {f"f{i}": 1.0 for i in range(33)}
        ModelEvent.decode(orjson.dumps({**V1_EVENT, "v": 2, "figures": too_many}))


def test_a_model_event_of_version_2_still_reads_and_running_needs_version_3() -> None:
    v2 = {**V1_EVENT, "v": 2, "kind": "probation_refused", "channel": "site-a"}
    assert ModelEvent.decode(orjson.dumps(v2)).kind == "probation_refused"
    with pytest.raises(MessageError, match="kind 'running' is not in version 2"):
        ModelEvent.decode(orjson.dumps({**v2, "kind": "running"}))
    assert ModelEvent.decode(orjson.dumps({**v2, "v": 3, "kind": "running"})).kind == "running"


def test_round_progress_knows_when_a_round_ended() -> None:
    assert not RoundProgress("c", "t", 1, 1, "validating", 1, 2, None, 0).finished
    assert RoundProgress("c", "t", 1, 1, "rejected", 2, 2, 2, 0).finished
    bad = RoundProgress("c", "t", 1, 1, "training", 0, 5, None, 0).encode()
    with pytest.raises(MessageError, match="RoundProgress"):
        RoundProgress.decode(bad.replace(b'"training"', b'"sleeping"'))
    with pytest.raises(MessageError, match="RoundProgress"):
        RoundProgress.decode(bad.replace(b'"round":1', b'"round":0'))


def test_announce_says_what_each_robot_runs() -> None:
    a = announce()
    assert a.wanted("r2") == (1, SHA_B)
    assert a.wanted("r1") == (3, SHA_A)
    assert a.chosen_by_operator("r2") and not a.chosen_by_operator("r1")  # r2's pin
    rolled_back = dataclasses.replace(a, by_operator=True)
    assert rolled_back.chosen_by_operator("r1")
    v1 = {**orjson.loads(a.encode()), "v": 1}
    for later in ("by_operator", "staged", "recalled", "expires_ns"):
        del v1[later]
    assert Announce.decode(orjson.dumps(v1)) == a  # a trainer of two releases ago
    with pytest.raises(MessageError, match="not in version 1"):
        Announce.decode(orjson.dumps({**v1, "by_operator": True}))


def test_a_staged_version_goes_to_its_canaries_as_a_rounds_version() -> None:
    a = dataclasses.replace(staged_announce(), by_operator=True)  # active: a rollback
    assert a.wanted("r1") == (4, SHA_B) and a.wanted("r3") == (4, SHA_B)
    assert a.wanted("r7") == (3, SHA_A)  # not a canary: the active version
    assert a.wanted("r2") == (1, SHA_B)  # a canary or not, a pin wins
    # A canary's staged version is a round's: probation, whoever chose the active one.
    assert not a.chosen_by_operator("r1") and not a.without_probation("r1")
    assert a.chosen_by_operator("r7") and a.without_probation("r7")
    pinned = dataclasses.replace(a, staged=StagedVersion(4, SHA_B, ("r2",)))
    assert not pinned.canary("r2") and pinned.chosen_by_operator("r2")
    # A halt recalls the canaries: back to the active version at once, not on probation.
    halted = dataclasses.replace(announce(), recalled=("r1",))
    assert halted.wanted("r1") == (3, SHA_A)
    assert halted.without_probation("r1") and not halted.chosen_by_operator("r1")
    assert not halted.without_probation("r3")


def test_an_announce_of_version_2_still_reads_and_staged_fields_need_version_3() -> None:
    v2 = {**orjson.loads(announce().encode()), "v": 2, "by_operator": True}
    del v2["staged"], v2["recalled"], v2["expires_ns"]
    assert Announce.decode(orjson.dumps(v2)) == dataclasses.replace(announce(), by_operator=True)
    staged = orjson.loads(staged_announce().encode())["staged"]
    for later in ({"staged": staged}, {"recalled": ["r1"]}):
        with pytest.raises(MessageError, match="not in version 2"):
            Announce.decode(orjson.dumps({**v2, **later}))


def test_a_registry_reply_of_version_2_still_reads_and_rollouts_need_version_3() -> None:
    audit = [
        {"activation": 8, "stamp_ns": 100, "by": "alice", "action": "rollback",
         "from_version": 3, "to_version": 2, "robot": None, "reason": "worse"},
        {"activation": 8, "stamp_ns": 101, "by": "robot r7", "action": "refused",
         "from_version": 2, "to_version": 2, "robot": "r7", "reason": "probation_refused"},
    ]  # fmt: skip
    v2 = {
        **orjson.loads(RegistryReply("site-a", 2, {}, [summary(2)]).encode()),
        "v": 2,
        "audit": audit,
    }
    del v2["staged"], v2["trainer"]
    old = RegistryReply.decode(orjson.dumps(v2))  # a trainer of the previous release
    assert old.audit is not None and [e.robots for e in old.audit] == [(), ()]
    assert old.staged is None
    staged = orjson.loads(RegistryReply("c", 1, {}, [], staged=rollout_summary()).encode())
    stage = {**audit[0], "action": "stage", "robots": ["r1"]}
    for later in (
        {"staged": staged["staged"]},
        {"audit": [stage]},
        {"audit": [{**audit[0], "action": "halt"}]},
        {"audit": [{**audit[0], "robots": []}]},
    ):
        with pytest.raises(MessageError, match="not in version 2"):
            RegistryReply.decode(orjson.dumps({**v2, **later}))


def test_a_registry_reply_of_version_3_still_reads_without_its_trainer() -> None:
    v3 = {**orjson.loads(RegistryReply("site-a", 2, {}, [summary(2)]).encode()), "v": 3}
    del v3["trainer"]
    assert RegistryReply.decode(orjson.dumps(v3)).trainer is None  # an older trainer's
    with pytest.raises(MessageError, match="not in version 3"):
        RegistryReply.decode(orjson.dumps({**v3, "trainer": "gpu0"}))
    with pytest.raises(MessageError):
        RegistryReply.decode(orjson.dumps({**v3, "v": 4, "trainer": "a/b"}))


def test_weights_bundle_round_trip() -> None:
    weights = bytes(range(256)) * 40
    for onnx in (None, b"\x08\x07onnx" * 30):
        bundle = WeightsBundle(b'{"format_version": 1}', weights, onnx)
        data = bundle.encode()
        assert data[:6] == b"RTWB\x02\x00"
        assert WeightsBundle.decode(data) == bundle
    assert WeightsBundle.ENCODING.endswith("WeightsBundle/2")
    for empty in (
        WeightsBundle(b"", b"x"),
        WeightsBundle(b"{}", b""),
        WeightsBundle(b"{}", b"x", b""),
    ):
        with pytest.raises(MessageError, match="non-empty"):
            empty.encode()


def test_signed_message_round_trip_and_limits() -> None:
    for chain in ((), (b"first rotation", b"second")):
        message = SignedMessage(b'{"v": 4}', "ed25519:0123456789abcdef:" + "A" * 88, chain)
        data = message.encode()
        assert data[:6] == b"RTSG\x01\x00"
        assert SignedMessage.decode(data) == message
    assert SignedMessage.ENCODING.endswith("SignedMessage/1")
    too_many = SignedMessage(b"{}", "ed25519:x:y", (b"l",) * (MAX_CHAIN_LINKS + 1))
    with pytest.raises(MessageError, match="more than 8 key rotations"):
        too_many.encode()
    claim = struct.pack("<I", MAX_SIGNED_BODY_BYTES + 1)
    data = struct.pack("<4sHI", b"RTSG", 1, 3) + b"sig" + claim + b"x" * 10
    with pytest.raises(MessageError, match=r"body of \d+ bytes exceeds the limit"):
        SignedMessage.decode(data)
    with pytest.raises(MessageError, match="not ASCII"):
        SignedMessage.decode(struct.pack("<4sHI", b"RTSG", 1, 2) + "é".encode() + b"\0" * 4)


def version_1_bundle(manifest: bytes, weights: bytes) -> bytes:
    """A bundle as a trainer of before ONNX files sent it: the weights are the rest."""
    return struct.pack("<4sHI", b"RTWB", 1, len(manifest)) + manifest + weights


def test_a_version_1_bundle_still_reads_as_one_without_an_onnx_file() -> None:
    old = version_1_bundle(b'{"format_version": 1}', b"w" * 100)
    assert WeightsBundle.decode(old) == WeightsBundle(b'{"format_version": 1}', b"w" * 100)
    assert WeightsBundle.decode(old).onnx is None
    rng = random.Random(7)
    for cut in range(len(old)):
        only_message_errors(WeightsBundle.decode, old[:cut])
    for _ in range(100):
        flip = bytearray(old)
        flip[rng.randrange(len(flip))] ^= 1 << rng.randrange(8)
        only_message_errors(WeightsBundle.decode, bytes(flip))
    with pytest.raises(MessageError, match="version 3"):
        WeightsBundle.decode(old[:4] + b"\x03\x00" + old[6:])


def test_bundle_parts_over_their_limits_are_refused_before_they_are_read() -> None:
    manifest = b"{}"
    # A header claiming more weights than allowed: refused by the length, not read.
    claim = struct.pack("<I", MAX_WEIGHTS_BYTES + 1)
    data = struct.pack("<4sHI", b"RTWB", 2, len(manifest)) + manifest + claim + b"w" * 10
    with pytest.raises(MessageError, match=r"weights of \d+ bytes exceeds the limit"):
        WeightsBundle.decode(data)
    big = b" " * MAX_MANIFEST_BYTES + b"{}"
    with pytest.raises(MessageError, match=r"manifest of \d+ bytes exceeds the limit"):
        WeightsBundle(big, b"w").encode()
    with pytest.raises(MessageError, match=r"manifest of \d+ bytes exceeds the limit"):
        WeightsBundle.decode(version_1_bundle(big, b"w"))


# ---------------------------------------------------------------- registry requests


@pytest.mark.parametrize(
    "request_",
    [
        RegistryRequest(op="list"),
        RegistryRequest(op="show", version=3),
        RegistryRequest(op="rollback", version=2, reason="AP fell = bad; 100%"),
        RegistryRequest(
            op="pin",
            version=1,
            robot="r2",
            nonce="0f" * 16,
            stamp_ns=1_766_000_000_000_000_000,
            signature="ed25519:0123456789abcdef:" + "A" * 86 + "==",
        ),
        RegistryRequest(op="unpin", robot="r2"),
    ],
)
def test_registry_request_travels_as_zenoh_parameters(request_: RegistryRequest) -> None:
    text = request_.to_parameters()
    assert text.startswith(f"op={request_.op}")
    assert RegistryRequest.from_parameters_text(str(zenoh.Parameters(text))) == request_
    pairs = dict(part.split("=") for part in text.split(";"))
    assert RegistryRequest.from_parameters(pairs) == request_


def test_registry_request_text_is_readable() -> None:
    request_ = RegistryRequest(op="rollback", version=2, reason="worse at night")
    assert request_.to_parameters() == "op=rollback;version=2;reason=worse%20at%20night"


@pytest.mark.parametrize(
    ("params", "reason"),
    [
        ({"op": "delete"}, "op"),
        ({}, "op"),
        ({"op": "show", "version": "two"}, "not a non-negative integer"),
        ({"op": "show", "version": "-1"}, "not a non-negative integer"),
        ({"op": "show", "version": "1.0"}, "not a non-negative integer"),
        ({"op": "rollback"}, "needs version"),
        ({"op": "pin", "version": "1"}, "needs robot"),
        ({"op": "unpin"}, "needs robot"),
        ({"op": "pin", "version": "1", "robot": "a*"}, "invalid robot"),
        ({"op": "list", "force": "1"}, "unknown parameters"),
        ({"op": "list", "by": "alice"}, "unknown parameters"),  # the signature says who
        ({"op": "halt", "stamp_ns": "1e9"}, "stamp_ns '1e9' is not a non-negative integer"),
        ({"op": "halt", "nonce": "xyz"}, "nonce"),
        ({"op": "halt", "signature": "s" * 200}, "signature"),
    ],
)
def test_bad_registry_requests_are_message_errors(params: dict[str, str], reason: str) -> None:
    with pytest.raises(MessageError, match=reason):
        RegistryRequest.from_parameters(params)


# ---------------------------------------------------------------- bad bytes


def decoders(rig: Rig, frame: Frame) -> dict[str, tuple[Callable[[bytes], object], bytes]]:
    """Every decoder with one valid payload."""
    cache = RigCache()
    valid: dict[str, tuple[Callable[[bytes], object], bytes]] = {
        "ScanMsg": (ScanMsg.decode, ScanMsg(frame.scan).encode()),
        "BoxesMsg": (BoxesMsg.decode, BoxesMsg(frame.boxes[0]).encode()),
        "TracksMsg": (TracksMsg.decode, some_tracks().encode()),
        "DetectionsMsg": (
            DetectionsMsg.decode,
            DetectionsMsg("r1", 1, 2, np.ones((3, 2)), np.ones(3) / 2, 3.0).encode(),
        ),
        "Keyframe": (
            lambda d: Keyframe.decode(d, rigs=cache),
            Keyframe("r1", "b", 1, rig, frame).encode(),
        ),
        "WeightsBundle": (
            WeightsBundle.decode,
            WeightsBundle(b"{}", b"w" * 100, b"o" * 50).encode(),
        ),
        "SimTruthMsg": (SimTruthMsg.decode, SimTruthMsg("r1", _truth_of(frame)).encode()),
        "SignedMessage": (
            SignedMessage.decode,
            SignedMessage(b"{}", "ed25519:0123456789abcdef:" + "A" * 88, (b"link",)).encode(),
        ),
    }
    for message in control_messages():
        cls = type(message)
        valid.setdefault(cls.__name__, (cls.decode, message.encode()))  # type: ignore[attr-defined]
    return valid


def only_message_errors(decode: Callable[[bytes], object], data: object) -> None:
    with contextlib.suppress(MessageError):
        decode(data)  # type: ignore[arg-type]


def test_every_decoder_survives_garbage_truncation_and_bit_flips(
    jrdb: tuple[Rig, list[Frame]],
) -> None:
    rig, frames = jrdb
    rng = random.Random(5)
    frame = with_history(frames, busiest(frames), 2)
    for name, (decode, valid) in decoders(rig, frame).items():
        decode(valid)
        garbage = [rng.randbytes(rng.randrange(0, 300)) for _ in range(150)]
        truncated = [valid[: rng.randrange(0, len(valid))] for _ in range(100)]
        flipped = []
        for _ in range(100):
            flip = bytearray(valid)
            flip[rng.randrange(len(flip))] ^= 1 << rng.randrange(8)
            flipped.append(bytes(flip))
        prefixed = [valid[:6] + g for g in garbage[:50]]  # right magic, garbage after it
        for data in (*garbage, *truncated, *flipped, *prefixed, b"", b"null", b"[]", b'"v"'):
            only_message_errors(decode, data)
        for not_bytes in (None, "text", 12, [1, 2]):
            with pytest.raises(MessageError, match=name):
                decode(not_bytes)  # type: ignore[arg-type]


@pytest.mark.parametrize("message", control_messages()[:6], ids=lambda m: type(m).__name__)
def test_json_fields_of_the_wrong_kind_are_message_errors(message: object) -> None:
    cls = type(message)
    valid = orjson.loads(message.encode())  # type: ignore[attr-defined]
    for field in valid:
        wrongs: tuple[object, ...] = (None, "x", -1, 1.5, [], {}, True, 10**30)
        for wrong in wrongs:
            body = json.dumps({**valid, field: wrong}).encode()  # big ints too
            only_message_errors(cls.decode, body)  # type: ignore[attr-defined]
    with pytest.raises(MessageError, match=r"unknown|Unexpected|extra"):
        cls.decode(orjson.dumps({**valid, "extra": 1}))  # type: ignore[attr-defined]


@pytest.mark.parametrize("version", [0, "next", "1", None, True])
def test_other_json_versions_are_refused(version: object) -> None:
    for message in control_messages():
        newest = type(message).VERSION  # type: ignore[attr-defined]
        v = newest + 1 if version == "next" else version
        body = {**orjson.loads(message.encode()), "v": v}  # type: ignore[attr-defined]
        with pytest.raises(MessageError, match="version"):
            type(message).decode(orjson.dumps(body))  # type: ignore[attr-defined]
    detections = DetectionsMsg("r", 1, 1, np.zeros((1, 2)), np.ones(1), 1)
    body = {**orjson.loads(detections.encode()), "v": 2 if version == "next" else version}
    with pytest.raises(MessageError, match="version"):
        DetectionsMsg.decode(orjson.dumps(body))


def test_binary_messages_refuse_other_magics_and_versions(jrdb: tuple[Rig, list[Frame]]) -> None:
    rig, frames = jrdb
    keyframe = Keyframe("r1", "b", 1, rig, busiest(frames)).encode()
    bundle = WeightsBundle(b"{}", b"w").encode()
    with pytest.raises(MessageError, match="magic"):
        Keyframe.decode(bundle)
    with pytest.raises(MessageError, match="magic"):
        WeightsBundle.decode(keyframe)
    with pytest.raises(MessageError, match="version 3"):
        Keyframe.decode(keyframe[:4] + b"\x03\x00" + keyframe[6:])
    with pytest.raises(MessageError, match="truncated"):
        WeightsBundle.decode(bundle[:7] + b"\xff" + bundle[8:])
    with pytest.raises(MessageError, match="ScanMsg"):
        ScanMsg.decode(encode_scan_raw(frames[0].scan)[:-2])


def test_nan_where_not_allowed_is_refused() -> None:
    body = {"v": 1, "robot": "r", "stamp_ns": 1, "model_version": 1, "scores": [1.0]}
    bad = orjson.dumps({**body, "xy": [[0.0, 0.0]], "latency_ms": 1.0}).replace(b"0.0]]", b"NaN]]")
    with pytest.raises(MessageError):
        DetectionsMsg.decode(bad)
    with pytest.raises(MessageError):
        ScanMsg(dataclasses.replace(some_scan(), angle_increment=float("nan"))).encode()
    reply = orjson.loads(RegistryReply("c", 1, {}, [summary(1)]).encode())
    reply["versions"][0]["metrics"] = {"AP": None}
    with pytest.raises(MessageError, match="metrics"):
        RegistryReply.decode(orjson.dumps(reply))
