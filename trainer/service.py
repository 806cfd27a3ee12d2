"""The trainer service: keyframes in, spooled, acknowledged; rounds; versions served.

Threads, so that no Zenoh callback ever blocks and ingest and queries never wait on
training:

- Zenoh callbacks only enqueue (``common.wire.inbox``): keyframe payloads and queries.
- ingest: decodes keyframes (garbage is counted and dropped), spools them, syncs the spool
  and then acknowledges what the sync made durable (``Spool.durable``: never a frame whose
  write or fsync failed), batching acks over ``ack_interval_s``.
- rounds: one round at a time over all channels (``trainer.rounds``), when one is due;
  its RoundProgress is put on ``rt/models/{channel}/progress``.
- announcer: puts every channel's signed Announce at once on any change and every
  ``announce_interval_s`` (heartbeat; a restarted trainer republishes at start).
- queries: answers announce, weights and registry queries from the inbox. Those queryables
  and a token ``rt/alive/channels/{channel}/{name}`` are declared only for the channels this
  trainer serves: those of its config that no other live trainer serves (``trainer.ownership``:
  refused at start, or yielded to the smaller name when two claimed one at once).
- the metrics endpoint (``common.metrics_server``, when ``metrics.listen`` is set):
  ``/metrics`` (``trainer.metrics``, read at scrape time) and ``/healthz`` (a dead worker,
  an ingest that stopped turning). The queries thread also answers ``rangeteach status``
  on ``rt/status/trainers/{name}`` with a ``ServiceStatus``.
- events: settles other trainers' claims on our channels (their tokens), reads the robots'
  ModelEvents and liveliness, marks each refusal (a version a
  robot refused or rolled back) in its channel's audit log, and promotes or halts a staged
  rollout when its canary robots' health calls for it (``trainer.rollout``). Only the events
  of robots it trusts count (``common.wire.control.RobotTrust``): a forged one could halt a
  rollout or hasten its promotion.

Each is a ``common.shutdown.Workers`` thread: one that raises is logged with its traceback,
counted (``worker_deaths`` in the stats, a ``worker_died`` event) and sets ``died``, and
``trainer-service`` then stops and exits with ``EXIT_WORKER_DIED`` so that it is restarted,
rather than serving on without, say, its ingest.

Stopping (``stop``, SIGINT/SIGTERM in the entry point) ends a running round at its next
step boundary without publishing, spools and acknowledges what was already received,
finishes the MCAP files and closes the session.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from types import TracebackType
from typing import Any, Literal, Self

import orjson
import zenoh
from pydantic import TypeAdapter

from common.data.retention import prune_segments
from common.data.runlog import RunLog
from common.metrics_server import MetricsServer, own_registry
from common.perception.weights import ScanGeometry
from common.shutdown import WorkerDeath, Workers
from common.wire import keys
from common.wire.bus import encoding, open_session, put, session_identity
from common.wire.control import (
    AuthError,
    RequestGuard,
    RobotTrust,
    check_rotation_chain,
    load_operator_keys,
)
from common.wire.inbox import BoundedQueue, DropCounter, RateLimit
from common.wire.messages import (
    MAX_LINK_BYTES,
    AuditEntry,
    FrameAck,
    Keyframe,
    MessageError,
    ModelEvent,
    RegistryError,
    RegistryReply,
    RegistryRequest,
    RigCache,
    RoundProgress,
    ServiceStatus,
    SignedMessage,
    SimTruthMsg,
    WeightsBundle,
)
from common.wire.signing import load_private_key, load_public_key
from trainer.lidars import report_selection, select_lidar
from trainer.metrics import (
    ChannelVersions,
    FinishedRound,
    TrainerCollector,
    TrainerReadings,
    trainer_problems,
    trainer_status,
)
from trainer.ownership import (
    ChannelConflictError,
    ChannelOwnership,
    conflict_problem,
    owners_of,
    refused_at_start,
)
from trainer.registry import ChannelRegistry, ModelRegistry, RegistryOpError
from trainer.rounds import (
    ChannelTrainer,
    InsufficientDataError,
    RoundAbandonedError,
    RoundResult,
    active_teacher,
    round_due,
)
from trainer.service_config import TrainerServiceConfig
from trainer.sim_truth import SimTruthJoin
from trainer.spool import Spool

_log = logging.getLogger(__name__)

QueryKind = Literal["announce", "weights", "registry", "status"]
_AUDIT = TypeAdapter(AuditEntry)
_JOIN_TIMEOUT_S = 30.0


def open_registry(
    config: TrainerServiceConfig,
    *,
    clock: Callable[[], float] = time.monotonic,
    channels: Sequence[str] | None = None,
) -> ModelRegistry:
    """The registry of each of ``channels`` (None: every configured one), each seeded from
    ``init_model`` if it has no version; ValueError (RegistryOpError, SigningKeyError) with
    the fix if it cannot be. ``clock`` times the canary robots' healthy minutes of staged
    rollouts."""
    key_path = config.key_path
    if not key_path.exists():
        raise RegistryOpError(
            f"no signing key at {key_path}: create one with `trainer-service --generate-key "
            f"{key_path.parent}` and give the edges {key_path.with_suffix('.pub')}"
        )
    key = load_private_key(key_path)
    trusted = [load_public_key(p) for p in config.trusted_keys]
    rotations = [_read_rotation(p) for p in config.key_rotations]
    try:
        check_rotation_chain(rotations, trusted, key.public_key())
    except AuthError as err:
        raise RegistryOpError(str(err)) from err
    served = config.channels if channels is None else tuple(channels)
    registries: dict[str, ChannelRegistry] = {}
    for channel in served:
        registry = ChannelRegistry(config.registry_dir, channel, key, trusted=trusted)
        registry.resign_older()
        if registry.state.active is None:
            init_model = config.init_model_of(channel)
            if init_model is None:
                raise RegistryOpError(
                    f"channel {channel} has no version yet: give --init-model WEIGHTS_DIR"
                )
            registry.seed(init_model, by=config.name)
        registries[channel] = registry
    rollouts = {channel: config.rollout_of(channel) for channel in served}
    return ModelRegistry(
        registries,
        config.name,
        rollouts=rollouts,
        clock=clock,
        announce_ttl_s=config.announce_ttl_s,
        key_rotations=rotations,
        key=key,
    )


def _read_rotation(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except OSError as err:
        raise RegistryOpError(f"cannot read key rotation {path}: {err}") from err
    if len(data) > MAX_LINK_BYTES:
        raise RegistryOpError(f"{path} ({len(data)} bytes) is not a key rotation")
    return data


@dataclass
class _ChannelRounds:
    """Round bookkeeping of one channel."""

    trainer: ChannelTrainer
    new_frames: int  # of the channel's LiDAR (any while it has none)
    last_round: float  # time.monotonic()
    postponed: str | None = None  # why the last due round could not run
    # The channel's LiDAR as of its last round (trainer.lidars); None: not chosen yet.
    lidar: ScanGeometry | None = None
    other_lidar: Counter[str] = field(default_factory=Counter)  # robot -> keyframes
    reported: tuple[str, dict[str, int]] | None = None  # the last selection logged


class TrainerService:
    """The trainer service in-process: ``start()`` / ``stop()``, or a context manager.

    ``clock`` (monotonic seconds) times the canary robots' healthy minutes of staged
    rollouts; tests pass one they advance.
    """

    def __init__(
        self, config: TrainerServiceConfig, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.config = config
        self._clock = clock
        self.drops = DropCounter(f"trainer {config.name}", logger=_log)
        self._workers = Workers(_log, self._on_worker_death)
        self._stop = threading.Event()
        self._wake_rounds = threading.Event()
        self._announce_now = threading.Event()
        self._frames_in: BoundedQueue[tuple[str, bytes]] = BoundedQueue(config.inbox_frames)
        self._queries: BoundedQueue[tuple[QueryKind, zenoh.Query]] = BoundedQueue(
            config.inbox_queries
        )
        self._robot_events: BoundedQueue[tuple[str, bytes]] = BoundedQueue(config.inbox_events)
        self._liveliness: BoundedQueue[tuple[str, bool]] = BoundedQueue(config.inbox_events)
        self._owner_tokens: BoundedQueue[str] = BoundedQueue(config.inbox_events)
        self._truths_in: BoundedQueue[tuple[str, bytes]] = BoundedQueue(config.inbox_frames)
        self.sim_truth = SimTruthJoin()
        self._lock = threading.Lock()
        self._results: list[RoundResult] = []
        self._received: Counter[str] = Counter()  # newly spooled, by robot
        self._acked: Counter[str] = Counter()  # by robot
        self._refusals: Counter[str] = Counter()  # marked in the audit log, by channel
        self._round_errors: Counter[str] = Counter()  # rounds that raised, by channel
        self._frames_taken = 0  # by the ingest, from its inbox
        self._ingest_turn = time.monotonic()  # when the ingest loop last turned
        self._started, self._started_s = time.monotonic(), time.time()
        self._metrics: MetricsServer | None = None
        self._round_channel: str | None = None
        self._threads: list[threading.Thread] = []
        self._declared: list[Any] = []
        self._channel_declared: dict[str, list[Any]] = {}  # what serves each channel
        self._ownership = ChannelOwnership(config.name, config.channels, {})
        self._session: zenoh.Session | None = None
        self._registry: ModelRegistry | None = None
        self._guard = RequestGuard(
            load_operator_keys(config.operator_keys), max_age_s=config.request_max_age_s
        )
        self._robots = RobotTrust(
            {robot: load_public_key(path) for robot, path in config.robot_keys.items()},
            config.unsigned_robots,
        )
        self._frame_rate = RateLimit(config.max_frames_per_s, config.frame_burst)
        self._spool: Spool | None = None
        self._events: RunLog | None = None
        self._rounds: dict[str, _ChannelRounds] = {}

    # ------------------------------------------------------------ lifecycle

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    def start(self) -> None:
        """Open the registry, spool, event log and session; declare; start the workers."""
        config = self.config
        self._stop.clear()
        _log.info("trainer-service %s config: %s", config.name, config.model_dump_json())
        self._started, self._started_s = time.monotonic(), time.time()
        self._ingest_turn = time.monotonic()
        if not self._robots.trusts_anyone:
            _log.warning("no robot is trusted (robot_keys, unsigned_robots): no keyframe counts")
        try:
            self._session = open_session(config.zenoh)
            # Before the registry: a channel another trainer serves is neither seeded nor served.
            self._ownership = self._claim_channels(self._session)
            self._registry = open_registry(
                config, clock=self._clock, channels=self._ownership.served()
            )
            self._spool = Spool(config.spool_dir, config.spool)
            self._events = RunLog(
                config.log_dir,
                config.name,
                None,
                max_bytes=config.log.max_bytes,
                max_seconds=config.log.max_seconds,
                flush_interval_s=config.log.flush_interval_s,
            )
            self._rounds = {c: self._channel_rounds(c) for c in self._ownership.served()}
            self._metrics = self._open_metrics()  # a port taken is a start that failed
            self._declare(self._session)
        except BaseException:
            if self._session is not None:
                self._session.close()  # type: ignore[no-untyped-call]  # unannotated in zenoh
                self._session = None
            self._close_metrics()
            self._close_files()
            raise
        identity = session_identity(self._session)
        _log.info("trainer-service %s zenoh identity: %s", config.name, identity)
        self._event("started", {"config": config.model_dump(mode="json"), "zenoh": identity})
        for channel, other in self._ownership.refused().items():
            self._event("channel_refused", {"channel": channel, "owner": other})
        for channel in self._ownership.served():
            self._event("registry", orjson.loads(self.registry.announce(channel).encode()))
        workers: list[tuple[str, Callable[[], None]]] = [
            ("ingest", self._ingest_loop),
            ("rounds", self._round_loop),
            ("announce", self._announce_loop),
            ("queries", self._query_loop),
            ("events", self._robot_event_loop),
        ]
        for name, target in workers:
            thread = self._workers.thread(target, f"trainer-{name}")
            thread.start()
            self._threads.append(thread)

    def stop(self) -> None:
        """Abandon a running round at a step boundary, spool and ack what arrived, close."""
        if self._session is None:
            return
        self._stop.set()
        self._wake_rounds.set()
        self._announce_now.set()
        for channel in list(self._channel_declared):
            self._undeclare_channel(channel)
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared.clear()
        for thread in self._threads:
            thread.join(_JOIN_TIMEOUT_S)
            if thread.is_alive():
                _log.error("%s did not stop within %.0f s", thread.name, _JOIN_TIMEOUT_S)
        self._threads.clear()
        for _, query in self._queries.drain():
            # The caller gets no reply now rather than after its timeout.
            query.drop()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10
        self._event("stopped", self.stats())
        self._session.close()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10
        self._session = None
        self._close_files()
        self._close_metrics()

    def _open_metrics(self) -> MetricsServer | None:
        listen = self.config.metrics.listen
        if listen is None:
            return None
        info = {"trainer": self.config.name, "channels": ",".join(self.config.channels)}
        collector = TrainerCollector(self.readings, info, self._started_s)
        return MetricsServer(listen, own_registry(collector), self.health)

    def _close_metrics(self) -> None:
        if self._metrics is not None:
            self._metrics.close()
            self._metrics = None

    def _close_files(self) -> None:
        if self._spool is not None:
            self._spool.close()
        if self._events is not None:
            self._events.close()

    def _channel_rounds(self, channel: str) -> _ChannelRounds:
        config = self.config
        lidar = self._active_lidar(channel)
        trainer = ChannelTrainer(
            self.registry.channel(channel),
            config.rounds_of(channel),
            workdir=config.rounds_dir,
            trainer=config.name,
            device=config.device,
            events=self._event,
            progress=self._publish_progress,
            progress_interval_s=config.progress_interval_s,
            rollout=config.rollout_of(channel),
            fleet=lambda: self._fleet(channel),
            teacher=partial(active_teacher, self.registry, config.channel_teacher.get(channel)),
        )
        new_frames = self._unused_frames(channel, lidar)
        return _ChannelRounds(trainer, new_frames, time.monotonic(), lidar=lidar)

    def _declare(self, session: zenoh.Session) -> None:
        def enqueue_query(kind: QueryKind) -> Callable[[zenoh.Query], None]:
            return lambda query: self._enqueue_query(kind, query)

        self._declared = [
            session.declare_subscriber(keys.ALL_FRAMES, self._on_frame),
            session.declare_subscriber(keys.ALL_EVENTS, self._on_robot_event),
            session.liveliness().declare_subscriber(
                keys.ALL_ALIVE_ROBOTS, self._on_robot_liveliness, history=True
            ),
            # Other trainers' claims on our channels, those up now included (history).
            session.liveliness().declare_subscriber(
                keys.ALL_CHANNEL_OWNERS, self._on_owner_token, history=True
            ),
            session.declare_queryable(
                keys.status_trainer(self.config.name), enqueue_query("status")
            ),
        ]
        # Only the owner of a channel answers for it: a query reaches nobody else.
        for channel in self._ownership.served():
            self._channel_declared[channel] = [
                session.declare_queryable(keys.model_announce(channel), enqueue_query("announce")),
                session.declare_queryable(
                    keys.model_weights_all(channel), enqueue_query("weights")
                ),
                session.declare_queryable(keys.model_registry(channel), enqueue_query("registry")),
                session.liveliness().declare_token(keys.channel_owner(channel, self.config.name)),
            ]
        # Last: an edge that sees it asks for announcements, which must be answered by then.
        self._declared.append(
            session.liveliness().declare_token(keys.alive_trainer(self.config.name))
        )
        if self.config.sim_truth:
            _log.warning("taking the simulator's ground truth from %s", keys.ALL_SIM_TRUTH)
            self._declared.append(session.declare_subscriber(keys.ALL_SIM_TRUTH, self._on_truth))

    # ------------------------------------------------------------ channel ownership

    def _claim_channels(self, session: zenoh.Session) -> ChannelOwnership:
        """The configured channels no other live trainer serves (``trainer.ownership``);
        ChannelConflictError if there is none."""
        config = self.config
        replies = session.liveliness().get(
            keys.ALL_CHANNEL_OWNERS, timeout=config.owner_query_timeout_s
        )
        tokens = [str(r.ok.key_expr) for r in replies if r.ok is not None]
        owners, garbage = owners_of(tokens)
        for key in garbage:
            self.drops.drop("garbage_liveliness", key)
        refused = refused_at_start(config.channels, config.name, owners)
        for channel, other in refused.items():
            self.drops.drop("channel_owned_elsewhere", conflict_problem(channel, other))
        if len(refused) == len(config.channels):
            problems = "; ".join(conflict_problem(c, o) for c, o in sorted(refused.items()))
            raise ChannelConflictError(f"trainer {config.name} has no channel to serve: {problems}")
        return ChannelOwnership(config.name, config.channels, refused)

    def _owner_claims(self) -> None:
        """Settle each other trainer's token that appeared on a channel served here."""
        owners, garbage = owners_of(self._owner_tokens.drain())
        for key in garbage:
            self.drops.drop("garbage_liveliness", key)
        for channel, others in owners.items():
            for other in sorted(others):
                self._settle_claim(channel, other)

    def _settle_claim(self, channel: str, other: str) -> None:
        claim = self._ownership.claimed(channel, other)
        if claim == "keep":
            self.drops.drop(
                "channel_claimed_elsewhere",
                f"trainer {other} also serves channel {channel}; {self.config.name} keeps "
                "it (the smaller name) and the other stops: fix the configs",
            )
        elif claim == "yield":
            self._yield_channel(channel, other)

    def _yield_channel(self, channel: str, other: str) -> None:
        """Stop serving ``channel``: no queryable, token, announcement or round for it, and
        no count of its new keyframes."""
        self.drops.drop("channel_owned_elsewhere", conflict_problem(channel, other))
        self._undeclare_channel(channel)
        with self._lock:
            self._rounds.pop(channel, None)
        self.registry.release(channel)
        self._event("channel_yielded", {"channel": channel, "owner": other})

    def _undeclare_channel(self, channel: str) -> None:
        for declared in reversed(self._channel_declared.pop(channel, [])):
            declared.undeclare()

    # ------------------------------------------------------------ what tests and the CLI see

    @property
    def registry(self) -> ModelRegistry:
        if self._registry is None:
            raise RuntimeError("the trainer service is not started")
        return self._registry

    @property
    def spool(self) -> Spool:
        if self._spool is None:
            raise RuntimeError("the trainer service is not started")
        return self._spool

    @property
    def results(self) -> list[RoundResult]:
        """Every round this run finished, oldest first."""
        with self._lock:
            return list(self._results)

    @property
    def died(self) -> threading.Event:
        """Set once a worker thread raised: the service should stop (``service_main.run``)."""
        return self._workers.died

    @property
    def served_channels(self) -> tuple[str, ...]:
        """The configured channels this trainer serves now (``trainer.ownership``)."""
        return self._ownership.served()

    @property
    def refused_channels(self) -> dict[str, str]:
        """Configured channels another live trainer serves: channel -> that trainer."""
        return self._ownership.refused()

    @property
    def round_channel(self) -> str | None:
        """The channel a round is training right now, if any."""
        with self._lock:
            return self._round_channel

    def stats(self) -> dict[str, Any]:
        spool = self.spool
        with self._lock:
            received = dict(self._received)
            other_lidar = {c: dict(r.other_lidar) for c, r in self._rounds.items()}
        stats: dict[str, Any] = {
            "received": received,
            "spooled": len(spool),
            "duplicates": spool.duplicates,
            "drops": self.drops.counts(),
            "rounds": len(self.results),
            "worker_deaths": self._workers.counts(),
            # Keyframes that do not train a channel: their LiDAR is not the channel's.
            "other_lidar": other_lidar,
        }
        if self.config.sim_truth:
            join = self.sim_truth
            stats["sim_truth"] = {"attached": join.attached, "missing": join.missing}
        return stats

    def readings(self) -> TrainerReadings:
        """A snapshot of every counter the metrics and ``rangeteach status`` show."""
        registry, spool = self.registry, self.spool
        versions = {}
        for channel in registry.channels:
            state = registry.channel(channel).last_state  # never waits on the registry's disk
            staged = None if state.staged is None else state.staged.version
            versions[channel] = ChannelVersions(state.active, staged)
        with self._lock:
            rounds = [FinishedRound(r.channel, r.outcome, r.seconds) for r in self._results]
            return TrainerReadings(
                frames_received=self._frames_taken,
                spooled=dict(self._received),
                acked=dict(self._acked),
                spool_frames=spool.held,  # never waits on the spool's fsyncs
                duplicates=spool.duplicates,
                drops=self.drops.counts(),
                rounds=rounds,
                round_errors=dict(self._round_errors),
                round_channel=self._round_channel,
                refusals=dict(self._refusals),
                versions=versions,
                inboxes={
                    "frames": len(self._frames_in),
                    "queries": len(self._queries),
                    "events": len(self._robot_events),
                },
                other_lidar={c: dict(r.other_lidar) for c, r in self._rounds.items()},
                worker_deaths=self._workers.counts(),
            )

    def health(self) -> list[str]:
        """What makes this service unhealthy now (``/healthz``); none: healthy."""
        problems = trainer_problems(
            deaths={d.thread: repr(d.error) for d in self._workers.deaths},
            stopping=self._stop.is_set(),
            ingest_idle_s=time.monotonic() - self._ingest_turn,
            waiting_frames=len(self._frames_in),
            stuck_after_s=self.config.metrics.stuck_after_s,
        )
        return problems + self._ownership.problems()

    def status(self) -> ServiceStatus:
        """What ``rangeteach status`` shows of this trainer."""
        return trainer_status(
            self.readings(),
            name=self.config.name,
            uptime_s=time.monotonic() - self._started,
            problems=self.health(),
            stamp_ns=time.time_ns(),
        )

    @property
    def metrics_address(self) -> str | None:
        """HOST:PORT of ``/metrics`` and ``/healthz`` (None: ``metrics.listen`` is off)."""
        return None if self._metrics is None else self._metrics.address

    # ------------------------------------------------------------ callbacks (never block)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        if not self._frames_in.put((str(sample.key_expr), sample.payload.to_bytes())):
            self.drops.drop("inbox_full", "ingest is behind; the edge resends unacked frames")

    def _on_truth(self, sample: zenoh.Sample) -> None:
        if not self._truths_in.put((str(sample.key_expr), sample.payload.to_bytes())):
            self.drops.drop("truth_inbox_full", "the simulator's truth arrives faster than read")

    def _on_robot_event(self, sample: zenoh.Sample) -> None:
        if not self._robot_events.put((str(sample.key_expr), sample.payload.to_bytes())):
            self.drops.drop("events_full", "robots' events arrive faster than they are read")

    def _on_robot_liveliness(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        if not self._liveliness.put((str(sample.key_expr), alive)):
            self.drops.drop("liveliness_full", "robots come and go faster than they are read")

    def _on_owner_token(self, sample: zenoh.Sample) -> None:
        # A token that goes hands nothing over (trainer.ownership): only arrivals matter.
        if sample.kind == zenoh.SampleKind.PUT and not self._owner_tokens.put(str(sample.key_expr)):
            self.drops.drop("liveliness_full", "channel owners come faster than they are read")

    def _enqueue_query(self, kind: QueryKind, query: zenoh.Query) -> None:
        if not self._queries.put((kind, query)):
            self.drops.drop("queries_full")

    # ------------------------------------------------------------ ingest

    def _ingest_loop(self) -> None:
        rigs = RigCache()
        pending: dict[tuple[str, str], list[int]] = {}
        last_flush = time.monotonic()
        last_stats = last_kept = time.monotonic()
        while True:
            self._ingest_turn = time.monotonic()
            stopping = self._stop.is_set()
            wait = max(0.0, self.config.ack_interval_s - (time.monotonic() - last_flush))
            item = self._frames_in.get(timeout=0.0 if stopping else wait)
            if item is not None:
                self._frames_taken += 1
                self._ingest(*item, rigs, pending)
            now = time.monotonic()
            if pending and (item is None or now - last_flush >= self.config.ack_interval_s):
                self._acknowledge(pending)
                pending.clear()
                self._wake_rounds.set()
            if item is None or now - last_flush >= self.config.ack_interval_s:
                last_flush = now
            if now - last_kept >= self.config.retention.interval_s:
                last_kept = now
                self._apply_retention()
            if now - last_stats >= self.config.stats_interval_s:
                last_stats = now
                self._event("stats", self.stats())
                _log.info("trainer-service %s: %s", self.config.name, self.stats())
            if stopping and item is None:
                return

    def _apply_retention(self) -> None:
        """Old spool and log files and old versions go (``TrainerRetention``)."""
        retention = self.config.retention
        self.spool.prune(retention.spool)
        writing = None if self._events is None else self._events.current_path
        prune_segments(self.config.log_dir, writing, retention.logs, "trainer logs")
        for channel in self.registry.channels:
            try:
                self.registry.channel(channel).prune_versions(retention.keep_versions)
            except (OSError, RegistryOpError) as err:
                _log.error("retention of channel %s's versions: %s", channel, err)

    def _take_truths(self) -> None:
        for key, payload in self._truths_in.drain():
            try:
                message = SimTruthMsg.decode(payload)
                if message.robot != keys.robot_of_sim_truth(key):
                    raise MessageError(f"carries the truth of {message.robot}")
            except (ValueError, MessageError) as err:
                self.drops.drop("truth_garbage", f"{key}: {err}")
                continue
            self.sim_truth.add(message)

    def _ingest(
        self, key: str, payload: bytes, rigs: RigCache, pending: dict[tuple[str, str], list[int]]
    ) -> None:
        try:
            robot = keys.robot_of(key)
        except ValueError as err:
            self.drops.drop("garbage", f"{key}: {err}")
            return
        if len(payload) > self.config.max_frame_bytes:
            self.drops.drop("oversized_frame", f"{key}: {len(payload)} bytes")
            return
        if not self._frame_rate.allow(robot):
            self.drops.drop("rate_limited", f"{robot}: more than its share; resent later")
            return
        try:
            keyframe = Keyframe.decode(self._robots.open(robot, payload), rigs=rigs)
        except AuthError as err:
            self.drops.drop("untrusted_frame", f"{key}: {err}")
            return
        except (ValueError, MessageError) as err:
            self.drops.drop("garbage", f"{key}: {err}")
            return
        if keyframe.robot != robot:
            self.drops.drop("wrong_robot", f"{key} carries a keyframe of {keyframe.robot}")
            return
        if keyframe.frame.has_truth and robot not in self.config.truth_robots:
            # A real robot has no truth; a forged one would steer the gate.
            self.drops.drop("truth_ignored", f"{robot} is not in truth_robots")
            keyframe = dataclasses.replace(keyframe, frame=keyframe.frame.without_truth())
        if self.config.sim_truth:
            self._take_truths()
            keyframe = self.sim_truth.attach(keyframe)
        try:
            added = self.spool.add(keyframe)
        except (OSError, ValueError) as err:
            # Not acked (nor are the stream's frames not yet synced): the edge resends them.
            self.drops.drop("spool_failed", f"{key}: {err}")
            return
        pending.setdefault((keyframe.robot, keyframe.boot), []).append(keyframe.seq)
        if added:
            self._count_new(keyframe)

    def _count_new(self, keyframe: Keyframe) -> None:
        """A newly spooled keyframe is new to each channel of its robot whose LiDAR it has
        (or that has none yet); the others count it as of another LiDAR (logging the first
        per robot)."""
        robot, lidar = keyframe.robot, keyframe.rig.lidar
        first_of_other_lidar = []
        with self._lock:
            self._received[robot] += 1
            for channel, rounds in self._rounds.items():
                if not self.config.trains_on(channel, robot):
                    continue
                if rounds.lidar is None or rounds.lidar.fits(lidar):
                    rounds.new_frames += 1
                    continue
                rounds.other_lidar[robot] += 1
                if rounds.other_lidar[robot] == 1:
                    first_of_other_lidar.append((channel, rounds.lidar))
        for channel, mine in first_of_other_lidar:
            _log.warning(
                "%s's LiDAR (%d beams from %.6f rad every %.6f rad) is not channel %s's (%s): "
                "its keyframes do not train it; give it a channel of its own (channel_robots)",
                robot,
                lidar.beams,
                lidar.angle_min,
                lidar.angle_increment,
                channel,
                mine.describe(),
            )

    def _acknowledge(self, pending: Mapping[tuple[str, str], list[int]]) -> None:
        """Sync the spool, then ack what it holds durably: an ack always means the frame is
        on disk. A frame whose write or sync failed is not acked (counted, logged) and is
        written again when the edge resends it; a later good sync never acks it."""
        for (robot, boot), err in self.spool.sync().items():
            _log.error("spool sync of %s/%s failed: %s", robot, boot, err)
        session = self._session
        for (robot, boot), seqs in pending.items():
            durable = tuple(s for s in seqs if self.spool.durable((robot, boot, s)))
            for seq in (s for s in seqs if s not in durable):
                self.drops.drop("spool_failed", f"{robot}/{boot} keyframe {seq} is not on disk")
            if durable and session is not None:
                # Signed, so that an edge drops only acks it can attribute to a trainer.
                ack = FrameAck(robot=robot, boot=boot, seqs=durable).encode()
                signed = self.registry.sign(ack)
                put(session, keys.robot_acks(robot), signed, SignedMessage.ENCODING)
                with self._lock:
                    self._acked[robot] += len(durable)

    # ------------------------------------------------------------ rounds

    def _active_lidar(self, channel: str) -> ScanGeometry | None:
        registry = self.registry.channel(channel)
        return registry.manifest(registry.active()).scan_geometry

    def _unused_frames(self, channel: str, lidar: ScanGeometry | None) -> int:
        """Spooled frames of ``lidar`` (None: any) newer than what the active version was
        trained on."""
        registry = self.registry.channel(channel)
        window = registry.manifest(registry.active()).training.get("data_window")
        last = window.get("last_stamp_ns") if isinstance(window, dict) else None
        return sum(
            1
            for f in self.spool.frames()
            if self.config.trains_on(channel, f.robot)
            and (lidar is None or lidar.fits(f.rig.lidar))
            and (not isinstance(last, int) or f.frame.scan.stamp_ns > last)
        )

    def _round_loop(self) -> None:
        while not self._stop.is_set():
            self._wake_rounds.wait(timeout=1.0)
            self._wake_rounds.clear()
            for channel in self.config.round_order():
                if self._stop.is_set():
                    return
                if self._ownership.serves(channel) and self._due(channel):
                    try:
                        self._run_round(channel)
                    except RoundAbandonedError as err:
                        _log.info("round abandoned: %s", err)
                        self._event("round_abandoned", {"channel": channel, "reason": str(err)})
                        return

    def _due(self, channel: str) -> bool:
        with self._lock:
            rounds = self._rounds.get(channel)  # None: yielded meanwhile
            return rounds is not None and round_due(
                self.config.rounds_of(channel),
                rounds.new_frames,
                time.monotonic() - rounds.last_round,
            )

    def _run_round(self, channel: str) -> None:
        with self._lock:
            rounds = self._rounds.get(channel)
        if rounds is None:  # yielded since it was due
            return
        frames = [f for f in self.spool.frames() if self.config.trains_on(channel, f.robot)]
        # The active version's LiDAR wins (an operator may have rolled back to another).
        lidar = self._active_lidar(channel)
        with self._lock:
            remembered = rounds.lidar
        selection = select_lidar(frames, lidar if lidar is not None else remembered)
        summary = (selection.chosen, dict(selection.skipped))
        with self._lock:
            if selection.lidar is not None:
                rounds.lidar = selection.lidar
            # A postponed round is retried every second: say what it leaves out once.
            repeated, rounds.reported = rounds.reported == summary, summary
            counted, rounds.new_frames = rounds.new_frames, 0
            rounds.last_round = time.monotonic()
            self._round_channel = channel
        if not repeated:
            report_selection(channel, selection, self._event)
        try:
            result = rounds.trainer.run(selection.frames, partial(self._round_ends, channel))
        except InsufficientDataError as err:
            with self._lock:
                rounds.new_frames += counted  # still new; wait for more
                repeated, rounds.postponed = rounds.postponed == str(err), str(err)
            _log.log(
                logging.DEBUG if repeated else logging.INFO, "%s: round postponed: %s", channel, err
            )
            return
        except RoundAbandonedError as err:
            if self._stop.is_set():
                raise
            # Yielded to another trainer mid-round: its version would be served by nobody.
            _log.info("%s: round abandoned: %s", channel, err)
            self._event("round_abandoned", {"channel": channel, "reason": "channel yielded"})
            return
        except Exception as err:  # a round must never take the service down
            _log.exception("%s: round failed", channel)
            self._event("round_failed", {"channel": channel, "reason": repr(err)})
            with self._lock:
                self._round_errors[channel] += 1
            return
        finally:
            with self._lock:
                self._round_channel = None
        with self._lock:
            self._results.append(result)
            rounds.postponed = None
        if result.outcome == "published":
            self._announce_now.set()

    def _round_ends(self, channel: str) -> bool:
        """A running round stops at its next step: the service is stopping, or another
        trainer took the channel over."""
        return self._stop.is_set() or not self._ownership.serves(channel)

    # ------------------------------------------------------------ announcements

    def _announce_loop(self) -> None:
        while not self._stop.is_set():
            self._announce_all()
            self._announce_now.wait(timeout=self.config.announce_interval_s)
            self._announce_now.clear()

    def _announce_all(self) -> None:
        session = self._session
        if session is None:
            return
        for channel in self._ownership.served():
            try:
                announce = self.registry.signed_announce(channel)
            except RegistryOpError as err:
                _log.error("cannot announce %s: %s", channel, err)
                continue
            put(session, keys.model_announce(channel), announce.encode(), SignedMessage.ENCODING)

    def _publish_progress(self, progress: RoundProgress) -> None:
        session = self._session
        if session is not None:
            put(
                session,
                keys.model_progress(progress.channel),
                progress.encode(),
                RoundProgress.ENCODING,
            )

    # ------------------------------------------------------------ queries

    def _query_loop(self) -> None:
        while not self._stop.is_set():
            item = self._queries.get(timeout=0.2)
            if item is None:
                continue
            kind, query = item
            with query:
                try:
                    self._answer(kind, query)
                except AuthError as err:
                    self.drops.drop("unauthorised_registry_request", str(err))
                    query.reply_err(
                        RegistryError(error=f"refused: {err}"[:2000]).encode(),
                        encoding=encoding(RegistryError.ENCODING),
                    )
                except (RegistryOpError, MessageError, ValueError) as err:
                    self.drops.drop(f"bad_{kind}_query", str(err))
                    query.reply_err(
                        RegistryError(error=str(err)[:2000]).encode(),
                        encoding=encoding(RegistryError.ENCODING),
                    )
                except zenoh.ZError as err:
                    _log.warning("could not reply to %s: %s", query.selector, err)
                except Exception:  # a bug answering one query must not end the answering
                    _log.exception("answering %s failed", query.selector)
                    query.reply_err(
                        RegistryError(error="internal error").encode(),
                        encoding=encoding(RegistryError.ENCODING),
                    )

    def _answer(self, kind: QueryKind, query: zenoh.Query) -> None:
        if kind == "status":
            query.reply(
                keys.status_trainer(self.config.name),
                self.status().encode(),
                encoding=encoding(ServiceStatus.ENCODING),
            )
            return
        key = str(query.key_expr)
        channel = keys.channel_of(key)
        if kind == "announce":
            query.reply(
                keys.model_announce(channel),
                self.registry.signed_announce(channel).encode(),
                encoding=encoding(SignedMessage.ENCODING),
            )
        elif kind == "weights":
            version = keys.version_of(key)
            files = self.registry.channel(channel).files(version)
            query.reply(
                keys.model_weights(channel, version),
                WeightsBundle(files.manifest_bytes, files.weights, files.onnx).encode(),
                encoding=encoding(WeightsBundle.ENCODING),
            )  # replies block when congested; their priority is the querier's (its get)
        else:
            request = RegistryRequest.from_parameters_text(str(query.parameters))
            by = self._operator_of(request, channel)
            reply, entry = self.registry.handle(channel, request, by=by)
            if entry is not None:
                self._event(
                    "activation", {"channel": channel, **_AUDIT.dump_python(entry, mode="json")}
                )
                self._announce_now.set()
            query.reply(
                keys.model_registry(channel),
                reply.encode(),
                encoding=encoding(RegistryReply.ENCODING),
            )

    def _operator_of(self, request: RegistryRequest, channel: str) -> str:
        """Who asks: the operator whose allow-listed key signed a mutation, else anyone."""
        if not request.mutates:
            return "anyone"
        return self._guard.check(request, channel)

    # ------------------------------------------------------------ robots' events

    def _robot_event_loop(self) -> None:
        while not self._stop.is_set():
            self._owner_claims()
            for key, alive in self._liveliness.drain():
                self._robot_liveliness(key, alive)
            item = self._robot_events.get(timeout=0.2)
            if item is not None:
                self._robot_event(*item)
            self._review_rollouts()

    def _robot_liveliness(self, key: str, alive: bool) -> None:
        try:
            robot = keys.robot_of_alive(key)
        except ValueError as err:
            self.drops.drop("garbage_liveliness", str(err))
            return
        self.registry.note_alive(robot, alive)

    def _review_rollouts(self) -> None:
        """Promote or halt the staged rollouts whose canaries' health calls for it."""
        for channel, entry in self.registry.review():
            self._event(
                "activation", {"channel": channel, **_AUDIT.dump_python(entry, mode="json")}
            )
            self._announce_now.set()

    def _fleet(self, channel: str) -> set[str]:
        """The channel's robots this trainer knows of (besides those a round trained on):
        those heard following it, and those ``channel_robots`` lists."""
        return self.registry.followers(channel) | set(self.config.channel_robots.get(channel, ()))

    def _robot_event(self, key: str, payload: bytes) -> None:
        """Mark a robot's refusal in the registry; anything malformed is a counted drop."""
        try:
            robot = keys.robot_of(key)
            event = ModelEvent.decode(self._robots.open(robot, payload))
        except AuthError as err:
            self.drops.drop("untrusted_event", f"{key}: {err}")
            return
        except (ValueError, MessageError) as err:
            self.drops.drop("garbage_event", f"{key}: {err}")
            return
        if event.robot != robot:
            self.drops.drop("wrong_robot_event", f"{key} carries an event of {event.robot}")
            return
        try:
            entry = self.registry.note_event(event)
        except RegistryOpError as err:
            self.drops.drop("refusal_not_ours", str(err))
            return
        if entry is not None:
            with self._lock:
                self._refusals[str(event.channel)] += 1  # a marked refusal names its channel
            self._event(
                "refusal", {"channel": event.channel, **_AUDIT.dump_python(entry, mode="json")}
            )

    def _on_worker_death(self, death: WorkerDeath) -> None:
        self._event("worker_died", {"thread": death.thread, "error": repr(death.error)})

    # ------------------------------------------------------------ event log

    def _event(self, kind: str, payload: Mapping[str, Any]) -> None:
        events = self._events
        if events is None:
            return
        try:
            events.write_event(time.time_ns(), kind, payload)
        except (OSError, ValueError, TypeError) as err:
            _log.error("event log: cannot write %s: %s", kind, err)
