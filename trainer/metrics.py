"""The trainer service's Prometheus metrics, its health and its ``ServiceStatus``.

Everything is read from the service when it is scraped (``TrainerCollector`` over a
``TrainerReadings`` snapshot): the ingest, round and event loops count as they always did
and a scrape never waits on them. Round durations are a histogram built from the finished
rounds then (a few per hour; ``round_histogram``). Each service has its own
``CollectorRegistry`` (``common.metrics_server.own_registry``), never the process-global one.

Metric names (every one prefixed ``rangeteach_trainer_``): README "Metrics, health and fleet
status".
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

from prometheus_client.metrics_core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    HistogramMetricFamily,
    Metric,
)

from common.metrics_server import identity_metrics, labelled_counter, thread_problems
from common.wire.messages import MAX_STATUS_PROBLEMS, ROUND_OUTCOMES, ServiceStatus

PREFIX = "rangeteach_trainer"
# A round takes from seconds (a few updates on a GPU) to an hour (a CPU, a long schedule).
ROUND_BUCKETS_S = (1.0, 5.0, 15.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1200.0, 1800.0, 3600.0)


@dataclass(frozen=True)
class FinishedRound:
    """What the metrics need of a ``RoundResult``."""

    channel: str
    outcome: str
    seconds: float


@dataclass(frozen=True)
class ChannelVersions:
    """A channel's registry as the metrics show it."""

    active: int | None
    staged: int | None


@dataclass(frozen=True)
class TrainerReadings:
    """A snapshot of the service's counters, taken under its lock."""

    frames_received: int  # keyframe payloads the ingest took from its inbox
    spooled: Mapping[str, int]  # newly spooled this run, by robot
    acked: Mapping[str, int]  # acknowledged (on disk), by robot
    spool_frames: int  # every frame in the spool, earlier runs' too
    duplicates: int
    drops: Mapping[str, int]
    rounds: Sequence[FinishedRound]
    round_errors: Mapping[str, int]  # rounds that raised, by channel
    round_channel: str | None  # training now
    refusals: Mapping[str, int]  # robots' refusals marked in the audit log, by channel
    versions: Mapping[str, ChannelVersions]
    inboxes: Mapping[str, int]  # items waiting, by inbox
    other_lidar: Mapping[str, Mapping[str, int]]  # channel -> robot -> keyframes
    worker_deaths: Mapping[str, int]


def round_histogram(
    rounds: Sequence[FinishedRound], buckets: Sequence[float] = ROUND_BUCKETS_S
) -> Metric:
    """Round durations by channel, as a Prometheus histogram (cumulative buckets)."""
    family = HistogramMetricFamily(
        f"{PREFIX}_round_duration_seconds",
        "finished rounds' wall time (training and validation), by channel",
        labels=["channel"],
    )
    for channel in sorted({r.channel for r in rounds}):
        seconds = [r.seconds for r in rounds if r.channel == channel]
        counts = [0] * (len(buckets) + 1)
        for s in seconds:
            counts[bisect.bisect_left(buckets, s)] += 1
        cumulative, total = [], 0
        for bound, n in zip([*map(str, buckets), "+Inf"], counts, strict=True):
            total += n
            cumulative.append((bound, float(total)))
        family.add_metric([channel], cumulative, sum_value=sum(seconds))
    return family


def round_outcomes(
    rounds: Sequence[FinishedRound], errors: Mapping[str, int], channels: Sequence[str]
) -> Metric:
    """Rounds by channel and outcome (``error``: the round raised); every outcome of every
    channel is there from the start, 0 until one comes."""
    counts = {(c, o): 0 for c in channels for o in (*sorted(ROUND_OUTCOMES), "error")}
    for r in rounds:
        counts[(r.channel, r.outcome)] = counts.get((r.channel, r.outcome), 0) + 1
    for channel, n in errors.items():
        counts[(channel, "error")] = n
    family = CounterMetricFamily(
        f"{PREFIX}_rounds", "finished rounds by channel and outcome", labels=["channel", "outcome"]
    )
    for (channel, outcome), n in sorted(counts.items()):
        family.add_metric([channel, outcome], n)
    return family


