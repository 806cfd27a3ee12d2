"""Following a model channel: announcements in, verified and loaded models out.

The follower's worker thread reacts to announcements (subscribed, and asked for at start
and whenever a trainer's liveliness token appears). It acts only on one signed by a trusted
trainer key (``common.wire.control.TrainerTrust``, with the key rotations the trainer
sends), for its channel, unexpired, and not older than the highest activation it acted on
(kept across restarts with the accepted rotations: ``edge.control_state``). It works out
the version this robot must run (``Announce.wanted``), takes it from the local cache or
fetches it from the trainer's queryable (timeout, retries with backoff; every replier's
bundle is tried), verifies it (the Ed25519 signature of a trusted key on the manifest's
bytes before anything parses them, then that the signed manifest is of the announced
weights, channel and version, the sha256 of the weights and of the ONNX file it names, and
only then compatibility with this LiDAR and with the running model: bytes that are not the
announced version's are a rogue replier's, fetched again later, never a refusal of the
version), stores it in the cache (the ONNX file, where the bundle carries one, beside the
weights with its ``onnx.json``, so that ``precision: onnx`` runs it without exporting; a
disk that refuses the store, full or failing, is a failed fetch with its backoff), loads it
beside the running model and hands it to the agent, which swaps it in between two scans
and reports back. Only then is it committed as the version to start from (a commit the
disk refuses is tried again at the next announcement). Every outcome is a ``ModelEvent``;
refused weights never reach the detector.
None of this runs on the scan loop or in a Zenoh callback.

How a version starts (``edge.probation.admission``): a version a round published goes on
probation (in shadow beside the running one, then watched once it runs) and is committed
only after its watch, whether it is active or staged on this robot as a canary; an
operator's choice (a pin or a rollback, ``Announce.by_operator``), the active version a
halted rollout recalls this canary to (``Announce.recalled``), the running weights again,
or a version this robot already found good run at once. A
version handed over while another is on probation replaces it (the newest wins). A version
refused on probation or rolled back after a collapse is held back: the channel's
announcements of it are ignored until an operator chooses it (a pin, or a rollback to it);
a newer version is taken as usual. Held back versions are forgotten on restart, when the
robot tries them again (and the trainer, which marks a robot's refusal once, is told again).
Whenever a trainer appears the follower reports what runs (a ``running`` event), so that a
restarted trainer knows which canaries run a staged version.
"""

from __future__ import annotations

import hashlib
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from common.backoff import doubling_wait
from common.data.frame import Scan
from common.data.sensors import LidarSpec
from common.perception.calibration import quantize_directory
from common.perception.detector import FULL_CIRCLE_TOLERANCE, LoadedModel, load_model
from common.perception.int8 import Int8Recipe, read_int8
from common.perception.models.checkpoints import DRSPAAMParams
from common.perception.onnx_backend import OnnxError, onnx_files
from common.perception.weights import (
    MANIFEST_FILE,
    WEIGHTS_FILE,
    Manifest,
    WeightsError,
    network_of,
    read_manifest,
    verify_onnx,
)
from common.shutdown import Workers
from common.wire import keys
from common.wire.control import AuthError, TrainerTrust
from common.wire.inbox import BoundedQueue, DropCounter
from common.wire.messages import Announce, EventKind, MessageError, ModelEvent, WeightsBundle
from common.wire.signing import key_id, verify_manifest, verify_manifest_bytes
from edge.cache import CachedVersion, ModelCache
from edge.config import EdgeConfig
from edge.control_state import ControlState
from edge.probation import Admission, admission

_log = logging.getLogger("rangeteach.edge.follower")

INBOX_SIZE = 64
ANNOUNCE_QUERY_TIMEOUT_S = 2.0
# After a failed fetch the channel's heartbeats would retry every 2 s: back off instead.
FETCH_RETRY_BASE_S = 2.0
FETCH_RETRY_MAX_S = 60.0

Origin = Literal["cache", "initial", "channel"]
_INFO_EVENTS = frozenset(
    {"started", "activated", "running", "probation_started", "probation_passed"}
)


