"""``EdgeConfig``: every setting of the edge agent and its default, in one place.

Loaded with ``common.config.load_config``: these defaults < ``deploy/edge.yaml`` <
``RANGETEACH_EDGE_*`` environment variables < the command line.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.config import deep_merge
from common.perception.detector import Precision
from common.sim.scenarios import Preset, PresetName, preset
from common.wire.bus import ZenohSettings
from common.wire.messages import ChannelName, RobotName

_FROZEN = ConfigDict(frozen=True, extra="forbid")
MIB = 1 << 20


class SourceConfig(BaseModel):
    """Where scans come from: the simulator as a live robot, or a replayed recording."""

    model_config = _FROZEN

    kind: Literal["sim", "replay"] = "sim"
    speed: float = Field(default=1.0, gt=0.0, le=1000.0, description="x real time")
    # sim
    preset: PresetName = "jrdb-like"
    preset_overrides: dict[str, Any] = Field(default_factory=dict)
    seed: int = 0
    seconds: float | None = Field(default=None, gt=0.0, description="sim: None runs forever")
    sequence_seconds: float = Field(default=60.0, gt=0.0, description="sim: one place and crowd")
    # replay
    replay: tuple[Path, ...] = ()
    loop: bool = False
    tolerance_s: float = Field(default=0.05, ge=0.0, le=1.0, description="scan-box pairing")

    @model_validator(mode="after")
    def _replay_has_files(self) -> Self:
        if self.kind == "replay" and not self.replay:
            raise ValueError("source kind replay needs files (--replay FILES...)")
        return self

    def resolved_preset(self) -> Preset:
        """The preset with ``preset_overrides`` applied and validated."""
        base = preset(self.preset)
        return Preset.model_validate(deep_merge(base.model_dump(), self.preset_overrides))


class LogConfig(BaseModel):
    """The agent's own MCAP log (scans, boxes, detections, model events), rotated."""

    model_config = _FROZEN

    directory: Path | None = Field(default=Path("var/edge/logs"), description="None: no log")
    max_bytes: int = Field(default=256 * MIB, ge=MIB)
    max_seconds: float = Field(default=600.0, gt=0.0)
    flush_interval_s: float = Field(default=2.0, gt=0.0)


class FetchConfig(BaseModel):
    """Getting weights from the trainer's queryable."""

    model_config = _FROZEN

    timeout_s: float = Field(default=10.0, gt=0.0)
    retries: int = Field(default=3, ge=0, description="tries after the first")
    backoff_s: float = Field(default=0.5, ge=0.0, description="doubles after each failure")


class EdgeConfig(BaseModel):
    """The edge agent: one robot following one model channel."""

    model_config = _FROZEN

    robot: RobotName = "robot0"
    channel: ChannelName = "default"
    source: SourceConfig = SourceConfig()
    keyframe_hz: float = Field(default=2.0, gt=0.0, le=100.0, description="in sensor time")
    zenoh: ZenohSettings = ZenohSettings()
    cache_dir: Path = Path("var/edge/models")
    keep_versions: int = Field(default=3, ge=1)
    trusted_keys: tuple[Path, ...] = Field(
        default=(), description="public keys (PEM) whose signatures the edge accepts"
    )
    initial_model: Path | None = Field(
        default=None, description="weights directory to start from when nothing is cached"
    )
    precision: Precision = "auto"
    device: str = "cpu"
    log: LogConfig = LogConfig()
    outbox_size: int = Field(default=256, ge=1, description="keyframes kept until acknowledged")
    ack_timeout_s: float = Field(default=5.0, gt=0.0, description="resend unacked keyframes")
    fetch: FetchConfig = FetchConfig()
    stats_interval_s: float = Field(default=30.0, gt=0.0)
