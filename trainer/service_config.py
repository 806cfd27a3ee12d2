"""``TrainerServiceConfig``: every setting of the trainer service and its default, in one place.

Loaded with ``common.config.load_config``: these defaults < ``deploy/trainer.yaml`` <
``RANGETEACH_TRAINER_*`` environment variables < the command line.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Self

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from common.data.retention import RetentionConfig
from common.metrics_server import MetricsConfig
from common.wire.bus import ZenohSettings
from common.wire.messages import ChannelName, RobotName, TrainerName
from trainer.rollout import RolloutConfig
from trainer.rounds import RoundConfig
from trainer.spool import SpoolConfig

_FROZEN = ConfigDict(frozen=True, extra="forbid")
MiB = 1 << 20
GiB = 1 << 30
DAY = 86400.0


class EventLogConfig(BaseModel):
    """The service's own MCAP event log (frames received, rounds, activations), rotated."""

    model_config = _FROZEN

    max_bytes: int = Field(default=64 * MiB, ge=MiB)
    max_seconds: float = Field(default=3600.0, gt=0.0)
    flush_interval_s: float = Field(default=2.0, gt=0.0)


class TrainerRetention(BaseModel):
    """What stays on the trainer's disk: spool and log files by age and size (oldest go
    first, never one being written), and registry versions by count (never the active,
    a pinned, the staged or the last known good one)."""

    model_config = _FROZEN

    spool: RetentionConfig = RetentionConfig(max_bytes=100 * GiB, max_age_s=90 * DAY)
    logs: RetentionConfig = RetentionConfig(max_bytes=10 * GiB, max_age_s=30 * DAY)
    keep_versions: int = Field(default=50, ge=1, description="per channel, besides those kept")
    interval_s: float = Field(default=600.0, gt=0.0, description="how often it is applied")