@dataclass(frozen=True)
class RunningModel:
    """A loaded model with what the edge knows about it."""

    loaded: LoadedModel
    manifest: Manifest
    version: int | None  # registry version; None for an explicit --initial-model
    sha256: str
    origin: Origin
    cached: CachedVersion | None = None
    ready_at: float = 0.0  # monotonic s when it was handed to the agent
    prepare_s: float = 0.0  # announcement to loaded: cache or fetch, verify, load

    @property
    def key(self) -> tuple[int | None, str]:
        return (self.version, self.sha256)

    def describe(self) -> str:
        if self.version is None:
            return f"initial model {self.sha256[:12]}"
        return f"v{self.version} ({self.sha256[:12]}, from the {self.origin})"


@dataclass(frozen=True)
class Handover:
    """A loaded model for the agent, and how it is to start (``edge.probation.admission``).
    A handover of the running model itself ends a probation: the channel wants it again."""

    model: RunningModel
    admission: Admission


class FetchError(RuntimeError):
    """The weights could not be fetched (no reply, error replies, garbage): retried later."""


# ---------------------------------------------------------------- verification (pure)


def compatibility_problem(
    manifest: Manifest, lidar: LidarSpec, running: Manifest | None
) -> str | None:
    """Why ``manifest`` cannot replace ``running`` on this LiDAR, or None if it can.

    The beams, their angles and the cutout feed must be what the model expects: a model
    for another sensor would run and give wrong detections without any error.
    """
    geometry = manifest.scan_geometry
    if geometry is not None and not geometry.fits(lidar):
        return (
            f"trained for {geometry.describe()}; this LiDAR has {lidar.beams} beams from "
            f"{lidar.angle_min:.6f} every {lidar.angle_increment:.6f}"
        )
    arch = manifest.arch.root
    span = lidar.beams * lidar.angle_increment
    if (
        isinstance(arch, DRSPAAMParams)
        and arch.panoramic_scan
        and abs(span - 2 * math.pi) >= FULL_CIRCLE_TOLERANCE * lidar.angle_increment
    ):
        return f"panoramic DR-SPAAM needs a 360-degree scan; this LiDAR covers {span:.3f} rad"
    if running is not None and manifest.cutout != running.cutout:
        return (
            f"cutout parameters {manifest.cutout.model_dump()} differ from the running "
            f"model's {running.cutout.model_dump()}: a model of another line?"
        )
    if running is not None and manifest.num_scans != running.num_scans:
        return (
            f"num_scans {manifest.num_scans} differs from the running model's {running.num_scans}"
        )
    return None


class NotGenuineError(WeightsError):
    """Bytes that are not the announced version's, whoever sent them (a forged signature, other
    weights, another version's manifest): another replier may hold the real ones, so the
    version is fetched again later, never refused for it."""


def verify_weights(
    manifest_bytes: bytes,
    weights_bytes: bytes,
    *,
    sha256: str,
    trusted: Sequence[Ed25519PublicKey],
    lidar: LidarSpec,
    running: Manifest | None,
    onnx: bytes | None = None,
    registry: tuple[str, int] | None = None,
) -> Manifest:
    """The manifest of weights (and of their ONNX file, if given) that may run here;
    NotGenuineError if the bytes are not the announced ones (``sha256``; ``registry``: the
    channel and version the signed manifest must name), WeightsError with the reason if
    they are but cannot run here.

    The signature first: nothing it covers is parsed before a trusted key is known to have
    signed it, and then each file is checked against the sha256 the manifest names before
    a network is built from it.
    """
    try:
        manifest = verify_manifest_bytes(manifest_bytes, trusted)
    except WeightsError as err:
        raise NotGenuineError(str(err)) from None
    problem = _not_the_announced(manifest, weights_bytes, onnx, sha256, registry)
    if problem is not None:
        raise NotGenuineError(problem)
    network_of(manifest, weights_bytes)  # the weights fit the architecture the manifest names
    problem = compatibility_problem(manifest, lidar, running)
    if problem is not None:
        raise WeightsError(f"incompatible: {problem}")
    return manifest


