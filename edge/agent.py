"""The edge agent: sensor source -> detector on the newest scan -> bus, uplink and log.

Threads, and why each exists:

- ``source``: reads frames as the sensors produce them and does the cheap per-frame work
  that must see every frame: the newest-scan slot for the detector, the scan and boxes
  streams (``DROP``: only the newest matters), the run log's queue, and keyframe
  decimation into the outbox. Nothing here waits on the network or the disk.
- ``detect``: takes the newest scan (older ones are counted as dropped, never queued),
  installs a model handed over by the follower between two scans, runs the detector,
  publishes and logs the detections. A bad scan, a failing model or a garbage message is
  counted and logged; nothing stops this loop. Then, only after the detections are out,
  the tracker takes them (``edge.tracking``: well under a millisecond for a crowd; it
  sees the time since the last detected scan, so the newest-scan slot's drops only
  lengthen one prediction) and the tracks are published and logged; then a version on
  probation runs in shadow on the same scan when it is due and within its
  share of this thread's time (``edge.probation``): the shadow never delays the running
  version's detections of a scan; what it costs the loop, the newest-scan slot turns into
  a lower detection rate, never into latency. The watch of a version that just took over
  runs here too.
- ``uplink``: keeps the outbox on disk (``edge.uplink.OutboxStore``: what earlier boots
  left is sent after a restart), sends keyframes (``BLOCK``, ``DATA_LOW``) and resends
  those the trainer has not acknowledged; applies acknowledgements, of earlier boots too.
- the follower's worker (``edge.follower``): announcements, fetch, verification, loading.
- the recorder (``edge.recorder``): the MCAP run log, whose fsyncs nobody else waits for.
- the metrics endpoint (``common.metrics_server``, when ``metrics.listen`` is set): serves
  ``/metrics`` (``edge.metrics``, read from the counters at scrape time) and ``/healthz``.

``rangeteach status`` queries ``rt/status/robots/{robot}``; the uplink thread answers
between two turns with a ``ServiceStatus`` (the callback only enqueues the query).

Zenoh callbacks only enqueue raw payloads; workers decode them. The source, detect, uplink,
follower and recorder threads are ``common.shutdown.Workers``: one that raises stops the agent
(``died``), and ``edge-agent`` exits with ``EXIT_WORKER_DIED`` so that it is restarted.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Literal, Self

import numpy as np
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from common.data.frame import MAX_HISTORY_SCANS, Frame, Scan, history_before
from common.data.runlog import RunLog
from common.data.sensors import LidarSpec, Rig
from common.metrics_server import MetricsServer, own_registry
from common.perception.detector import Detector, ScanDetections, ScanError, check_scan
from common.perception.pseudo_labels import ConvergenceError, pseudo_truth
from common.perception.tracking.tracker import TrackingError
from common.perception.weights import ScanGeometry
from common.shutdown import WorkerDeath, Workers
from common.wire import bus, keys
from common.wire.control import AuthError, open_signed, sign_message
from common.wire.inbox import BoundedQueue, DropCounter, LatestSlot
from common.wire.messages import (
    BoxesMsg,
    DetectionsMsg,
    FrameAck,
    Keyframe,
    MessageError,
    ModelEvent,
    ScanMsg,
    ServiceStatus,
    SignedMessage,
    TracksMsg,
)
from common.wire.rmw_zenoh import RosNode
from common.wire.signing import load_private_key, load_public_key, trust_map
from edge.cache import ModelCache
from edge.config import EdgeConfig
from edge.follower import Handover, ModelFollower, RunningModel
from edge.metrics import (
    DetectorTimings,
    EdgeCollector,
    edge_problems,
    edge_status,
)
from edge.probation import (
    DetectionStats,
    ShadowEvidence,
    StatsWindow,
    collapse_problem,
    decide,
    in_views,
    shadow_due,
    stats_figures,
    within_budget,
)
from edge.recorder import Recorder
from edge.ros_outputs import RosOutputs
from edge.sources.base import Source, SourceFrame
from edge.tracking import EdgeTracks, reported
from edge.uplink import KeyframeDecimator, Outbox, OutboxStore

_log = logging.getLogger("rangeteach.edge")

READ_TIMEOUT_S = 0.1  # how often idle threads look at the stop flag
ACK_INBOX_SIZE = 256
STATUS_INBOX_SIZE = 16  # status queries waiting for the uplink thread; more go unanswered
TIMING_WINDOW = 1000  # scans over which loop timings are summarised


@dataclass(frozen=True)
class _TakenScan:
    item: SourceFrame
    arrived: float  # perf_counter s when the source gave it


@dataclass(frozen=True)
class _Trial:
    """A model swapped in whose first scan has not run yet."""

    model: RunningModel
    previous: RunningModel | None
    baseline: DetectionStats | None  # the previous version's, when the new one is watched


@dataclass
class _Probation:
    """A version in shadow beside the running one (``edge.probation``)."""

    model: RunningModel
    detector: Detector  # its own: a multi-scan model's memory sees only the shadow scans
    beside: RunningModel | None  # the running version its evidence compares it with
    evidence: ShadowEvidence = field(default_factory=ShadowEvidence)
    scans_with_boxes: int = 0
    shadow_s: float = 0.0  # in the shadow: detecting, labelling, deciding
    busy_s: float = 0.0  # of the detector thread since the probation began, shadow included
    over_budget: int = 0


@dataclass(frozen=True)
class _Watch:
    """A version that just took over, watched against the one it replaced."""

    model: RunningModel
    previous: RunningModel  # the last known good: where a collapse goes back to
    baseline: DetectionStats


@dataclass(frozen=True)
class EdgeStats:
    """Counters of a running agent (a snapshot)."""

    frames_read: int
    scans_taken: int  # by the detector loop: each detected, an error, or without a model
    scans_detected: int
    scans_dropped: int  # overwritten in the newest-scan slot before the detector took them
    scans_without_model: int
    scan_errors: int
    detector_errors: int
    keyframes: int
    keyframes_sent: int
    keyframes_resent: int
    keyframes_acked: int
    keyframes_evicted: int
    outbox_pending: int
    model_version: int | None
    model_sha256: str | None
    swaps: int
    last_activation_ms: float | None  # hand-off to the first detections with the new model
    probation_version: int | None  # in shadow now
    watched_version: int | None  # took over and is watched now
    shadow_scans: int  # detected by versions in shadow
    shadow_over_budget: int  # due, but skipped: the shadow had used its share of the time
    loop_overhead_ms_p50: float | None  # per scan, everything but the detector call
    loop_overhead_ms_p99: float | None
    detector_ms_p50: float | None  # cutouts + network + NMS
    scans_tracked: int
    tracking_ms_p50: float | None  # tracker + static flag + message, per tracked scan
    rested_s: float  # the detector loop's rests (``detector_duty``)
    drops: dict[str, int] = field(default_factory=dict)  # garbage and other drops by reason
    worker_deaths: dict[str, int] = field(default_factory=dict)  # threads that raised, by name
    model_events: dict[str, int] = field(default_factory=dict)  # ModelEvents sent, by kind


def load_trusted_keys(paths: Sequence[Path]) -> list[Ed25519PublicKey]:
    """The public keys whose signatures this edge accepts (SigningKeyError on a bad file)."""
    return [load_public_key(p) for p in paths]


class EdgeAgent:
    """One robot's agent; ``start`` it, then ``close`` it (or use it as a context manager).

    The caller owns the Zenoh session and the source: the agent closes neither.
    """

    def __init__(
        self,
        config: EdgeConfig,
        session: zenoh.Session,
        source: Source,
        ros_node: RosNode | None = None,
    ) -> None:
        self.config = config
        self.boot = secrets.token_hex(8)
        self._session = session
        self._source = source
        self._rig: Rig = source.rig
        self._stop = threading.Event()
        self._source_done = threading.Event()
        self._finished = threading.Event()
        self._drops = DropCounter(f"edge {config.robot}")
        self._workers = Workers(_log, self._on_worker_death)
        self._latest: LatestSlot[_TakenScan] = LatestSlot()
        # The LiDAR's latest scans: what an int8 version is calibrated on here.
        self._recent_scans: deque[Scan] = deque(maxlen=config.int8_calibration_scans)
        self._recent_scans_lock = threading.Lock()
        # The scans a keyframe's history is taken from (the source thread's alone).
        self._earlier_scans: deque[Scan] = deque(maxlen=MAX_HISTORY_SCANS)
        self._handoff: LatestSlot[Handover] = LatestSlot()
        self._acks: BoundedQueue[bytes] = BoundedQueue(ACK_INBOX_SIZE)
        self._status_queries: BoundedQueue[zenoh.Query] = BoundedQueue(STATUS_INBOX_SIZE)
        self._outbox = self._open_outbox()
        self._decimator = KeyframeDecimator(config.keyframe_hz)
        self._recorder: Recorder | None = None
        self._ros_node = ros_node if config.ros2_outputs_on() else None
        self._ros_outputs: RosOutputs | None = None
        self._tracks = (
            EdgeTracks(config.robot, config.tracking) if config.tracking.enabled else None
        )
        self._cache = ModelCache(config.cache_dir, keep=config.keep_versions)
        self._signing_key = (
            None if config.signing_key is None else load_private_key(config.signing_key)
        )
        trusted = load_trusted_keys(config.trusted_keys)
        if not trusted:
            _log.warning("no trusted keys configured: every version the channel offers is refused")
        self._follower = ModelFollower(
            session,
            config,
            self._cache,
            trusted,
            lidar=self._lidar,
            handoff=self._handoff.put,
            emit=self._emit,
            drops=self._drops,
            workers=self._workers,
            calibration_scans=self._calibration_scans,
        )
        self._running: RunningModel | None = None
        self._detector: Detector | None = None
        self._trial: _Trial | None = None
        self._probation: _Probation | None = None
        self._watch: _Watch | None = None
        self._recent = self._stats_window()  # of the running version since it took over
        self._geometry: tuple[LidarSpec, ScanGeometry] | None = None
        self._last_sensor_ns = 0
        self._last_boxes: dict[str, int] = {}
        self._keyframe_seq = 0
        self._declared: list[
            zenoh.Subscriber[None] | zenoh.Queryable[None] | zenoh.LivelinessToken
        ] = []
        self._metrics: MetricsServer | None = None
        self._timings = DetectorTimings()
        self._started = time.monotonic()
        self._started_s = time.time()
        self._detect_turn = time.monotonic()  # when the detector loop last turned
        # Written by the follower's and the detect thread (``_emit``).
        self._events_lock = threading.Lock()
        self._model_events: Counter[str] = Counter()
        self._threads = [
            self._workers.thread(self._read_source, "edge-source"),
            self._workers.thread(self._detect_loop, "edge-detect"),
            self._workers.thread(self._uplink_loop, "edge-uplink"),
        ]
        # Counters, each written by one thread only.
        self._frames_read = 0
        self._scans_taken = 0
        self._rested_s = 0.0
        self._shadow_total_s = 0.0  # every version in shadow, for the duty cycle's rest
        self._scans_detected = 0
        self._scans_tracked = 0
        self._scans_without_model = 0
        self._scan_errors = 0
        self._detector_errors = 0
        self._keyframes = 0
        self._keyframes_sent = 0
        self._keyframes_resent = 0
        self._swaps = 0
        self._shadow_scans = 0
        self._shadow_over_budget = 0
        self._last_activation_ms: float | None = None
        self._overhead_ms: deque[float] = deque(maxlen=TIMING_WINDOW)
        self._detector_ms: deque[float] = deque(maxlen=TIMING_WINDOW)
        self._tracking_ms: deque[float] = deque(maxlen=TIMING_WINDOW)

    # ------------------------------------------------------------ lifecycle

    def __enter__(self) -> Self:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def start(self) -> None:
        """Start from the cached or initial model, then follow the channel."""
        config = self.config
        _log.info("edge %s (boot %s) on channel %r", config.robot, self.boot, config.channel)
        self._started, self._started_s = time.monotonic(), time.time()
        self._metrics = self._open_metrics()  # first: a port taken is a start that failed
        self._recorder = self._open_recorder()
        if self._ros_node is not None:
            self._ros_outputs = RosOutputs(
                self._ros_node, config.ros2.outputs, tracks=self._tracks is not None
            )
        self._install(self._follower.startup_model())
        model = self._running
        if model is None:
            self._follower.event("started", None, None, "no model yet: waiting for the channel")
        else:
            self._follower.event("started", model.version, model.sha256, model.describe())
        self._declared = [
            self._session.liveliness().declare_token(keys.alive_robot(config.robot)),
            self._session.declare_subscriber(
                keys.robot_acks(config.robot),
                lambda sample: self._acks.put(sample.payload.to_bytes()),
            ),
            self._session.declare_queryable(keys.status_robot(config.robot), self._on_status_query),
            # A trainer that appears (restarted, or the link back) gets the outbox at once,
            # not after the backoff the keyframes reached while it was away.
            self._session.liveliness().declare_subscriber(
                keys.ALL_ALIVE_TRAINERS, self._on_trainer_liveliness
            ),
        ]
        self._follower.start(model)
        for thread in self._threads:
            thread.start()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the source is exhausted and its last scan processed, or a worker
        thread died (``died``): True; False on timeout."""
        return self._finished.wait(timeout)

    @property
    def died(self) -> bool:
        """Whether a worker thread raised (logged; ``stats().worker_deaths``)."""
        return self._workers.died.is_set()

    def close(self) -> None:
        """Stop the threads, finish the log; the session and source stay the caller's."""
        self._stop.set()
        for thread in self._threads:
            if thread.is_alive():
                thread.join()
        # What the source added as the uplink stopped.
        for problem in self._outbox.persist(now_or_never=True):
            self._drops.drop("outbox_store_failed", problem)
        self._follower.close()
        for declared in self._declared:
            declared.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10
        self._declared = []
        for query in self._status_queries.drain():
            query.drop()  # type: ignore[no-untyped-call]  # the asker hears at once
        if self._recorder is not None:
            self._recorder.close()
        _log.info("edge %s stopped: %s", self.config.robot, self.stats())
        if self._metrics is not None:
            self._metrics.close()
            self._metrics = None

    def stats(self) -> EdgeStats:
        model, probation, watch = self._running, self._probation, self._watch
        return EdgeStats(
            frames_read=self._frames_read,
            scans_taken=self._scans_taken,
            scans_detected=self._scans_detected,
            scans_dropped=self._latest.overwritten,
            scans_without_model=self._scans_without_model,
            scan_errors=self._scan_errors,
            detector_errors=self._detector_errors,
            keyframes=self._keyframes,
            keyframes_sent=self._keyframes_sent,
            keyframes_resent=self._keyframes_resent,
            keyframes_acked=self._outbox.acked,
            keyframes_evicted=self._outbox.dropped,
            outbox_pending=len(self._outbox),
            model_version=None if model is None else model.version,
            model_sha256=None if model is None else model.sha256,
            swaps=self._swaps,
            last_activation_ms=self._last_activation_ms,
            probation_version=None if probation is None else probation.model.version,
            watched_version=None if watch is None else watch.model.version,
            shadow_scans=self._shadow_scans,
            shadow_over_budget=self._shadow_over_budget,
            loop_overhead_ms_p50=_percentile(self._overhead_ms, 50),
            loop_overhead_ms_p99=_percentile(self._overhead_ms, 99),
            detector_ms_p50=_percentile(self._detector_ms, 50),
            scans_tracked=self._scans_tracked,
            tracking_ms_p50=_percentile(self._tracking_ms, 50),
            rested_s=self._rested_s,
            drops=self._drops.counts()
            | {f"source_{reason}": n for reason, n in self._source.counts().items()},
            worker_deaths=self._workers.counts(),
            model_events=self._model_event_counts(),
        )

    def _model_event_counts(self) -> dict[str, int]:
        with self._events_lock:
            return dict(self._model_events)

    def health(self) -> list[str]:
        """What makes this agent unhealthy now (``/healthz``); none: healthy."""
        return edge_problems(
            deaths={d.thread: repr(d.error) for d in self._workers.deaths},
            stopping=self._stop.is_set(),
            source_done=self._finished.is_set() and not self.died,
            detect_idle_s=time.monotonic() - self._detect_turn,
            stuck_after_s=self.config.metrics.stuck_after_s,
        )

    def status(self) -> ServiceStatus:
        """What ``rangeteach status`` shows of this robot."""
        return edge_status(
            self.stats(),
            robot=self.config.robot,
            channel=self.config.channel,
            uptime_s=time.monotonic() - self._started,
            problems=self.health(),
            stamp_ns=time.time_ns(),
        )

    @property
    def metrics_address(self) -> str | None:
        """HOST:PORT of ``/metrics`` and ``/healthz`` (None: ``metrics.listen`` is off)."""
        return None if self._metrics is None else self._metrics.address

    @property
    def log_segments(self) -> list[Path]:
        """Finished MCAP segments of the run log (all of them once closed)."""
        return [] if self._recorder is None else self._recorder.segments

    def _open_recorder(self) -> Recorder | None:
        log = self.config.log
        if log.directory is None:
            return None
        run_log = RunLog(
            log.directory,
            self.config.robot,
            self._rig,
            max_bytes=log.max_bytes,
            max_seconds=log.max_seconds,
            flush_interval_s=log.flush_interval_s,
        )
        return Recorder(run_log, self._drops, self._workers, self.config.log.retention)

    def _open_metrics(self) -> MetricsServer | None:
        listen = self.config.metrics.listen
        if listen is None:
            return None
        config = self.config
        info = {"robot": config.robot, "channel": config.channel, "boot": self.boot}
        collector = EdgeCollector(self.stats, self._timings, info, self._started_s)
        return MetricsServer(listen, own_registry(collector), self.health)

    def _lidar(self) -> LidarSpec:
        return self._rig.lidar

    def _open_outbox(self) -> Outbox:
        """The outbox, with what earlier boots left in its store (sent first)."""
        config = self.config
        store = OutboxStore(config.outbox_path)
        stored, problems = store.load(config.robot)
        for problem in problems:
            self._drops.drop("outbox_garbage", problem)
        if stored:
            boots = sorted({k.boot for k in stored})
            _log.info(
                "outbox %s: %d keyframes of earlier boots (%s) not acknowledged yet",
                store.directory,
                len(stored),
                ", ".join(boots),
            )
        return Outbox(
            config.outbox_size,
            config.ack_timeout_s,
            resend_max_s=config.resend_max_s,
            store=store,
            stored=stored,
        )

    def _calibration_scans(self) -> list[Scan]:
        with self._recent_scans_lock:
            return list(self._recent_scans)

    def _on_trainer_liveliness(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._outbox.resend_now()

    def _on_status_query(self, query: zenoh.Query) -> None:
        if not self._status_queries.put(query):
            self._drops.drop("status_queries_full", "status asked faster than answered")

    def _answer_status_queries(self) -> None:
        for query in self._status_queries.drain():
            with query:
                try:
                    query.reply(
                        keys.status_robot(self.config.robot),
                        self.status().encode(),
                        encoding=bus.encoding(ServiceStatus.ENCODING),
                    )
                except (MessageError, zenoh.ZError) as err:
                    self._drops.drop("status_reply_failed", str(err))

    def _on_worker_death(self, death: WorkerDeath) -> None:
        """The agent stops with its thread: a robot half running is worse than a restart."""
        self._stop.set()
        self._finished.set()

    # ------------------------------------------------------------ source thread

    def _read_source(self) -> None:
        try:
            while not self._stop.is_set():
                item = self._source.read(timeout=READ_TIMEOUT_S)
                if item is not None:
                    self._ingest(item)
                elif self._source.exhausted:
                    _log.info("source exhausted after %d frames", self._frames_read)
                    break
        finally:
            self._source_done.set()

    def _ingest(self, item: SourceFrame) -> None:
        """Per frame, all of it cheap: hand to the detector, stream, log, pick keyframes."""
        self._latest.put(_TakenScan(item, time.perf_counter()))
        self._frames_read += 1
        frame = item.frame
        if self.config.precision == "onnx-int8":
            with self._recent_scans_lock:
                self._recent_scans.append(frame.scan)
        self._rig = item.rig
        self._last_sensor_ns = frame.scan.stamp_ns
        self._publish_frame(frame)
        if self._recorder is not None:
            self._recorder.frame(item)
        if self._decimator.due(frame.scan.stamp_ns):
            self._queue_keyframe(item)
        self._earlier_scans.append(frame.scan)

    def _publish_frame(self, frame: Frame) -> None:
        robot = self.config.robot
        self._publish(keys.robot_scan(robot), ScanMsg(frame.scan), "scan")
        for boxes in frame.boxes:
            if self._last_boxes.get(boxes.camera) == boxes.stamp_ns:
                continue  # the same camera frame paired with the previous scan too
            self._last_boxes[boxes.camera] = boxes.stamp_ns
            self._publish(keys.robot_boxes(robot, boxes.camera), BoxesMsg(boxes), "boxes")

    def _queue_keyframe(self, item: SourceFrame) -> None:
        if item.uplink_problem is not None:
            self._drops.drop("keyframe_uncalibrated", item.uplink_problem)
            return
        seq = self._keyframe_seq
        history = history_before(item.frame.scan, self._earlier_scans, self._history_scans())
        try:
            frame = replace(item.frame, history=history)
            payload = Keyframe(self.config.robot, self.boot, seq, item.rig, frame).encode()
        except ValueError as err:  # MessageError among them
            self._drops.drop("keyframe_invalid", str(err))
            return
        self._keyframe_seq += 1
        self._keyframes += 1
        evicted = self._outbox.add(self.boot, seq, payload)
        if evicted is not None:
            boot, old = evicted
            self._drops.drop("outbox_full", f"keyframe {boot}/{old} never acknowledged")

    def _history_scans(self) -> int:
        """How many earlier scans a keyframe carries: the config's, else what the running
        model takes beside the newest (a version swap changes it from the next keyframe)."""
        if self.config.keyframe_history is not None:
            return self.config.keyframe_history
        running = self._running  # one read: the detect thread swaps it
        return 0 if running is None else running.manifest.num_scans - 1

    # ------------------------------------------------------------ detect thread

    def _detect_loop(self) -> None:
        try:
            while not self._stop.is_set():
                self._detect_turn = time.monotonic()
                taken = self._latest.take(timeout=READ_TIMEOUT_S)
                if taken is not None:
                    began, shadow_before = time.perf_counter(), self._shadow_total_s
                    self._detect_guarded(taken)
                    shadow_s = self._shadow_total_s - shadow_before
                    self._rest(time.perf_counter() - began - shadow_s)
                elif self._source_done.is_set():
                    break  # the source put its last scan before it said so: all taken
        finally:
            self._finished.set()

    def _rest(self, busy_s: float) -> None:
        """Rest after ``busy_s`` of the running version's work so that it keeps the loop
        busy ``detector_duty`` of the time (a version in shadow has its own share,
        ``probation.cpu_share``); the newest-scan slot turns the rest into a lower
        detection rate."""
        duty = self.config.detector_duty
        if duty < 1.0:
            rest_s = busy_s * (1.0 / duty - 1.0)
            self._rested_s += rest_s
            self._stop.wait(rest_s)

    def _detect_guarded(self, taken: _TakenScan) -> None:
        try:
            self._detect(taken)
        except Exception as err:  # last resort: the scan loop outlives any one scan
            _log.exception("scan at %d ns: unexpected error", taken.item.frame.scan.stamp_ns)
            self._drops.drop("loop_error", repr(err))

    def _detect(self, taken: _TakenScan) -> None:
        started = time.perf_counter()
        self._scans_taken += 1
        self._install_handed_over()
        result = self._run_model(taken, started)
        if result == "rolled_back":
            result = self._run_model(taken, started)  # the restored model takes the scan
        if isinstance(result, ScanDetections):  # out: now what may wait on the next scan
            self._track_step(taken, result)
            self._watch_step()
            self._shadow_step(taken, result, started)

    def _run_model(
        self, taken: _TakenScan, started: float
    ) -> ScanDetections | Literal["done", "rolled_back"]:
        """Detect, publish and log one scan with the running model; its detections once
        they are out ("done" without any, "rolled_back" if the model failed its trial)."""
        detector, model = self._detector, self._running
        if detector is None or model is None:
            self._scans_without_model += 1
            return "done"
        scan = taken.item.frame.scan
        expected = self._expected_geometry(taken.item.rig.lidar)
        called = time.perf_counter()
        try:
            check_scan(scan, expected)
            detections = detector(scan)
            if not (np.isfinite(detections.xy).all() and np.isfinite(detections.scores).all()):
                raise ArithmeticError("non-finite detections")
        except ScanError as err:
            self._scan_errors += 1
            self._drops.drop("bad_scan", str(err))
            return "done"
        except Exception as err:  # a model failing at run time must not stop the loop
            return self._model_failed(model, err)
        returned = time.perf_counter()
        self._confirm_trial(model, returned)
        self._scans_detected += 1
        latency_s, detector_s = returned - taken.arrived, returned - called
        self._output(detections, model, scan.frame_id, latency_s=latency_s)
        self._recent.add(detections.scores)
        done = time.perf_counter()
        self._timings.observe(detector_s, latency_s)
        self._detector_ms.append(1e3 * detector_s)
        self._overhead_ms.append(1e3 * ((called - started) + (done - returned)))
        return detections

    def _output(
        self, detections: ScanDetections, model: RunningModel, frame_id: str, latency_s: float
    ) -> None:
        robot = self.config.robot
        try:
            message = DetectionsMsg(
                robot=robot,
                stamp_ns=detections.stamp_ns,
                model_version=model.version,
                xy=detections.xy,
                scores=detections.scores,
                latency_ms=1e3 * latency_s,
            )
        except MessageError as err:
            self._drops.drop("detections_invalid", str(err))
            return
        self._publish(keys.robot_detections(robot), message, "detections")
        if self._ros_outputs is not None:
            try:
                self._ros_outputs.publish(
                    message.stamp_ns, frame_id, message.xy, message.scores, model.version
                )
            except (zenoh.ZError, ValueError, TypeError) as err:
                self._drops.drop("ros2_output_failed", f"{type(err).__name__}: {err}")
        if self._recorder is not None:
            self._recorder.detections(
                detections.stamp_ns, message.xy, message.scores, model.version
            )

    def _track_step(self, taken: _TakenScan, detections: ScanDetections) -> None:
        """The scan's tracks, after its detections are out: on Zenoh, ROS 2 and the log."""
        tracks, model = self._tracks, self._running
        if tracks is None:
            return
        began = time.perf_counter()
        item = taken.item
        try:
            message = tracks.step(
                item.frame,
                item.rig,
                detections.xy,
                detections.scores,
                None if model is None else model.version,
            )
        except (TrackingError, MessageError) as err:
            self._drops.drop("tracks_invalid", str(err))
            return
        self._scans_tracked += 1
        self._publish(keys.robot_tracks(self.config.robot), message, "tracks")
        suppress = self.config.tracking.suppress_static
        if self._ros_outputs is not None:
            try:
                self._ros_outputs.publish_tracks(message, suppress_static=suppress)
            except (zenoh.ZError, ValueError, TypeError) as err:
                self._drops.drop("ros2_output_failed", f"{type(err).__name__}: {err}")
        if self._recorder is not None:
            shown = reported(message, suppress_static=suppress)  # (T,)
            labels = tuple(
                _track_label(int(i), state, bool(flag))
                for i, state, flag, keep in zip(
                    message.ids, message.states, message.static, shown, strict=True
                )
                if keep
            )
            self._recorder.tracks(
                message.stamp_ns,
                message.ids[shown],
                message.xy[shown],
                message.velocity[shown],
                labels,
            )
        self._tracking_ms.append(1e3 * (time.perf_counter() - began))

    def _expected_geometry(self, lidar: LidarSpec) -> ScanGeometry:
        """What every scan must look like: the rig's LiDAR (a driver glitch is a ScanError)."""
        known = self._geometry
        if known is None or known[0] is not lidar:
            known = self._geometry = (lidar, ScanGeometry.of_lidar(lidar))
        return known[1]

    def _install_handed_over(self) -> None:
        """Take a model the follower loaded, between two scans: into the shadow, or swapped
        in (one reference assignment, no pause). The newest handover ends a probation."""
        handover = self._handoff.take(timeout=0)
        if handover is None:
            return
        model, running = handover.model, self._running
        replaced = None if self._probation is None else self._probation.model
        self._probation = None
        if running is not None and model.key == running.key:
            return  # the channel wants what runs: a probation, if any, is over
        if handover.admission == "probation" and running is not None:
            detector = Detector(model.loaded, device=self.config.device)
            self._probation = _Probation(model, detector, running)
            self._follower.probation_started(model, running, replaced)
            return
        self._watch = None  # a version handed over directly ends the watch of another
        watched = handover.admission == "watched"
        self._trial = _Trial(model, running, self._baseline() if watched else None)
        self._swap_to(model)

    def _swap_to(self, model: RunningModel | None) -> None:
        self._install(model)
        self._recent = self._stats_window()
        self._swaps += 1

    def _stats_window(self) -> StatsWindow:
        probation = self.config.probation
        return StatsWindow(probation.watch_scans, probation.collapse_score)

    def _baseline(self) -> DetectionStats | None:
        """The running version's statistics, if it ran a whole watch's worth of scans."""
        scans = self.config.probation.watch_scans
        if scans == 0 or self._running is None or len(self._recent) < scans:
            return None
        return self._recent.stats()

    def _install(self, model: RunningModel | None) -> None:
        self._running = model
        if model is None:
            self._detector = None
        elif self._detector is None:
            self._detector = Detector(model.loaded, device=self.config.device)
        else:
            self._detector.swap(model.loaded)

    def _confirm_trial(self, model: RunningModel, now: float) -> None:
        trial = self._trial
        if trial is None or trial.model is not model:
            return
        self._trial = None
        activation_s = now - model.ready_at
        self._last_activation_ms = 1e3 * activation_s
        watched = trial.previous is not None and trial.baseline is not None
        if trial.previous is not None and trial.baseline is not None:
            self._watch = _Watch(model, trial.previous, trial.baseline)
        self._follower.activated(model, activation_s, watched=watched)

    def _model_failed(self, model: RunningModel, err: Exception) -> Literal["done", "rolled_back"]:
        """A model that fails its first scan is rolled back; later failures are counted."""
        self._detector_errors += 1
        trial = self._trial
        if trial is None or trial.model is not model:
            self._drops.drop("detector_error", repr(err))
            return "done"
        self._trial = None
        self._install(trial.previous)
        self._recent = self._stats_window()
        self._follower.failed(model, trial.previous, f"failed on its first scan: {err!r}")
        return "rolled_back"

    # ------------------------------------------------------------ probation and watch

    def _shadow_step(self, taken: _TakenScan, active: ScanDetections, started: float) -> None:
        """The version on probation on this scan, if due and within its share of the time;
        scored with the running version's detections against the scan's pseudo-labels."""
        probation, config = self._probation, self.config.probation
        if probation is None:
            return
        probation.busy_s += time.perf_counter() - started
        frame, rig = taken.item.frame, taken.item.rig
        if not frame.boxes:
            return  # no camera boxes, no pseudo-labels: nothing to score against
        probation.scans_with_boxes += 1
        if not shadow_due(probation.scans_with_boxes, config.every_k):
            return
        if not within_budget(probation.shadow_s, probation.busy_s, config.cpu_share):
            probation.over_budget += 1
            self._shadow_over_budget += 1
            return
        began = time.perf_counter()
        try:
            found = probation.detector(frame.scan)
            if not (np.isfinite(found.xy).all() and np.isfinite(found.scores).all()):
                raise ArithmeticError("non-finite detections")
        except Exception as err:  # a version that fails in shadow never runs here
            self._end_probation(probation, False, f"failed in shadow: {err!r}", {})
            return
        try:  # boxes of a camera the rig lacks, labels that would not settle: not scored
            scored = (
                in_views(frame, rig, found.xy, found.scores),
                in_views(frame, rig, active.xy, active.scores),
                pseudo_truth(frame, rig),
            )
        except (ConvergenceError, KeyError, ValueError) as err:
            self._drops.drop("shadow_unlabelled", repr(err))
            return
        if probation.beside is not self._running:
            # The version it is compared with changed (a fallback, a rollback): start over.
            probation.beside, probation.evidence = self._running, ShadowEvidence()
        probation.evidence.add(*scored)
        self._shadow_scans += 1
        decision = decide(probation.evidence, config)
        spent = time.perf_counter() - began
        probation.shadow_s += spent
        self._shadow_total_s += spent
        probation.busy_s += spent
        if decision is not None:
            self._end_probation(probation, decision.passed, decision.reason, decision.figures)

    def _end_probation(
        self, probation: _Probation, passed: bool, reason: str, figures: Mapping[str, float]
    ) -> None:
        """Refuse the version, or let it take over (watched against the one it replaces)."""
        self._probation = None
        figures = {
            **figures,
            "shadow_s": probation.shadow_s,
            "busy_s": probation.busy_s,
            "over_budget": float(probation.over_budget),
        }
        previous, baseline = self._running, self._baseline()
        watched = passed and previous is not None and baseline is not None
        if passed:
            self._watch = None
            self._swap_to(probation.model)
            if previous is not None and baseline is not None:
                self._watch = _Watch(probation.model, previous, baseline)
        self._follower.probation_decided(
            probation.model, passed=passed, reason=reason, figures=figures, watched=watched
        )

    def _watch_step(self) -> None:
        """After a watch's worth of scans: commit the new version, or, collapsed next to
        the version it replaced, go back to that one."""
        watch = self._watch
        if watch is None or watch.model is not self._running:
            return
        if len(self._recent) < self.config.probation.watch_scans:
            return
        self._watch = None
        current = self._recent.stats()
        figures = stats_figures(watch.baseline, current)
        problem = collapse_problem(watch.baseline, current, self.config.probation)
        if problem is None:
            self._follower.watch_ended(
                watch.model, restored=None, reason=current.describe(), figures=figures
            )
            return
        self._swap_to(watch.previous)
        reason = (
            f"collapsed: {problem} ({current.describe()}; {watch.previous.describe()}: "
            f"{watch.baseline.describe()})"
        )
        self._follower.watch_ended(
            watch.model, restored=watch.previous, reason=reason, figures=figures
        )

    # ------------------------------------------------------------ uplink thread

    def _uplink_loop(self) -> None:
        key = keys.robot_frames(self.config.robot)
        while not self._stop.is_set():
            self._answer_status_queries()
            for data in self._acks.drain():
                self._apply_ack(data)
            for problem in self._outbox.persist():  # on disk before it is first sent
                self._drops.drop("outbox_store_failed", problem)
            for outgoing in self._outbox.take_due():
                payload, encoding = self._signed(outgoing.payload, Keyframe.ENCODING)
                try:
                    bus.put(self._session, key, payload, encoding, bulk=True)
                except zenoh.ZError as err:
                    self._drops.drop("publish_failed", f"{key}: {err}")
                    continue
                self._keyframes_sent += 1
                self._keyframes_resent += outgoing.resend
            self._outbox.wait(READ_TIMEOUT_S)

    def _apply_ack(self, data: bytes) -> None:
        """An ack a trusted trainer key signed removes its frames from the outbox; any
        other is dropped (a forged ack would lose frames)."""
        try:
            ack = FrameAck.decode(open_signed(data, trust_map(self._follower.trusted_keys)))
        except AuthError as err:
            self._drops.drop("untrusted_ack", str(err))
            return
        except MessageError as err:
            self._drops.drop("garbage_ack", str(err))
            return
        ours = ack.boot == self.boot or self._outbox.holds_boot(ack.boot)
        if ack.robot != self.config.robot or not ours:
            self._drops.drop("ack_of_other_boot", f"{ack.robot}/{ack.boot}")
            return
        self._outbox.ack(ack.boot, ack.seqs)

    # ------------------------------------------------------------ shared

    def _signed(self, payload: bytes, encoding: str) -> tuple[bytes, str]:
        """``payload`` signed with this robot's key, if it has one (what the trainer counts)."""
        if self._signing_key is None:
            return payload, encoding
        return sign_message(payload, self._signing_key), SignedMessage.ENCODING

    def _publish(
        self,
        key: str,
        message: ScanMsg | BoxesMsg | DetectionsMsg | TracksMsg | ModelEvent,
        what: str,
    ) -> None:
        try:
            payload, encoding = message.encode(), message.ENCODING
            if isinstance(message, ModelEvent):
                payload, encoding = self._signed(payload, encoding)
            bus.put(self._session, key, payload, encoding)
        except MessageError as err:
            self._drops.drop(f"{what}_invalid", str(err))
        except zenoh.ZError as err:
            self._drops.drop("publish_failed", f"{key}: {err}")

    def _emit(self, event: ModelEvent) -> None:
        """A model event on the bus and, at the current sensor time, in the run log."""
        with self._events_lock:
            self._model_events[event.kind] += 1
        self._publish(keys.robot_events(self.config.robot), event, "event")
        if self._recorder is not None:
            payload = {
                "robot": event.robot,
                "wall_stamp_ns": event.stamp_ns,
                "version": event.version,
                "sha256": event.sha256,
                "reason": event.reason,
                "channel": event.channel,
                "figures": dict(event.figures),
            }
            self._recorder.event(self._last_sensor_ns, event.kind, payload)


def _track_label(track_id: int, state: str, static: bool) -> str:
    """What the log shows beside a track: its id, and its state unless confirmed."""
    notes = ([] if state == "confirmed" else [state]) + (["static"] if static else [])
    return " ".join([str(track_id), *notes])


def _percentile(values: deque[float], q: float) -> float | None:
    snapshot = values.copy()  # one C call: safe while the detect thread appends
    return float(np.percentile(np.asarray(snapshot), q)) if snapshot else None