class TrainerCollector:
    """Every metric of one trainer service, from ``readings()`` at scrape time."""

    def __init__(
        self,
        readings: Callable[[], TrainerReadings],
        info: dict[str, str],
        started_s: float,
    ) -> None:
        self._readings = readings
        self._info = info
        self._started_s = started_s

    def collect(self) -> Iterator[Metric]:
        r = self._readings()
        yield from identity_metrics(
            PREFIX, "this trainer: its name and channels", self._info, self._started_s
        )
        yield CounterMetricFamily(
            f"{PREFIX}_frames_received",
            "keyframe payloads the ingest took from its inbox (a full inbox's are drops)",
            r.frames_received,
        )
        yield labelled_counter(
            f"{PREFIX}_frames_spooled", "keyframes newly spooled, by robot", "robot", r.spooled
        )
        yield labelled_counter(
            f"{PREFIX}_frames_acked",
            "keyframes acknowledged once on disk, by robot",
            "robot",
            r.acked,
        )
        yield CounterMetricFamily(
            f"{PREFIX}_frames_duplicate", "keyframes already spooled (resends)", r.duplicates
        )
        yield GaugeMetricFamily(
            f"{PREFIX}_spool_frames", "keyframes in the spool, earlier runs' too", r.spool_frames
        )
        yield labelled_counter(f"{PREFIX}_drops", "inputs dropped, by reason", "reason", r.drops)
        channels = sorted(r.versions)
        yield round_outcomes(r.rounds, r.round_errors, channels)
        yield round_histogram(r.rounds)
        running = GaugeMetricFamily(
            f"{PREFIX}_round_running", "1 while a round of the channel runs", labels=["channel"]
        )
        for channel in channels:
            running.add_metric([channel], 1.0 if r.round_channel == channel else 0.0)
        yield running
        yield from _versions(r.versions)
        yield labelled_counter(
            f"{PREFIX}_refusals",
            "robots' refusals marked in the audit log, by channel",
            "channel",
            {c: r.refusals.get(c, 0) for c in channels},
        )
        inboxes = GaugeMetricFamily(
            f"{PREFIX}_inbox_depth", "items waiting in an inbox, by inbox", labels=["inbox"]
        )
        for name, depth in sorted(r.inboxes.items()):
            inboxes.add_metric([name], depth)
        yield inboxes
        other = CounterMetricFamily(
            f"{PREFIX}_other_lidar_frames",
            "spooled keyframes of a LiDAR not the channel's (they do not train it)",
            labels=["channel", "robot"],
        )
        for channel, robots in sorted(r.other_lidar.items()):
            for robot, n in sorted(robots.items()):
                other.add_metric([channel, robot], n)
        yield other
        yield labelled_counter(
            f"{PREFIX}_worker_deaths",
            "worker threads that raised, by thread",
            "thread",
            r.worker_deaths,
        )


def _versions(versions: Mapping[str, ChannelVersions]) -> Iterator[Metric]:
    active = GaugeMetricFamily(
        f"{PREFIX}_active_version", "each channel's active version", labels=["channel"]
    )
    staged = GaugeMetricFamily(
        f"{PREFIX}_staged_version",
        "each channel's staged version (a rollout on canaries), while there is one",
        labels=["channel"],
    )
    for channel, v in sorted(versions.items()):
        if v.active is not None:
            active.add_metric([channel], v.active)
        if v.staged is not None:
            staged.add_metric([channel], v.staged)
    yield active
    yield staged


# ---------------------------------------------------------------- health and status


def trainer_problems(
    *,
    deaths: Mapping[str, str],
    stopping: bool,
    ingest_idle_s: float,
    waiting_frames: int,
    stuck_after_s: float,
) -> list[str]:
    """What makes the service unhealthy now (none: healthy). ``ingest_idle_s``: since the
    ingest loop last turned (at least every ``ack_interval_s`` and once per keyframe), so
    a long wait is a stuck spool (a hung disk), never an idle fleet."""
    problems = thread_problems(deaths, stopping)
    if ingest_idle_s > stuck_after_s:
        problems.append(
            f"the ingest has not turned for {ingest_idle_s:.0f} s "
            f"({waiting_frames} keyframes waiting)"
        )
    return problems


def trainer_status(
    r: TrainerReadings, *, name: str, uptime_s: float, problems: list[str], stamp_ns: int
) -> ServiceStatus:
    """What ``rangeteach status`` shows of this trainer."""
    counters: dict[str, float] = {
        "frames_received": r.frames_received,
        "frames_spooled": sum(r.spooled.values()),
        "frames_acked": sum(r.acked.values()),
        "spool_frames": r.spool_frames,
        "drops": sum(r.drops.values()),
        "rounds": len(r.rounds),
        "rounds_published": sum(x.outcome == "published" for x in r.rounds),
        "refusals": sum(r.refusals.values()),
        "inbox_frames": r.inboxes.get("frames", 0),
    }
    return ServiceStatus(
        role="trainer",
        name=name,
        stamp_ns=stamp_ns,
        uptime_s=max(0.0, uptime_s),
        healthy=not problems,
        problems=tuple(problems[:MAX_STATUS_PROBLEMS]),
        versions={c: v.active for c, v in r.versions.items()},
        counters=counters,
    )
