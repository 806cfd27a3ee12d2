"""The edge agent's Prometheus metrics, its health and its ``ServiceStatus``.

The metrics are read from the agent's own counters (``EdgeStats``) when they are scraped
(``EdgeCollector``), so that the hot loops count as they always did and a scrape costs
them nothing; only the detector's timings are observed as they happen, into histograms
(``DetectorTimings``: two locks and bucket increments per scan, a few microseconds). Each
agent has its own ``CollectorRegistry`` (``common.metrics_server.own_registry``): several
agents in one process (tests, ``bench.fleet_load``) never mix their counts.

Metric names (every one prefixed ``rangeteach_edge_``): see ``SIMPLE_COUNTERS`` and
``EdgeCollector.collect``; README "Metrics, health and fleet status" lists them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from prometheus_client import Histogram
from prometheus_client.metrics_core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    Metric,
)

from common.metrics_server import identity_metrics, labelled_counter, thread_problems
from common.wire.messages import MAX_STATUS_PROBLEMS, REFUSAL_KINDS, ServiceStatus

if TYPE_CHECKING:
    from edge.agent import EdgeStats

PREFIX = "rangeteach_edge"
# From a student's tenth of a millisecond on a fast core to DROW3 on a slow one (~0.3 s).
DETECTOR_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0)

# EdgeStats field -> (metric name without the prefix and _total, help): plain counters.
SIMPLE_COUNTERS: tuple[tuple[str, str, str], ...] = (
    ("frames_read", "frames_read", "frames the source gave (every scan, detected or not)"),
    ("scans_taken", "scans_taken", "scans the detector loop took from the newest-scan slot"),
    ("scans_detected", "scans_detected", "scans detected by the running version"),
    (
        "scans_dropped",
        "scans_dropped",
        "scans overwritten in the newest-scan slot before the detector took them",
    ),
    ("scans_without_model", "scans_without_model", "scans taken while no version ran"),
    ("scan_errors", "scan_errors", "scans refused as malformed (bad_scan)"),
    ("detector_errors", "detector_errors", "scans on which the running version raised"),
    ("scans_tracked", "scans_tracked", "detected scans the tracker stepped on"),
    ("shadow_scans", "shadow_scans", "scans detected by a version on probation in shadow"),
    (
        "shadow_over_budget",
        "shadow_over_budget",
        "shadow runs skipped: the version on probation had used its CPU share",
    ),
    ("keyframes", "keyframes", "keyframes picked and put in the outbox"),
    ("keyframes_sent", "keyframes_sent", "keyframe puts to the trainer, resends included"),
    ("keyframes_resent", "keyframes_resent", "keyframe puts that were resends"),
    ("keyframes_acked", "keyframes_acked", "keyframes a trusted trainer acknowledged"),
    (
        "keyframes_evicted",
        "keyframes_evicted",
        "keyframes never acknowledged that a full outbox dropped (oldest first)",
    ),
    ("swaps", "model_swaps", "versions swapped in between two scans (fallbacks included)"),
    ("rested_s", "rested_seconds", "the detector loop's rests under detector_duty"),
)


class DetectorTimings:
    """Histograms of the detector call and of a scan's latency, observed on the detect thread.

    Unregistered ``prometheus_client`` histograms (``registry=None``): the agent owns them,
    and ``EdgeCollector`` yields them with the rest.
    """

    def __init__(self) -> None:
        self._detector = Histogram(
            f"{PREFIX}_detector_seconds",
            "the detector call per scan: cutouts, network and NMS",
            buckets=DETECTOR_BUCKETS_S,
            registry=None,
        )
        self._latency = Histogram(
            f"{PREFIX}_detection_latency_seconds",
            "from a scan's arrival from the source to its detections, ready to publish",
            buckets=DETECTOR_BUCKETS_S,
            registry=None,
        )

    def observe(self, detector_s: float, latency_s: float) -> None:
        self._detector.observe(detector_s)
        self._latency.observe(latency_s)

    def collect(self) -> Iterator[Metric]:
        yield from self._detector.collect()
        yield from self._latency.collect()


class EdgeCollector:
    """Every metric of one agent, read from ``stats()`` at scrape time."""

    def __init__(
        self,
        stats: Callable[[], EdgeStats],
        timings: DetectorTimings,
        info: dict[str, str],
        started_s: float,
    ) -> None:
        self._stats = stats
        self._timings = timings
        self._info = info
        self._started_s = started_s

    def collect(self) -> Iterator[Metric]:
        stats = self._stats()
        yield from identity_metrics(
            PREFIX, "this robot's agent: robot, channel, boot", self._info, self._started_s
        )
        for field, name, help_text in SIMPLE_COUNTERS:
            yield CounterMetricFamily(f"{PREFIX}_{name}", help_text, float(getattr(stats, field)))
        yield GaugeMetricFamily(
            f"{PREFIX}_outbox_depth",
            "keyframes waiting for their acknowledgement (memory and disk)",
            stats.outbox_pending,
        )
        yield from _versions(stats)
        yield from _model_events(stats.model_events)
        yield labelled_counter(
            f"{PREFIX}_drops", "inputs and outputs dropped, by reason", "reason", stats.drops
        )
        yield labelled_counter(
            f"{PREFIX}_worker_deaths",
            "worker threads that raised, by thread",
            "thread",
            stats.worker_deaths,
        )
        yield from self._timings.collect()


def _versions(stats: EdgeStats) -> Iterator[Metric]:
    """The running version (absent while none runs), the one in shadow and the watched."""
    for name, version, help_text in (
        ("model_version", stats.model_version, "the version running"),
        ("probation_version", stats.probation_version, "the version on probation in shadow"),
        ("watched_version", stats.watched_version, "the version that took over, watched"),
    ):
        gauge = GaugeMetricFamily(f"{PREFIX}_{name}", help_text)
        if version is not None:
            gauge.add_metric([], version)
        yield gauge
    if stats.last_activation_ms is not None:
        yield GaugeMetricFamily(
            f"{PREFIX}_last_activation_seconds",
            "from the last version's hand-over to its first detections",
            stats.last_activation_ms / 1e3,
        )


def _model_events(events: dict[str, int]) -> Iterator[Metric]:
    """Every model event by kind, and the refusals alone (each kind, 0 until one comes:
    a rate of a series that does not exist yet is no alert)."""
    yield labelled_counter(
        f"{PREFIX}_model_events", "model events sent (ModelEvent), by kind", "kind", events
    )
    yield labelled_counter(
        f"{PREFIX}_model_refusals",
        "versions this robot would not run or gave up: refused, fallback, "
        "probation_refused, rolled_back_collapse",
        "kind",
        {kind: events.get(kind, 0) for kind in sorted(REFUSAL_KINDS)},
    )


# ---------------------------------------------------------------- health and status


def edge_problems(
    *,
    deaths: dict[str, str],
    stopping: bool,
    source_done: bool,
    detect_idle_s: float,
    stuck_after_s: float,
) -> list[str]:
    """What makes the agent unhealthy now (none: healthy). ``deaths``: thread -> error;
    ``detect_idle_s``: since the detector loop last turned (once per scan, and after each
    wait of at most 0.1 s for one: a loop stuck in a detector call stops turning)."""
    problems = thread_problems(deaths, stopping)
    if stopping:
        return problems  # the stop ends the detector loop and the source: not a fault
    if source_done:
        problems.append("the source is exhausted: nothing more to detect")
    elif detect_idle_s > stuck_after_s:
        problems.append(f"the detector loop has not turned for {detect_idle_s:.0f} s")
    return problems


def edge_status(
    stats: EdgeStats,
    *,
    robot: str,
    channel: str,
    uptime_s: float,
    problems: list[str],
    stamp_ns: int,
) -> ServiceStatus:
    """What ``rangeteach status`` shows of this robot."""
    counters: dict[str, float] = {
        "frames_read": stats.frames_read,
        "scans_detected": stats.scans_detected,
        "scans_dropped": stats.scans_dropped,
        "keyframes": stats.keyframes,
        "keyframes_acked": stats.keyframes_acked,
        "outbox_pending": stats.outbox_pending,
        "swaps": stats.swaps,
        "refusals": sum(stats.model_events.get(k, 0) for k in REFUSAL_KINDS),
        "drops": sum(stats.drops.values()),
    }
    if stats.detector_ms_p50 is not None:
        counters["detector_ms_p50"] = stats.detector_ms_p50
    return ServiceStatus(
        role="edge",
        name=robot,
        stamp_ns=stamp_ns,
        uptime_s=max(0.0, uptime_s),
        healthy=not problems,
        problems=tuple(problems[:MAX_STATUS_PROBLEMS]),
        versions={channel: stats.model_version},
        counters=counters,
    )