def _not_the_announced(
    manifest: Manifest,
    weights: bytes,
    onnx: bytes | None,
    sha256: str,
    registry: tuple[str, int] | None,
) -> str | None:
    """Why signed ``manifest`` and its files are not the announced version's, or None."""
    if manifest.sha256 != sha256:
        return f"the manifest is of weights {manifest.sha256[:12]}, not the announced {sha256[:12]}"
    actual = hashlib.sha256(weights).hexdigest()
    if actual != sha256:
        return f"weights sha256 {actual[:12]} differs from the signed manifest's {sha256[:12]}"
    stamp = manifest.training.get("registry")
    if registry is not None and isinstance(stamp, dict):
        named = (stamp.get("channel"), stamp.get("version"))
        if named != registry:
            return f"the signed manifest is of channel/version {named}, not {registry}"
    if onnx is not None:
        try:
            verify_onnx(manifest, onnx)
        except WeightsError as err:
            return str(err)
    return None


# ---------------------------------------------------------------- worker inbox items


@dataclass(frozen=True)
class _AnnouncePayload:
    data: bytes


@dataclass(frozen=True)
class _Ask:
    why: str
    report: bool = False  # a trainer appeared: tell it what runs


@dataclass(frozen=True)
class _Activated:
    model: RunningModel
    activation_s: float
    watched: bool  # committed only after its watch


@dataclass(frozen=True)
class _Failed:
    model: RunningModel
    restored: RunningModel | None
    reason: str


@dataclass(frozen=True)
class _ProbationStarted:
    model: RunningModel
    beside: RunningModel
    replaced: RunningModel | None


@dataclass(frozen=True)
class _ProbationDecided:
    model: RunningModel
    passed: bool
    reason: str
    figures: Mapping[str, float]
    watched: bool


@dataclass(frozen=True)
class _WatchEnded:
    model: RunningModel
    restored: RunningModel | None  # None: it passed; else the version it collapsed back to
    reason: str
    figures: Mapping[str, float]


_Item = (
    _AnnouncePayload
    | _Ask
    | _Activated
    | _Failed
    | _ProbationStarted
    | _ProbationDecided
    | _WatchEnded
)


