"""The simulated robot end to end: presets, determinism, truth, faults, cost."""

from __future__ import annotations

import numpy as np
import pytest

from common.data.frame import CameraBoxes
from common.data.sensors import scan_points_3d
from common.sim.scenarios import PRESET_NAMES, Faults, PresetName, jrdb_like, preset
from common.sim.simulation import ScanRecord, SequenceSimulator, simulate_frames, true_camera


def records(name: PresetName, seconds: float, seed: int = 1, sequence: int = 0) -> list[object]:
    return list(SequenceSimulator(preset(name), seed, sequence).run(seconds))


@pytest.mark.parametrize(
    ("name", "beams", "angle_min", "increment_deg"),
    [
        ("drow-like", 450, np.radians(-112.25), 0.5),
        ("jrdb-like", 1091, -np.pi, 360 / 1091),
        ("budget-robot", 400, 0.0, 0.9),
    ],
)
def test_preset_scan_geometry(
    name: PresetName, beams: int, angle_min: float, increment_deg: float
) -> None:
    scans = [r.scan for r in records(name, 1.0) if isinstance(r, ScanRecord)]
    rate = preset(name).rig.lidar.rate_hz
    assert len(scans) == round(rate)
    for scan in scans:
        assert scan.ranges.shape == (beams,) and scan.ranges.dtype == np.float32
        assert scan.angle_min == pytest.approx(angle_min)
        assert np.degrees(scan.angle_increment) == pytest.approx(increment_deg)
    stamps = np.array([s.stamp_ns for s in scans])
    np.testing.assert_allclose(np.diff(stamps), 1e9 / rate, atol=1)


def test_no_returns_use_the_sensors_encoding() -> None:
    budget = [r.scan for r in records("budget-robot", 2.0) if isinstance(r, ScanRecord)]
    r = np.concatenate([s.ranges for s in budget])
    assert (r == 0.0).any() and np.isfinite(r).all()  # triangulation scanners report 0
    jrdb = [r.scan for r in records("jrdb-like", 1.0) if isinstance(r, ScanRecord)]
    assert np.isnan(np.concatenate([s.ranges for s in jrdb])).any()


def test_deterministic_for_a_seed() -> None:
    a = simulate_frames(jrdb_like(), seed=5, seconds=1.0)
    b = simulate_frames(jrdb_like(), seed=5, seconds=1.0)
    c = simulate_frames(jrdb_like(), seed=6, seconds=1.0)
    for fa, fb in zip(a, b, strict=True):
        np.testing.assert_array_equal(fa.scan.ranges, fb.scan.ranges)
        assert [x.boxes.tobytes() for x in fa.boxes] == [x.boxes.tobytes() for x in fb.boxes]
    assert not all(
        np.array_equal(fa.scan.ranges, fc.scan.ranges, equal_nan=True)
        for fa, fc in zip(a, c, strict=True)
    )


def test_truth_follows_the_visibility_rule() -> None:
    frames = simulate_frames(jrdb_like(), seed=3, seconds=3.0)
    people = 0
    for frame in frames:
        assert frame.truth is not None
        valid = frame.scan.valid()
        pts = scan_points_3d(frame.scan.ranges[valid], frame.scan.angles()[valid])[:, :2]
        for xy, n in zip(frame.truth.xy, frame.truth.num_points, strict=True):
            assert n == int((np.linalg.norm(pts - xy, axis=1) <= 0.5).sum())
            people += 1
        assert (frame.truth.visible == (frame.truth.num_points >= 5)).all()
    assert people > 0


def test_frames_pair_boxes_causally_within_tolerance() -> None:
    frames = simulate_frames(jrdb_like(), seed=2, seconds=3.0, tolerance_s=0.05)
    paired = [f for f in frames if f.boxes]
    assert len(paired) > 0.8 * len(frames)
    for frame in paired:
        for boxes in frame.boxes:
            lag = frame.scan.stamp_ns - boxes.stamp_ns
            assert 0 <= lag <= 50_000_000


def test_time_offset_fault_shifts_camera_stamps() -> None:
    base = jrdb_like()
    shifted = base.model_copy(update={"faults": Faults(time_offset_s=0.2)})
    a = [r for r in SequenceSimulator(base, 4).run(1.0) if isinstance(r, CameraBoxes)]
    b = [r for r in SequenceSimulator(shifted, 4).run(1.0) if isinstance(r, CameraBoxes)]
    # Faults draw no randomness, so both runs share a world and a clock.
    assert [y.stamp_ns - x.stamp_ns for x, y in zip(a, b, strict=True)] == [200_000_000] * len(a)


def test_calibration_fault_moves_the_true_camera_only() -> None:
    cam = jrdb_like().rig.cameras[0]
    moved = true_camera(cam, Faults(calib_rpy_deg=(0.0, 0.0, 2.0)))
    point = np.array([[5.0, 0.0, 0.0]])
    du = moved.project(point)[0][0, 0] - cam.project(point)[0][0, 0]
    assert abs(abs(du) - 3760 * 2.0 / 360) < 1.0  # 2 degrees of yaw on the panorama
    np.testing.assert_allclose(true_camera(cam, Faults()).T_camera_lidar, cam.T_camera_lidar)


# With 400 beams (0.9 degrees) a person has 5 points within 0.5 m only inside ~2.5 m.
MIN_LIDAR_VISIBLE = {"drow-like": 0.2, "jrdb-like": 0.2, "budget-robot": 0.0}


@pytest.mark.parametrize("name", PRESET_NAMES)
def test_presets_are_not_too_easy(name: PresetName) -> None:
    """The paper's failure cases occur: missed people, false boxes, people the LiDAR barely sees."""
    frames: list[object] = []
    for seq in range(3):
        frames += records(name, 6.0, seed=11, sequence=seq)
    boxes = [r for r in frames if isinstance(r, CameraBoxes)]
    truths = [r.truth for r in frames if isinstance(r, ScanRecord)]
    ids = np.concatenate([b.truth.box_person_ids for b in boxes if b.truth is not None])
    in_view = sum(len(b.truth.person_ids) for b in boxes if b.truth is not None)
    found = sum(
        len(np.unique(b.truth.box_person_ids[b.truth.box_person_ids >= 0]))
        for b in boxes
        if b.truth is not None
    )
    assert (ids < 0).any(), "the image detector should make false positives"
    assert 0.2 < found / in_view < 0.98, "the image detector should miss some people"
    visible = np.concatenate([t.visible for t in truths])
    assert MIN_LIDAR_VISIBLE[name] < visible.mean() < 0.99, "some people should be hidden"


def test_a_crowded_scene_gives_every_scan() -> None:
    # Its speed is bench.sim_speed's to measure, not a test's.
    crowded = jrdb_like().model_copy(update={"people_min": 40, "people_max": 40})
    sim = SequenceSimulator(crowded, 0)
    scans = sum(isinstance(r, ScanRecord) for r in sim.run(2.0))
    assert scans == 30