class TrainerServiceConfig(BaseModel):
    """The trainer service: one trainer serving one or more model channels (each channel in
    one trainer's config: trainer.ownership refuses a channel another live trainer serves)."""

    model_config = _FROZEN

    name: TrainerName = "trainer"
    channels: tuple[ChannelName, ...] = Field(default=("default",), min_length=1)
    channel_robots: dict[ChannelName, tuple[RobotName, ...]] = Field(
        default_factory=dict,
        description="robots whose keyframes train a channel (those of its LiDAR, "
        "trainer.lidars); a channel not listed takes all",
    )
    data_dir: Path = Path("var/trainer")
    signing_key: Path | None = Field(
        default=None, description="Ed25519 private key (PEM); None: DATA_DIR/keys/trainer.key"
    )
    trusted_keys: tuple[Path, ...] = Field(
        default=(), description="older trainer public keys whose versions may be rolled back to"
    )
    key_rotations: tuple[Path, ...] = Field(
        default=(),
        description="key rotations (`trainer-service --rotate-key`), oldest first: sent with "
        "every announcement, so that edges trusting an old key learn the signing key",
    )
    operator_keys: tuple[Path, ...] = Field(
        default=(),
        description="operators' public keys (PEM) allowed to change the registry (rollback, "
        "pin, unpin, promote, halt); a file's stem names its operator in the audit log; "
        "none: no changes at all",
    )
    robot_keys: dict[RobotName, Path] = Field(
        default_factory=dict,
        description="robot -> its Ed25519 public key (edge-agent --generate-key): its "
        "keyframes and events count only signed by it",
    )
    unsigned_robots: tuple[Annotated[str, Field(pattern=r"^(\*|[A-Za-z0-9_.\-]{1,64})$")], ...] = (
        Field(
            default=(),
            description="robots whose unsigned keyframes and events count, because the "
            "transport vouches for them (the TLS router lets robot.R put only under its own "
            "keys); '*': any robot; a robot in neither list is refused",
        )
    )
    truth_robots: tuple[RobotName, ...] = Field(
        default=(),
        description="simulated robots whose keyframes' ground truth is used; any other "
        "robot's truth is dropped (a real robot has none, a forged one would steer the gate)",
    )
    max_frame_bytes: int = Field(default=4 * MiB, ge=64 * 1024, description="per keyframe")
    max_frames_per_s: float = Field(
        default=30.0, gt=0.0, description="per robot, on average; more are dropped (resent)"
    )
    frame_burst: int = Field(
        default=512, ge=1, description="keyframes a robot may send at once (its outbox)"
    )
    request_max_age_s: float = Field(
        default=60.0, gt=0.0, le=3600.0, description="a signed registry request's lifetime"
    )
    announce_ttl_s: float = Field(
        default=300.0,
        gt=0.0,
        description="an announcement expires this long after it was signed (edges' clocks "
        "must agree with the trainer's within it)",
    )
    init_model: Path | None = Field(
        default=None, description="weights directory that seeds a channel without versions"
    )
    channel_init_model: dict[ChannelName, Path] = Field(
        default_factory=dict, description="a channel's own seed, in place of `init_model`"
    )
    channel_teacher: dict[ChannelName, ChannelName] = Field(
        default_factory=dict,
        description="student channel -> the channel whose active version it distils "
        "(trainer.distillation) in each of its rounds",
    )
    zenoh: ZenohSettings = ZenohSettings()
    rounds: RoundConfig = RoundConfig()
    channel_rounds: dict[ChannelName, dict[str, Any]] = Field(
        default_factory=dict,
        description="a channel's round settings that differ from `rounds` (top-level fields; "
        "a student channel's recipe, say)",
    )
    # channel_rounds resolved once, when the config is validated
    _rounds_of: dict[str, RoundConfig] = PrivateAttr(default_factory=dict)
    rollout: RolloutConfig = Field(
        default=RolloutConfig(),
        description="staged rollout of published versions (trainer.rollout); off by default",
    )
    channel_rollout: dict[ChannelName, RolloutConfig] = Field(
        default_factory=dict, description="a channel's own rollout, in place of `rollout`"
    )
    device: str = Field(default="auto", description="auto: CUDA when present")
    spool: SpoolConfig = SpoolConfig()
    retention: TrainerRetention = TrainerRetention()
    log: EventLogConfig = EventLogConfig()
    announce_interval_s: float = Field(default=2.0, gt=0.0, description="heartbeat")
    owner_query_timeout_s: float = Field(
        default=3.0,
        gt=0.0,
        description="at start, how long to wait for the liveliness tokens of other trainers "
        "that serve this trainer's channels (trainer.ownership): such a channel is not served",
    )
    progress_interval_s: float = Field(
        default=2.0, gt=0.0, description="a training round's RoundProgress at most this often"
    )
    ack_interval_s: float = Field(default=0.2, gt=0.0, description="acks batched this long")
    inbox_frames: int = Field(
        default=2048, ge=1, description="keyframes queued for the spool; more drop (resent)"
    )
    inbox_queries: int = Field(default=256, ge=1, description="queries queued for answers")
    inbox_events: int = Field(
        default=256, ge=1, description="robots' model events queued to be read; more drop"
    )
    stats_interval_s: float = Field(default=30.0, gt=0.0)
    metrics: MetricsConfig = Field(
        default=MetricsConfig(),
        description="Prometheus /metrics and /healthz over HTTP (common.metrics_server); "
        "off by default: deploy/trainer.yaml puts it on 127.0.0.1:9465",
    )
    sim_truth: bool = Field(
        default=False,
        description="join rt/sim/{robot}/truth to keyframes (trainer.sim_truth): the "
        "simulated ROS 2 robot's ground truth, for the demo; never on a real fleet",
    )

    @model_validator(mode="after")
    def _settings_of_served_channels(self) -> Self:
        per_channel: dict[str, Iterable[str]] = {
            "channel_robots": self.channel_robots,
            "channel_rollout": self.channel_rollout,
            "channel_rounds": self.channel_rounds,
            "channel_init_model": self.channel_init_model,
            "channel_teacher": [*self.channel_teacher, *self.channel_teacher.values()],
        }
        for field, named in per_channel.items():
            unknown = set(named) - set(self.channels)
            if unknown:
                raise ValueError(f"{field} names channels not served: {sorted(unknown)}")
        if len(set(self.channels)) != len(self.channels):
            raise ValueError(f"channels repeat: {list(self.channels)}")
        for channel, changed in self.channel_rounds.items():
            try:  # once, here: a round's due check asks for them every second
                self._rounds_of[channel] = RoundConfig.model_validate(
                    {**self.rounds.model_dump(), **changed}
                )
            except ValidationError as error:
                raise ValueError(f"channel_rounds.{channel}: {error}") from error
        for student, teacher in self.channel_teacher.items():
            if teacher == student or teacher in self.channel_teacher:
                raise ValueError(
                    f"channel_teacher: {student}'s teacher {teacher} must be a channel that "
                    "has no teacher itself"
                )
        return self

    def init_model_of(self, channel: str) -> Path | None:
        """The weights that seed ``channel``: its own if ``channel_init_model`` has one."""
        return self.channel_init_model.get(channel, self.init_model)

    def round_order(self) -> list[str]:
        """The channels in the order a due round runs: every teacher before its students, so
        that a student distils the version its teacher's round just published."""
        return sorted(self.channels, key=lambda channel: channel in self.channel_teacher)

    @property
    def key_path(self) -> Path:
        return self.signing_key or self.data_dir / "keys" / "trainer.key"

    @property
    def registry_dir(self) -> Path:
        return self.data_dir / "registry"

    @property
    def spool_dir(self) -> Path:
        return self.data_dir / "spool"

    @property
    def log_dir(self) -> Path:
        return self.data_dir / "logs"

    @property
    def rounds_dir(self) -> Path:
        return self.data_dir / "rounds"

    def rounds_of(self, channel: str) -> RoundConfig:
        """``channel``'s rounds: ``rounds`` with what ``channel_rounds`` sets for it."""
        return self._rounds_of.get(channel, self.rounds)

    def rollout_of(self, channel: str) -> RolloutConfig:
        """``channel``'s staged rollout: its own if ``channel_rollout`` has one."""
        return self.channel_rollout.get(channel, self.rollout)

    def trains_on(self, channel: str, robot: str) -> bool:
        """Whether ``robot``'s keyframes train ``channel`` (if of its LiDAR: trainer.lidars)."""
        robots = self.channel_robots.get(channel)
        return robots is None or robot in robots
