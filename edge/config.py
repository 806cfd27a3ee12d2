"""``EdgeConfig``: every setting of the edge agent and its default, in one place.

Loaded with ``common.config.load_config``: these defaults < ``deploy/edge.yaml`` <
``RANGETEACH_EDGE_*`` environment variables < the command line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.config import deep_merge
from common.data.frame import MAX_HISTORY_SCANS
from common.data.retention import GIB, RetentionConfig
from common.data.ros.messages import RosDistro
from common.data.ros.scans import PERSON_CLASSES
from common.data.ros.topics import TopicMapping
from common.metrics_server import MetricsConfig
from common.perception.detector import Precision
from common.perception.tracking.static import StaticParams
from common.perception.tracking.tracker import TrackerParams
from common.sim.scenarios import Preset, PresetName, preset
from common.wire.bus import ZenohSettings
from common.wire.messages import ChannelName, RobotName

_FROZEN = ConfigDict(frozen=True, extra="forbid")
MIB = 1 << 20


class SourceConfig(BaseModel):
    """Where scans come from: the simulator as a live robot, a replayed recording (any that
    ``common.data.recording`` reads: ``rosbag`` names the bag case, ``topics`` maps it), or
    a ROS 2 robot's topics (``ros2``: the settings are ``EdgeConfig.ros2``)."""

    model_config = _FROZEN

    kind: Literal["sim", "replay", "ros2", "rosbag"] = "sim"
    speed: float = Field(default=1.0, gt=0.0, le=1000.0, description="x real time")
    # sim
    preset: PresetName = "jrdb-like"
    preset_overrides: dict[str, Any] = Field(default_factory=dict)
    seed: int = 0
    seconds: float | None = Field(default=None, gt=0.0, description="sim: None runs forever")
    sequence_seconds: float = Field(default=60.0, gt=0.0, description="sim: one place and crowd")
    # replay
    replay: tuple[Path, ...] = ()
    topics: TopicMapping = TopicMapping()
    loop: bool = False
    tolerance_s: float = Field(default=0.05, ge=0.0, le=1.0, description="scan-box pairing")

    @model_validator(mode="after")
    def _replay_has_files(self) -> Self:
        if self.kind in ("replay", "rosbag") and not self.replay:
            raise ValueError(f"source kind {self.kind} needs files (--source {self.kind} FILES...)")
        return self

    def resolved_preset(self) -> Preset:
        """The preset with ``preset_overrides`` applied and validated."""
        base = preset(self.preset)
        return Preset.model_validate(deep_merge(base.model_dump(), self.preset_overrides))


class Ros2Camera(BaseModel):
    """One camera of a ROS 2 robot: its image detector's boxes and, usually, its CameraInfo."""

    model_config = _FROZEN

    name: str = Field(pattern=r"^[A-Za-z0-9_\-]+$", description="rangeteach's name for it")
    detections_topic: str = Field(description="vision_msgs/Detection2DArray")
    camera_info_topic: str | None = Field(
        default=None, description="sensor_msgs/CameraInfo; None: the calibration YAML has it"
    )
    rectified: bool = Field(
        default=False, description="boxes are in the rectified image (P), not the raw one (K, D)"
    )


class Ros2Outputs(BaseModel):
    """What the edge publishes to the ROS 2 graph, in the scan's frame and stamp."""

    model_config = _FROZEN

    enabled: Literal["auto", "on", "off"] = Field(
        default="auto", description="auto: when the source is ros2"
    )
    poses_topic: str = Field(default="people/poses", description="geometry_msgs/PoseArray")
    markers_topic: str = Field(
        default="people/markers", description="visualization_msgs/MarkerArray"
    )
    detections_topic: str = Field(
        default="people/detections", description="vision_msgs/Detection3DArray"
    )
    min_score: float = Field(
        default=0.5, ge=0.0, le=1.0, description="people scored below: left out"
    )
    people_topic: str = Field(
        default="people", description="people_msgs/People, the tracks (tracking.enabled)"
    )
    track_markers_topic: str = Field(
        default="people/track_markers",
        description="visualization_msgs/MarkerArray: tracks with ids and velocity arrows",
    )


