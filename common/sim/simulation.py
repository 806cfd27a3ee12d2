"""One simulated sequence: the world advances from sensor trigger to sensor trigger.

The LiDAR and each camera trigger on their own clocks (each camera a few
milliseconds ahead of the LiDAR, drawn per sequence, as on a robot without hardware
sync); each record carries the stamp the sensor would report. Ground truth is taken
at the scan's instant.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from common.data.frame import CameraBoxes, Frame, GroundTruth, Odometry, Scan, count_points_near
from common.data.geometry import Transform
from common.data.sensors import CameraModel, matrix_rows, scan_points_3d
from common.data.sync import FrameAssembler
from common.sim.camera import detect_people
from common.sim.lidar import simulate_scan
from common.sim.people import Crowd
from common.sim.robot import Robot
from common.sim.scenarios import Faults, Preset, build_world

NS = 1_000_000_000
# Sequences start at a fixed epoch (2024-01-01) so stamps look like a robot's and
# a negative camera offset never makes a negative stamp.
EPOCH_NS = 1_704_067_200 * NS


@dataclass(frozen=True)
class ScanRecord:
    """What the robot logs at a scan: the scan, its odometry, and the simulator's truth."""

    scan: Scan
    odometry: Odometry
    truth: GroundTruth


Record = ScanRecord | CameraBoxes


def true_camera(camera: CameraModel, faults: Faults) -> CameraModel:
    """The camera as it really sits: the reported extrinsics composed with the error."""
    error = Transform.from_xyz_rpy(*faults.calib_xyz_m, *np.radians(faults.calib_rpy_deg))
    T_true = camera.transform.compose(error)
    return camera.model_copy(update={"T_camera_lidar": matrix_rows(T_true)})


def sequence_rng(seed: int, sequence: int) -> np.random.Generator:
    """Independent, reproducible streams per (seed, sequence)."""
    return np.random.default_rng(np.random.SeedSequence([seed, sequence]))


class SequenceSimulator:
    """A robot in one place with one crowd; ``run`` yields its records in time order."""

    def __init__(self, preset: Preset, seed: int, sequence: int = 0) -> None:
        self.preset = preset
        self._rng = sequence_rng(seed, sequence)
        rng = self._rng
        self.place = preset.places[int(rng.integers(len(preset.places)))]
        self.world = build_world(self.place, rng)
        self.robot = Robot(self.world, preset.robot, rng)
        count = int(rng.integers(preset.people_min, preset.people_max + 1))
        keep_clear = [(self.robot.pose.x, self.robot.pose.y, 1.0)]
        self.crowd = Crowd.spawn(self.world, preset.crowd, count, rng, keep_clear=keep_clear)
        self._true_cameras = tuple(true_camera(c, preset.faults) for c in preset.rig.cameras)
        # Each camera exposes a little before the scan it goes with (loosely locked clocks).
        lead = preset.camera_lead_s
        self._camera_phase = [
            float(-rng.uniform(*lead) % (1.0 / c.rate_hz)) for c in preset.rig.cameras
        ]
        self.time = 0.0

    def run(self, seconds: float) -> Iterator[Record]:
        lidar = self.preset.rig.lidar
        cameras = self.preset.rig.cameras
        next_scan = 0
        next_frame = [0] * len(cameras)
        while True:
            t_scan = next_scan / lidar.rate_hz
            t_cams = [
                phase + k / cam.rate_hz
                for phase, k, cam in zip(self._camera_phase, next_frame, cameras, strict=True)
            ]
            t_next = min([t_scan, *t_cams])
            if t_next >= seconds:
                return
            self._advance_to(t_next)
            if t_scan == t_next:
                yield self._scan_record(t_scan)
                next_scan += 1
            for i, t_cam in enumerate(t_cams):
                if t_cam == t_next:
                    yield self._camera_record(i, t_cam)
                    next_frame[i] += 1

    def _advance_to(self, t: float) -> None:
        dt = t - self.time
        if dt <= 0.0:
            return
        people = self.crowd.bodies().xy
        self.robot.step(dt, self.world, self._rng, people)
        self.crowd.step(dt, self.world, self._rng, np.array([self.robot.pose.x, self.robot.pose.y]))
        self.time = t

    def _lidar_pose(self) -> Transform:
        """T_world_lidar: the robot's pose at the LiDAR's mounting height."""
        return self.robot.pose.transform(self.preset.rig.lidar.mounting_height)

    def _scan_record(self, t: float) -> ScanRecord:
        preset, lidar = self.preset, self.preset.rig.lidar
        stamp = EPOCH_NS + round(t * NS)
        circles, _, dropout = self.crowd.leg_circles(lidar.mounting_height)
        ranges = simulate_scan(
            self.world,
            lidar,
            preset.scanners,
            preset.noise,
            self.robot.pose,
            circles,
            dropout,
            self._rng,
        )
        scan = Scan(
            stamp_ns=stamp,
            frame_id=lidar.frame_id,
            angle_min=lidar.angle_min,
            angle_increment=lidar.angle_increment,
            range_min=lidar.range_min,
            range_max=lidar.range_max,
            ranges=ranges,
        )
        return ScanRecord(scan, self._odometry(stamp), self._ground_truth(scan))

    def _ground_truth(self, scan: Scan) -> GroundTruth:
        ids, xy_world = self.crowd.centres()
        T_lidar_world = self._lidar_pose().inverse()
        pts_world = np.concatenate([xy_world, np.zeros((len(xy_world), 1))], axis=1)
        xy = T_lidar_world.apply(pts_world)[:, :2] if len(ids) else np.zeros((0, 2))
        valid = scan.valid()
        points = scan_points_3d(scan.ranges[valid], scan.angles()[valid])[:, :2]
        return GroundTruth(
            stamp_ns=scan.stamp_ns,
            ids=ids.astype(np.int64),
            xy=xy.astype(np.float32),
            num_points=count_points_near(xy, points),
        )

    def _odometry(self, stamp: int) -> Odometry:
        odom = self.robot.odom
        return Odometry(
            stamp_ns=stamp,
            x=odom.x,
            y=odom.y,
            yaw=odom.yaw,
            vx=self.robot.speed,
            wz=self.robot.turn_rate,
        )

    def _camera_record(self, index: int, t: float) -> CameraBoxes:
        camera = self._true_cameras[index]
        T_world_camera = self._lidar_pose().compose(camera.transform.inverse())
        stamp = EPOCH_NS + round((t + self.preset.faults.time_offset_s) * NS)
        return detect_people(
            camera,
            T_world_camera,
            self.world,
            self.crowd.bodies(),
            self.preset.detector,
            self._rng,
            stamp,
        )