class ModelFollower:
    """Owns the model lifecycle of one robot on one channel (see the module docstring)."""

    def __init__(
        self,
        session: zenoh.Session,
        config: EdgeConfig,
        cache: ModelCache,
        trusted: Sequence[Ed25519PublicKey],
        *,
        lidar: Callable[[], LidarSpec],
        handoff: Callable[[Handover], None],
        emit: Callable[[ModelEvent], None],
        drops: DropCounter,
        workers: Workers,
        calibration_scans: Callable[[], list[Scan]] = list,
    ) -> None:
        self._session = session
        self._calibration_scans = calibration_scans
        self._config = config
        self._cache = cache
        self._control = ControlState.load(cache.directory)
        self._trust = _trust_of(trusted, self._control)
        self._lidar = lidar
        self._handoff = handoff
        self._emit = emit
        self._drops = drops
        self._inbox: BoundedQueue[_Item] = BoundedQueue(INBOX_SIZE)
        self._stop = threading.Event()
        self._cancel = zenoh.CancellationToken()  # interrupts a get in flight on close
        self._worker = workers.thread(self._work, "edge-follower")
        self._running: RunningModel | None = None
        self._pending: RunningModel | None = None
        self._refused: set[tuple[int, str]] = set()  # weights that must never run here
        # Refused on probation or rolled back; passed probation in this run.
        self._held_back: set[tuple[int | None, str]] = set()
        self._passed: set[tuple[int | None, str]] = set()
        self._failures: dict[tuple[int, str], tuple[int, float]] = {}  # (count, retry at)
        self._uncommitted: RunningModel | None = None  # runs, but its commit failed
        self._declared: list[zenoh.Subscriber[None]] = []

    @property
    def trusted_keys(self) -> tuple[Ed25519PublicKey, ...]:
        """The trainer keys that count now (configured, with the rotations accepted): they
        sign announcements, weights and acks."""
        return self._trust.keys

    # ------------------------------------------------------------ start-up

    def startup_model(self) -> RunningModel | None:
        """What to run before the channel answers: the committed cache, else --initial-model."""
        committed = self._cache.committed()
        if committed is not None:
            try:
                return self._load_cached(committed)
            except (NotGenuineError, OSError) as err:
                self._forget_damaged(committed, err)
            except FetchError as err:  # not yet: int8 calibration needs scans
                _log.warning("cached v%d waits for the channel: %s", committed.version, err)
            except (WeightsError, OnnxError) as err:
                self.event("refused", committed.version, committed.sha256, f"cached: {err}")
        if self._config.initial_model is not None:
            try:
                return self._load_initial()
            except (WeightsError, OnnxError, OSError) as err:
                self.event("refused", None, None, f"initial model: {err}")
        return None

    def _load_cached(self, entry: CachedVersion) -> RunningModel:
        manifest_bytes = (entry.directory / MANIFEST_FILE).read_bytes()
        weights_bytes = (entry.directory / WEIGHTS_FILE).read_bytes()
        manifest = verify_weights(
            manifest_bytes,
            weights_bytes,
            sha256=entry.sha256,
            trusted=self._trust.keys,
            lidar=self._lidar(),
            running=None if self._running is None else self._running.manifest,
            registry=(self._config.channel, entry.version),
        )
        self._ensure_int8(entry.directory, manifest)
        return RunningModel(
            loaded=self._load(entry.directory, f"v{entry.version}", entry.sha256),
            manifest=manifest,
            version=entry.version,
            sha256=entry.sha256,
            origin="cache",
            cached=entry,
        )

    def _ensure_int8(self, directory: Path, manifest: Manifest) -> None:
        """For ``precision: onnx-int8``, a channel version's int8 file: the bundle carries
        the fp32 ONNX file only, so the edge quantises it once, calibrated on its own
        LiDAR's latest scans (the best calibration there is), and keeps it in the cache.
        FetchError (tried again with backoff) while too few scans have come in."""
        if self._config.precision != "onnx-int8":
            return
        try:
            read_int8(directory, manifest)
            return
        except OnnxError:
            pass  # none yet, or not of these weights: made again
        scans = self._calibration_scans()
        wanted = self._config.int8_calibration_scans
        if len(scans) < wanted:
            raise FetchError(
                f"int8 calibration needs {wanted} scans of this LiDAR, has {len(scans)}"
            )
        where = f"the latest {len(scans)} scans of {self._config.robot}"
        recipe = Int8Recipe(calibration=where, scans=len(scans))
        started = time.monotonic()
        quantize_directory(directory, scans, recipe)
        _log.info("%s: int8 file made in %.1f s", directory.name, time.monotonic() - started)

    def _forget_damaged(self, entry: CachedVersion, err: Exception) -> None:
        """Cached files that no longer verify (a bad sector, an edit) are this disk's
        fault, not the version's: removed, counted, and the version fetched again."""
        self._drops.drop("cache_damaged", f"v{entry.version}: {err}")
        self._cache.remove_damaged(entry)

    def _load_initial(self) -> RunningModel:
        """An operator's explicit weights directory: signed ones must verify, unsigned ones run."""
        directory = self._config.initial_model
        assert directory is not None
        manifest = read_manifest(directory)
        if manifest.signature is None:
            _log.warning("initial model %s is unsigned: running it as explicitly given", directory)
        elif self._trust.keys:
            verify_manifest(manifest, self._trust.keys)
        else:
            _log.warning("initial model %s is signed but no key is trusted to check it", directory)
        problem = compatibility_problem(manifest, self._lidar(), None)
        if problem is not None:
            raise WeightsError(f"incompatible: {problem}")
        loaded = self._load(directory, f"initial-{manifest.sha256[:12]}", manifest.sha256)
        return RunningModel(loaded, manifest, None, manifest.sha256, origin="initial")

    def _load(self, directory: Path, label: str, sha256: str) -> LoadedModel:
        return load_model(
            directory,
            version=label,
            expected_sha256=sha256,
            precision=self._config.precision,
            device=self._config.device,
        )

    # ------------------------------------------------------------ lifecycle

    def start(self, running: RunningModel | None) -> None:
        """Follow the channel from now on; ``running`` is what the agent starts with."""
        self._running = running
        channel = self._config.channel
        self._declared = [
            self._session.declare_subscriber(
                keys.model_announce(channel),
                lambda sample: self._inbox.put(_AnnouncePayload(sample.payload.to_bytes())),
            ),
            self._session.liveliness().declare_subscriber(
                keys.ALL_ALIVE_TRAINERS, self._on_trainer_liveliness, history=True
            ),
        ]
        self._inbox.put(_Ask("start"))
        self._worker.start()

    def close(self) -> None:
        self._stop.set()
        self._cancel.cancel()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10
        for declared in self._declared:
            declared.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10
        self._declared = []
        if self._worker.is_alive():
            self._worker.join()

    # The agent reports from the scan loop: each of these only enqueues.

    def activated(self, model: RunningModel, activation_s: float, *, watched: bool) -> None:
        """The agent ran ``model`` on its first scan; ``watched``: commit after its watch."""
        self._inbox.put(_Activated(model, activation_s, watched))

    def failed(self, model: RunningModel, restored: RunningModel | None, reason: str) -> None:
        """``model`` failed on its first scan and the agent went back to ``restored``."""
        self._inbox.put(_Failed(model, restored, reason))

    def probation_started(
        self, model: RunningModel, beside: RunningModel, replaced: RunningModel | None
    ) -> None:
        """``model`` runs in shadow beside ``beside`` (instead of ``replaced``, if any)."""
        self._inbox.put(_ProbationStarted(model, beside, replaced))

    def probation_decided(
        self,
        model: RunningModel,
        *,
        passed: bool,
        reason: str,
        figures: Mapping[str, float],
        watched: bool,
    ) -> None:
        """``model`` passed its probation and runs now (watched or not), or was refused."""
        self._inbox.put(_ProbationDecided(model, passed, reason, figures, watched))

    def watch_ended(
        self,
        model: RunningModel,
        *,
        restored: RunningModel | None,
        reason: str,
        figures: Mapping[str, float],
    ) -> None:
        """``model``'s watch ended: it passed (``restored`` None) or collapsed and the agent
        went back to ``restored``."""
        self._inbox.put(_WatchEnded(model, restored, reason, figures))

    def event(
        self,
        kind: EventKind,
        version: int | None,
        sha256: str | None,
        reason: str,
        figures: Mapping[str, float] | None = None,
    ) -> None:
        log = _log.info if kind in _INFO_EVENTS else _log.warning
        label = "(no version)" if version is None else f"v{version}"
        log("model %s %s: %s", kind, label, reason)
        event = ModelEvent(
            robot=self._config.robot,
            stamp_ns=time.time_ns(),
            kind=kind,
            version=version,
            sha256=sha256,
            reason=reason[:2000],
            channel=self._config.channel,
            figures={k: v for k, v in (figures or {}).items() if math.isfinite(v)},
        )
        self._emit(event)

    def _on_trainer_liveliness(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._inbox.put(_Ask(f"trainer {sample.key_expr} appeared", report=True))

    # ------------------------------------------------------------ worker

    def _work(self) -> None:
        while not self._stop.is_set():
            item = self._inbox.get(timeout=0.2)
            try:
                self._handle(item)
            except Exception:  # the follower must outlive any one bad announcement
                _log.exception("model follower: unexpected error handling %r", item)

    def _handle(self, item: _Item | None) -> None:
        match item:
            case _AnnouncePayload(data):
                self._retry_commit()
                announce = self._decode_announce(data, "announce")
                if announce is not None:
                    self._follow(announce)
            case _Ask(why, report):
                if report:
                    self._report_running()
                _log.info("asking for the announcement of %r (%s)", self._config.channel, why)
                for announce in self._query_announces():
                    self._follow(announce)
            case _Activated(model, activation_s, watched):
                self._activated(model, activation_s, watched)
            case _Failed(model, restored, reason):
                self._fall_back(model, restored, reason)
            case _ProbationStarted(model, beside, replaced):
                self._probation_started(model, beside, replaced)
            case _ProbationDecided(model, passed, reason, figures, watched):
                self._probation_decided(model, passed, reason, figures, watched)
            case _WatchEnded(model, restored, reason, figures):
                self._watch_ended(model, restored, reason, figures)

    def _report_running(self) -> None:
        running = self._running
        if running is not None and running.version is not None:
            self.event("running", running.version, running.sha256, running.describe())

    def _decode_announce(self, data: bytes, source: str) -> Announce | None:
        """The announcement once a trusted trainer key is known to have signed it, for this
        channel, unexpired; None (a counted drop) for anything else."""
        try:
            announce, learnt = self._trust.open_announce(data)
        except MessageError as err:
            self._drops.drop(f"garbage_{source}", str(err))
            return None
        except AuthError as err:
            self._drops.drop(f"untrusted_{source}", str(err))
            return None
        if learnt:
            _log.warning("trainer key rotated: trusting %s", [key_id(k) for k in self._trust.keys])
            self._control.set_rotations(self._trust.rotations)
        if announce.channel != self._config.channel:
            self._drops.drop(f"{source}_other_channel", announce.channel)
            return None
        if announce.expires_ns is None or announce.expires_ns < time.time_ns():
            self._drops.drop(f"expired_{source}", f"activation {announce.activation}")
            return None
        return announce

    def _query_announces(self) -> list[Announce]:
        key = keys.model_announce(self._config.channel)
        announces: list[Announce] = []
        try:
            replies = list(
                self._session.get(
                    key,
                    # Every replier's answer, not zenoh's latest one: a replay or a rogue's
                    # garbage must not hide the owner's.
                    consolidation=zenoh.ConsolidationMode.NONE,
                    timeout=ANNOUNCE_QUERY_TIMEOUT_S,
                    cancellation_token=self._cancel,
                )
            )
        except zenoh.ZError as err:
            _log.warning("announcement query %s failed: %s", key, err)
            return []
        for reply in replies:
            if reply.ok is None:
                continue  # e.g. a trainer that does not serve this channel
            announce = self._decode_announce(reply.ok.payload.to_bytes(), "announce_reply")
            if announce is not None:
                announces.append(announce)
        return sorted(announces, key=lambda a: a.activation)

    def _follow(self, announce: Announce) -> None:
        if not self._control.accept_activation(announce.channel, announce.activation):
            # An older state than one already acted on: a reordered or late reply, a replay,
            # or a trainer whose registry was lost (delete control.json to follow it).
            self._drops.drop("stale_announce", f"activation {announce.activation}")
            return
        robot = self._config.robot
        version, sha256 = announce.wanted(robot)
        wanted = (version, sha256)
        by_operator = announce.chosen_by_operator(robot)
        if by_operator and wanted in self._held_back:
            _log.info("v%d is held back here, but an operator chose it: taking it", version)
            self._held_back.discard(wanted)
        running = self._running
        if running is not None and running.key == wanted and self._pending is not None:
            # The channel went back to what runs while a candidate was on probation.
            _log.info("%s no longer wanted: ending its probation", self._pending.describe())
            self._pending = None
            self._handoff(Handover(running, "direct"))
        busy = [m.key for m in (self._running, self._pending) if m is not None]
        if (
            wanted in busy
            or wanted in self._refused
            or wanted in self._held_back
            or self._backing_off(wanted)
        ):
            return
        started = time.monotonic()
        try:
            model = self._prepare(version, sha256)
        except FetchError as err:
            if self._stop.is_set():
                return  # cancelled by close, not a failure to report
            retry_s = self._failed_fetch(wanted)
            self.event("fetch_failed", version, sha256, f"{err}; next try in {retry_s:.0f} s")
            return
        except (WeightsError, OnnxError) as err:  # OnnxError: precision onnx cannot run it
            self._refused.add(wanted)
            self.event("refused", version, sha256, str(err))
            return
        except OSError as err:  # the cache's disk is full or failing: the version is fine
            self._drops.drop("cache_store_failed", f"v{version}: {err}")
            retry_s = self._failed_fetch(wanted)
            self.event(
                "fetch_failed",
                version,
                sha256,
                f"cannot store it: {err}; next try in {retry_s:.0f} s",
            )
            return
        self._failures.pop(wanted, None)
        ready = time.monotonic()
        self._pending = _with_timing(model, ready_at=ready, prepare_s=ready - started)
        committed = self._cache.committed()
        how = admission(
            self._config.probation,
            at_once=announce.without_probation(robot),
            same_weights=running is not None and running.sha256 == sha256,
            known_good=wanted in self._passed
            or (committed is not None and (committed.version, committed.sha256) == wanted),
            has_running=running is not None,
        )
        self._handoff(Handover(self._pending, how))

    def _backing_off(self, wanted: tuple[int, str]) -> bool:
        failure = self._failures.get(wanted)
        return failure is not None and time.monotonic() < failure[1]

    def _failed_fetch(self, wanted: tuple[int, str]) -> float:
        """Note a failed fetch; seconds until heartbeats may trigger the next one."""
        count = self._failures.get(wanted, (0, 0.0))[0] + 1
        retry_s = doubling_wait(FETCH_RETRY_BASE_S, count, FETCH_RETRY_MAX_S)
        self._failures[wanted] = (count, time.monotonic() + retry_s)
        return retry_s

    def _prepare(self, version: int, sha256: str) -> RunningModel:
        """A loaded, verified model of (version, sha256) from the cache or the trainer."""
        cached = self._cache.get(version, sha256)
        if cached is not None:
            try:
                return self._load_cached(cached)
            except (NotGenuineError, OSError) as err:
                self._forget_damaged(cached, err)
        problems = []
        for bundle in self._fetch(version):
            try:
                manifest = verify_weights(
                    bundle.manifest,
                    bundle.weights,
                    sha256=sha256,
                    trusted=self._trust.keys,
                    lidar=self._lidar(),
                    running=None if self._running is None else self._running.manifest,
                    onnx=bundle.onnx,
                    registry=(self._config.channel, version),
                )
            except NotGenuineError as err:
                self._drops.drop("forged_weights_reply", str(err))
                problems.append(str(err))
                continue
            return self._store_and_load(version, sha256, bundle, manifest)
        raise FetchError(f"no reply holds the announced v{version}: {'; '.join(problems)}")

    def _store_and_load(
        self, version: int, sha256: str, bundle: WeightsBundle, manifest: Manifest
    ) -> RunningModel:
        extra = {} if bundle.onnx is None else onnx_files(manifest, bundle.onnx)
        entry = self._cache.store(version, sha256, bundle.manifest, bundle.weights, extra)
        try:
            self._ensure_int8(entry.directory, manifest)
            loaded = self._load(entry.directory, f"v{version}", sha256)
        except (WeightsError, OnnxError):
            self._cache.discard(entry)
            raise
        return RunningModel(loaded, manifest, version, sha256, origin="channel", cached=entry)

    def _fetch(self, version: int) -> list[WeightsBundle]:
        """Every well-formed bundle of the first try that had one (each replier's: one may
        be a rogue's), with retries; FetchError after the last try."""
        fetch = self._config.fetch
        key = keys.model_weights(self._config.channel, version)
        problem = "no reply"
        for attempt in range(fetch.retries + 1):
            if attempt and self._stop.wait(doubling_wait(fetch.backoff_s, attempt)):
                break
            try:
                # Replies take the query's QoS (zenoh 1.10): weights travel blocking and
                # below the scans, which must never wait behind a multi-MB blob.
                replies = list(
                    self._session.get(
                        key,
                        timeout=fetch.timeout_s,
                        # Every replier's answer, not zenoh's pick of one: a rogue's garbage
                        # must not hide the trainer's bundle.
                        consolidation=zenoh.ConsolidationMode.NONE,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        priority=zenoh.Priority.DATA_LOW,
                        cancellation_token=self._cancel,
                    )
                )
            except zenoh.ZError as err:
                problem = f"query failed: {err}"
                continue
            problem = "no reply" if not replies else problem
            bundles = []
            for reply in replies:
                if reply.ok is None:
                    assert reply.err is not None
                    problem = f"error reply: {reply.err.payload.to_bytes()[:500]!r}"
                    continue
                try:
                    bundles.append(WeightsBundle.decode(reply.ok.payload.to_bytes()))
                except MessageError as err:
                    self._drops.drop("garbage_weights_reply", str(err))
                    problem = str(err)
            if bundles:
                return bundles
        raise FetchError(f"{key}: {fetch.retries + 1} tries, last: {problem}")

    def _activated(self, model: RunningModel, activation_s: float, watched: bool) -> None:
        self._runs(model, watched)
        self.event(
            "activated",
            model.version,
            model.sha256,
            f"{model.describe()}: ready in {model.prepare_s:.3f} s, "
            f"first detections {1e3 * activation_s:.1f} ms after the hand-off"
            + (", watched before it is committed" if watched else ""),
        )

    def _runs(self, model: RunningModel, watched: bool) -> None:
        """``model`` produces the detections now; committed unless it is watched first."""
        self._running = model
        if self._pending is not None and self._pending.key == model.key:
            self._pending = None
        if not watched:
            self._commit(model)

    def _commit(self, model: RunningModel) -> None:
        """Start from ``model`` after a restart. Where the disk refuses (full, failing), the
        older commitment stays and the next announcement tries again."""
        self._uncommitted = None
        if model.cached is None:
            return
        try:
            self._cache.commit(model.cached)
        except OSError as err:
            self._drops.drop("cache_commit_failed", f"{model.describe()}: {err}")
            self._uncommitted = model

    def _retry_commit(self) -> None:
        model = self._uncommitted
        if model is not None and self._running is model:
            self._commit(model)
        else:
            self._uncommitted = None

    def _probation_started(
        self, model: RunningModel, beside: RunningModel, replaced: RunningModel | None
    ) -> None:
        p = self._config.probation
        instead = "" if replaced is None else f", replacing {replaced.describe()} on probation"
        self.event(
            "probation_started",
            model.version,
            model.sha256,
            f"{model.describe()} in shadow beside {beside.describe()}{instead}: on 1 in "
            f"{p.every_k} scans with camera boxes, at most {p.cpu_share:g} of the detector's "
            f"time, decided after {p.min_scans} scans with {p.min_people} labelled people in "
            f"{p.min_blocks} blocks of {p.block_s:g} s",
        )

    def _probation_decided(
        self,
        model: RunningModel,
        passed: bool,
        reason: str,
        figures: Mapping[str, float],
        watched: bool,
    ) -> None:
        if passed:
            self._passed.add(model.key)
            self.event("probation_passed", model.version, model.sha256, reason, figures)
            self._runs(model, watched)
            self.event(
                "activated",
                model.version,
                model.sha256,
                f"{model.describe()} after its probation"
                + (", watched before it is committed" if watched else ""),
            )
            return
        self._held_back.add(model.key)
        if self._pending is not None and self._pending.key == model.key:
            self._pending = None
        if model.cached is not None:
            self._cache.discard(model.cached)
        self.event("probation_refused", model.version, model.sha256, reason, figures)

    def _watch_ended(
        self,
        model: RunningModel,
        restored: RunningModel | None,
        reason: str,
        figures: Mapping[str, float],
    ) -> None:
        if restored is None:
            _log.info("%s passed its watch (%s): committed", model.describe(), reason)
            self._commit(model)
            return
        self._held_back.add(model.key)
        self._passed.discard(model.key)  # good in shadow, not once it ran everything
        self._running = restored
        self.event(
            "rolled_back_collapse",
            model.version,
            model.sha256,
            f"{reason}; back to {restored.describe()}",
            figures,
        )

    def _fall_back(self, model: RunningModel, restored: RunningModel | None, reason: str) -> None:
        if model.version is not None:
            self._refused.add((model.version, model.sha256))
        if self._pending is not None and self._pending.key == model.key:
            self._pending = None
        if model.cached is not None:
            self._cache.discard(model.cached)
        back = "no model" if restored is None else restored.describe()
        self.event("fallback", model.version, model.sha256, f"{reason}; back to {back}")


def _trust_of(configured: Sequence[Ed25519PublicKey], control: ControlState) -> TrainerTrust:
    """The configured keys with the rotations this edge accepted before it restarted."""
    try:
        return TrainerTrust(configured, control.rotations)
    except AuthError as err:
        _log.warning("%s: its key rotations do not verify (%s): dropping them", control.path, err)
        control.set_rotations(())
        return TrainerTrust(configured)


def _with_timing(model: RunningModel, *, ready_at: float, prepare_s: float) -> RunningModel:
    return replace(model, ready_at=ready_at, prepare_s=prepare_s)