class Ros2Config(BaseModel):
    """The robot's ROS 2 graph over rmw_zenoh, joined with the agent's own Zenoh session.

    Topics resolve as ROS resolves them: relative names (``scan``) inside ``namespace``,
    absolute ones (``/tf_static``) as they are. The robot's router is usually
    ``tcp/localhost:7447`` (``--connect``).
    """

    model_config = _FROZEN

    domain_id: int = Field(default=0, ge=0, le=232, description="ROS_DOMAIN_ID")
    namespace: str = Field(default="", pattern=r"^(/?[A-Za-z0-9_]+)*/?$")
    distro: RosDistro = Field(
        default="jazzy", description="key format of what the edge publishes (humble: no hashes)"
    )
    node: str = Field(default="rangeteach_edge", pattern=r"^[A-Za-z][A-Za-z0-9_]*$")
    scan_topic: str = Field(default="scan", description="sensor_msgs/LaserScan")
    cameras: tuple[Ros2Camera, ...] = ()
    calibration: Path | None = Field(
        default=None, description="calibration YAML; wins over CameraInfo and /tf_static"
    )
    tf_static_topic: str = "/tf_static"
    odometry_topic: str | None = Field(default=None, description="nav_msgs/Odometry, e.g. odom")
    person_classes: tuple[str, ...] = Field(default=PERSON_CLASSES, min_length=1)
    mounting_height: float | None = Field(
        default=None,
        gt=0.0,
        le=3.0,
        description="scan plane above ground, m; None: from /tf_static (ground_frame -> scan)",
    )
    ground_frame: str = "base_footprint"
    scan_rate_hz: float = Field(
        default=15.0, gt=0.0, le=200.0, description="when LaserScan.scan_time is 0"
    )
    box_wait_s: float = Field(
        default=0.15,
        ge=0.0,
        le=2.0,
        description="how long a scan waits for camera boxes stamped after it (latency of the "
        "image detector); the scan's detections wait as long",
    )
    startup_timeout_s: float = Field(
        default=30.0, gt=0.0, description="for the first LaserScan; then edge-agent exits 1"
    )
    queue_size: int = Field(default=256, ge=8, description="messages waiting to be decoded")
    outputs: Ros2Outputs = Ros2Outputs()

    @model_validator(mode="after")
    def _cameras_unique(self) -> Self:
        names = [c.name for c in self.cameras]
        if len(set(names)) != len(names):
            raise ValueError(f"ros2 camera names must be unique, got {names}")
        return self


class LogConfig(BaseModel):
    """The agent's own MCAP log (scans, boxes, detections, model events), rotated."""

    model_config = _FROZEN

    directory: Path | None = Field(default=Path("var/edge/logs"), description="None: no log")
    max_bytes: int = Field(default=256 * MIB, ge=MIB)
    max_seconds: float = Field(default=600.0, gt=0.0)
    flush_interval_s: float = Field(default=2.0, gt=0.0)
    retention: RetentionConfig = Field(
        default=RetentionConfig(max_bytes=8 * GIB, max_age_s=14 * 86400.0),
        description="the directory's finished segments, oldest first (a robot's disk is small)",
    )


class FetchConfig(BaseModel):
    """Getting weights from the trainer's queryable."""

    model_config = _FROZEN

    timeout_s: float = Field(default=10.0, gt=0.0)
    retries: int = Field(default=3, ge=0, description="tries after the first")
    backoff_s: float = Field(default=0.5, ge=0.0, description="doubles after each failure")


class ProbationConfig(BaseModel):
    """A round's new version on trial beside the running one, then watched once it runs.

    In shadow, the new version detects every ``every_k``-th scan that came with camera
    boxes, after the running version's detections are out, within ``cpu_share`` of the
    detector thread's time. Both are scored against that scan's pseudo-labels inside the
    cameras' views (the trainer's rule, a proxy for truth). After ``min_scans`` shadow scans
    with ``min_people`` labelled people over ``min_blocks`` stretches of ``block_s`` seconds
    of sensor time (places: the bootstrap resamples them, as the trainer's gate does), the
    paired bootstrap interval of the AP difference decides once: the new version takes
    over when the difference is at least ``-tolerance`` and the interval's low end at least
    ``-margin``; otherwise it is refused (also when ``max_scans`` shadow scans bring too
    little evidence, or it fails on a scan).
    Then, for ``watch_scans`` scans, its detection statistics are compared with those of the
    version it replaced: a collapse rolls back to that version (the last known good).
    """

    model_config = _FROZEN

    enabled: bool = Field(
        default=True, description="False: a new version runs at once (still watched)"
    )
    every_k: int = Field(default=3, ge=1, description="shadow every k-th scan with boxes")
    cpu_share: float = Field(
        default=0.3, gt=0.0, lt=1.0, description="of the detector thread's time, at most"
    )
    min_scans: int = Field(default=100, ge=1, description="shadow scans before deciding")
    min_people: int = Field(default=200, ge=1, description="labelled people before deciding")
    min_blocks: int = Field(default=5, ge=2, description="...in this many stretches...")
    block_s: float = Field(
        default=10.0, gt=0.0, description="...of this many sensor seconds (one place)"
    )
    max_scans: int = Field(
        default=2000, ge=1, description="shadow scans without that evidence: refused"
    )
    radius: float = Field(default=0.5, gt=0.0, description="m, AP's match radius")
    tolerance: float = Field(
        default=0.02, ge=0.0, le=1.0, description="take over if the AP difference >= -this"
    )
    margin: float = Field(
        default=0.05, ge=0.0, le=1.0, description="...and its interval's low end >= -this"
    )
    confidence: float = Field(default=0.9, gt=0.0, lt=1.0, description="of the interval")
    resamples: int = Field(default=200, ge=10, description="bootstrap resamples of the scans")
    seed: int = Field(default=0, ge=0, description="of the bootstrap")
    watch_scans: int = Field(
        default=300, ge=0, description="scans a new version is watched for; 0: no watch"
    )
    collapse_score: float = Field(
        default=0.5, gt=0.0, lt=1.0, description="the rate counts detections above this"
    )
    collapse_rate_ratio: float = Field(
        default=0.2, ge=0.0, le=1.0, description="collapse: rate below this x the last good's"
    )
    collapse_top_score_ratio: float = Field(
        default=0.3, ge=0.0, le=1.0, description="collapse: mean top score below this x"
    )

    @model_validator(mode="after")
    def _enough_scans(self) -> Self:
        if self.max_scans < self.min_scans:
            raise ValueError(f"max_scans {self.max_scans} < min_scans {self.min_scans}")
        return self