def record_stamp(record: Record) -> int:
    return record.scan.stamp_ns if isinstance(record, ScanRecord) else record.stamp_ns


def assemble_frames(
    records: Iterable[Record], camera_names: tuple[str, ...], *, tolerance_s: float = 0.05
) -> Iterator[Frame]:
    """Frames of records that arrive in stamp order, each as soon as its pairing is final.

    The streaming form of ``frames_from_records``, for a simulated robot that runs live.
    """
    assembler = FrameAssembler(camera_names, round(tolerance_s * NS), causal=True)
    for record in records:
        yield from assembler.advance(record_stamp(record))
        if isinstance(record, ScanRecord):
            assembler.add_scan(record.scan)
            assembler.add_odometry(record.odometry)
            assembler.add_truth(record.truth)
        else:
            assembler.add_boxes(record)
    yield from assembler.drain()


def frames_from_records(
    records: list[Record], camera_names: tuple[str, ...], *, tolerance_s: float = 0.05
) -> list[Frame]:
    """Pair every scan with each camera's boxes as a live robot would (causal, in tolerance).

    The same assembler pairs frames read from a file, so both paths agree.
    """
    ordered = sorted(records, key=record_stamp)
    return list(assemble_frames(ordered, camera_names, tolerance_s=tolerance_s))


def simulate_frames(
    preset: Preset, seed: int, seconds: float, *, sequence: int = 0, tolerance_s: float = 0.05
) -> list[Frame]:
    """A whole sequence in memory, paired like ``common.data.dataset.read_frames`` pairs a file."""
    records = list(SequenceSimulator(preset, seed, sequence).run(seconds))
    names = tuple(c.name for c in preset.rig.cameras)
    return frames_from_records(records, names, tolerance_s=tolerance_s)


def place_scans(
    preset: Preset, seed: int, count: int, *, per_place: int = 4, every: int = 8
) -> list[Scan]:
    """``count`` scans of simulated places: ``per_place`` scans ``every`` scans apart from
    each place (sequence) in turn, so that a few dozen scans see many rooms and crowds."""
    seconds = (per_place * every + 1) / preset.rig.lidar.rate_hz
    scans: list[Scan] = []
    sequence = 0
    while len(scans) < count:
        frames = simulate_frames(preset, seed, seconds, sequence=sequence)
        scans += [f.scan for f in frames[::every][:per_place]][: count - len(scans)]
        sequence += 1
    return scans


def sequence_durations(sequence_seconds: float, seconds: float | None) -> Iterator[float]:
    """How long each of a run's sequences lasts: ``sequence_seconds`` until ``seconds`` are
    used up (``None``: forever)."""
    if seconds is None:
        yield from itertools.repeat(sequence_seconds)
        return
    left = seconds
    while left > 0:
        yield min(sequence_seconds, left)
        left -= sequence_seconds