class TrackingConfig(BaseModel):
    """People tracks on every detected scan, after its detections are out: on Zenoh
    (``rt/robots/{robot}/tracks``), on ROS 2 (``ros2.outputs``) and in the run log."""

    model_config = _FROZEN

    enabled: bool = True
    tracker: TrackerParams = TrackerParams()
    static: StaticParams = StaticParams()
    suppress_static: bool = Field(
        default=False,
        description="leave tracks flagged static (still, in a camera's view, never boxed) "
        "out of the ROS 2 people and markers and the log; the Zenoh message flags them",
    )


class EdgeConfig(BaseModel):
    """The edge agent: one robot following one model channel."""

    model_config = _FROZEN

    robot: RobotName = "robot0"
    channel: ChannelName = "default"
    source: SourceConfig = SourceConfig()
    ros2: Ros2Config = Ros2Config()
    keyframe_hz: float = Field(default=2.0, gt=0.0, le=100.0, description="in sensor time")
    keyframe_history: int | None = Field(
        default=None,
        ge=0,
        le=MAX_HISTORY_SCANS,
        description="scans before each keyframe's that travel with it, so that a multi-scan "
        "model (DR-SPAAM, DROW3 with T > 1) trains on the LiDAR's own rate; None: what the "
        "running model takes (its num_scans - 1); set it where the channel trains a "
        "multi-scan teacher for a one-scan edge model",
    )
    zenoh: ZenohSettings = ZenohSettings()
    cache_dir: Path = Path("var/edge/models")
    keep_versions: int = Field(default=3, ge=1)
    trusted_keys: tuple[Path, ...] = Field(
        default=(), description="public keys (PEM) whose signatures the edge accepts"
    )
    signing_key: Path | None = Field(
        default=None,
        description="this robot's Ed25519 private key (edge-agent --generate-key): it signs "
        "keyframes and events; its .pub goes to the trainer's robot_keys. None: sent "
        "unsigned, for a trainer that trusts the transport (unsigned_robots)",
    )
    initial_model: Path | None = Field(
        default=None, description="weights directory to start from when nothing is cached"
    )
    precision: Precision = "auto"
    int8_calibration_scans: int = Field(
        default=32,
        ge=1,
        le=1024,
        description="precision onnx-int8: a channel version without an int8 file is quantised "
        "here, calibrated on this many of the LiDAR's latest scans",
    )
    device: str = "cpu"
    detector_duty: float = Field(
        default=1.0,
        gt=0.0,
        le=1.0,
        description="the running version's busy share of the detector loop's wall time: "
        "after each scan it rests so that the robot's other work keeps the rest of a core "
        "(1: never rests); a version in shadow has probation.cpu_share on top",
    )
    log: LogConfig = LogConfig()
    outbox_size: int = Field(
        default=256, ge=1, description="keyframes kept until acknowledged, in memory and on disk"
    )
    outbox_dir: Path | None = Field(
        default=None,
        description="where keyframes wait for their ack across restarts; None: "
        "CACHE_DIR/outbox (like the cache, this robot's own)",
    )
    ack_timeout_s: float = Field(
        default=5.0, gt=0.0, description="a keyframe not acknowledged is resent after this"
    )
    resend_max_s: float = Field(
        default=60.0,
        gt=0.0,
        description="each resend of a keyframe waits twice as long as the last, up to this; "
        "a trainer that appears gets every waiting keyframe at once",
    )
    fetch: FetchConfig = FetchConfig()
    probation: ProbationConfig = ProbationConfig()
    tracking: TrackingConfig = TrackingConfig()
    stats_interval_s: float = Field(default=30.0, gt=0.0)
    metrics: MetricsConfig = Field(
        default=MetricsConfig(),
        description="Prometheus /metrics and /healthz over HTTP (common.metrics_server); "
        "off by default: deploy/edge.yaml puts it on 127.0.0.1:9464",
    )

    @property
    def outbox_path(self) -> Path:
        """Where the outbox lives: beside the model cache unless ``outbox_dir`` says."""
        return self.outbox_dir if self.outbox_dir is not None else self.cache_dir / "outbox"

    def ros2_outputs_on(self) -> bool:
        """Whether the edge publishes its detections to the ROS 2 graph."""
        enabled = self.ros2.outputs.enabled
        return enabled == "on" or (enabled == "auto" and self.source.kind == "ros2")
