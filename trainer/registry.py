"""The model registry on disk: numbered versions per channel, the active one, pins, audit.

Layout, per channel, under ``ROOT/CHANNEL/``::

    versions/000001/{model.safetensors, manifest.json}   signed; written as .tmp-000001, renamed
                    {model.onnx, onnx.json}           one-scan DROW3's and the student's,
                                                      where the onnx extra is installed
    state.json     {active, pins, next_version, activation, active_by_operator, staged,
                   recalled}, replaced atomically
    audit.jsonl    one AuditEntry per line: every activation, rollback, pin and unpin, every
                   staged rollout's stage, promotion and halt (``trainer.rollout``), and
                   the refusals robots reported (marks that change nothing)

Crash safety. A version number is reserved in ``state.json`` before its directory is
written, so a number is never handed out twice, whatever is interrupted. The audit log is
the write-ahead log of what runs: an entry is appended and fsynced before ``state.json``
changes, and on open every entry newer than the state's activation counter is applied
again. History is never rewritten: a rollback is a new activation.

What a crash or a bad disk can leave, and what opening a channel does about it (each
logged as an error, so an operator sees it):

- a torn last line of ``audit.jsonl`` (no newline, or not an entry): cut off. Only the last
  append can have been interrupted, and its change never reached ``state.json`` (that is
  written after the append's fsync) nor its caller (no reply before it), so nothing that
  happened is lost;
- ``state.json`` missing, or not a registry state: rebuilt from the audit log (every field
  of the state is an audited change; the version directories give the next number), the
  damaged file kept beside it as ``state.json.corrupt``;
- a line before the last that is not an entry: RegistryOpError, the channel is not opened.
  Every later line was appended after that one's fsync, so this is damage to history that
  had been written whole, not a crash's; skipping it could rebuild a different state.

A staged rollout: ``stage`` makes a version the one its canary robots run (every other robot
keeps the active version); ``promote`` makes it active for all; ``halt`` ends it and recalls
the canaries to the active version. A newer stage replaces a staged version, and an
activation or rollback ends it (an operator who rolls back chooses what every robot runs);
a pin still wins for its robot.

Each manifest names its channel and version (``training.registry``) and carries the data
window, the validation metrics, the parent version and the trainer's Ed25519 signature, so
a bundle cannot be replayed under another version or channel. Storing a version exports
its network to ONNX (``common.perception.onnx_backend``) and the manifest names that file's
sha256 (``Manifest.onnx``), so the signature covers it too; DR-SPAAM and DROW3 over T > 1
scans have no ONNX path, and without the ``onnx`` extra (torch's exporter needs it)
versions carry no ONNX file (logged).
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import shutil
import threading
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, NamedTuple

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError

from common.atomicfile import replace_file
from common.names import check_name
from common.perception.onnx_backend import (
    ONNX_FILE,
    OPSET,
    OnnxError,
    export_onnx,
    exporter_available,
    onnx_files,
)
from common.perception.weights import (
    MANIFEST_FILE,
    WEIGHTS_FILE,
    Manifest,
    OnnxFile,
    WeightsError,
    load_weights,
    load_weights_bytes,
    parse_manifest,
    verify_onnx,
)
from common.wire.control import sign_announce, sign_message
from common.wire.messages import (
    Announce,
    AuditAction,
    AuditEntry,
    EventKind,
    ModelEvent,
    PinnedVersion,
    RegistryReply,
    RegistryRequest,
    RobotName,
    SignedMessage,
    StagedVersion,
    VersionSummary,
)
from common.wire.signing import (
    SignatureError,
    key_id,
    sign_manifest,
    signer_of,
    verify_manifest,
)
from trainer.rollout import FAILURES, FleetWatch, RolloutConfig, RolloutDecision, StagedRollout

_log = logging.getLogger(__name__)

VERSIONS_DIR = "versions"
STATE_FILE = "state.json"
CORRUPT_STATE_FILE = "state.json.corrupt"  # a damaged state.json, kept for the operator
AUDIT_FILE = "audit.jsonl"
_VERSION_DIR = re.compile(r"[0-9]{6,}")
_TMP_DIR = re.compile(r"\.tmp-([0-9]{6,})")
_AUDIT = TypeAdapter(AuditEntry)
AUDIT_REPLY_ENTRIES = 50  # newest audit entries in a list reply
_CHANGES_ACTIVE = frozenset({"activate", "rollback", "promote"})
# What a robot reports that the registry marks: it refused the version (on probation, its
# weights, or on its first scan) or rolled it back when its detections collapsed; each is
# a canary's failure of a staged version too.
MARKED_EVENTS: frozenset[EventKind] = FAILURES


class RegistryOpError(ValueError):
    """A registry operation refused: unknown channel or version, bad files, bad arguments."""


class ActiveChangedError(RegistryOpError):
    """The active version is no longer the one an activation was meant to replace."""


class StagedChangedError(RegistryOpError):
    """The staged version is no longer the one a promotion or halt was meant for."""


class VersionFiles(NamedTuple):
    """A verified version: its manifest and the bytes of its files."""

    manifest: Manifest
    manifest_bytes: bytes  # manifest.json
    weights: bytes  # model.safetensors
    onnx: bytes | None  # model.onnx, where the manifest names one


class DataWindow(BaseModel):
    """What a version was trained and validated on."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    robots: tuple[str, ...] = ()
    frames: int = Field(0, ge=0)
    first_stamp_ns: int | None = None
    last_stamp_ns: int | None = None
    val_frames: int = Field(0, ge=0)
    val_source: Literal["ground_truth", "pseudo_labels"] | None = None  # of the first set
    val_sets: tuple[str, ...] = ()  # the gate's evidence sets (trainer.gate)


class RegistryState(BaseModel):
    """``state.json``: a snapshot that the audit log can always bring up to date."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    active: int | None = None
    pins: dict[str, int] = Field(default_factory=dict)
    next_version: int = Field(1, ge=1)
    activation: int = Field(0, ge=0)
    # The active version came from an operator's rollback, not from a round (announced:
    # edges take it without probation). A state.json of before this field reads as False.
    active_by_operator: bool = False
    # The version only its canary robots run, and the canaries a halt sent back to the
    # active version (announced: they take it at once). A state.json of before staged
    # rollouts reads as none of either.
    staged: StagedRollout | None = None
    recalled: tuple[RobotName, ...] = ()


def apply_entry(state: RegistryState, entry: AuditEntry) -> RegistryState:
    """The state after an audited change (a refusal is a mark: it changes nothing)."""
    if entry.action == "refused":
        return state
    update: dict[str, object] = {"activation": entry.activation}
    if entry.action in ("activate", "rollback", "promote"):
        update |= {
            "active": entry.to_version,
            "active_by_operator": entry.action == "rollback",
            "staged": None,
            "recalled": (),
        }
    elif entry.action == "stage":
        staged = StagedRollout(
            version=entry.to_version,
            robots=entry.robots,
            since_ns=entry.stamp_ns,
            activation=entry.activation,
        )
        update |= {"staged": staged, "recalled": ()}
    elif entry.action == "halt":
        update |= {"staged": None, "recalled": () if state.staged is None else state.staged.robots}
    elif entry.action == "pin" and entry.robot is not None:
        update["pins"] = {**state.pins, entry.robot: entry.to_version}
    elif entry.action == "unpin" and entry.robot is not None:
        update["pins"] = {r: v for r, v in state.pins.items() if r != entry.robot}
    return state.model_copy(update=update)


def version_name(version: int) -> str:
    return f"{version:06d}"


def _fsync_directory(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class ChannelRegistry:
    """One channel's versions, state and audit log; thread-safe."""

    def __init__(
        self,
        root: Path,
        channel: str,
        key: Ed25519PrivateKey,
        *,
        trusted: Sequence[Ed25519PublicKey] = (),
        clock_ns: Callable[[], int] = time.time_ns,
    ) -> None:
        self.channel = check_name(channel, "channel")
        self.directory = Path(root) / channel
        self._versions_dir = self.directory / VERSIONS_DIR
        self._key = key
        self._trusted = (key.public_key(), *trusted)
        self._clock_ns = clock_ns
        self._lock = threading.RLock()
        self._manifests: dict[int, Manifest] = {}
        self._versions_dir.mkdir(parents=True, exist_ok=True)
        self._state = self._recover()

    # ------------------------------------------------------------ reading

    @property
    def state(self) -> RegistryState:
        with self._lock:
            return self._state

    @property
    def last_state(self) -> RegistryState:
        """``state`` without waiting for a change in progress (its disk writes): the state
        before it, for a scrape."""
        return self._state

    def versions(self) -> list[int]:
        """Every stored version, ascending."""
        return sorted(
            int(p.name)
            for p in self._versions_dir.iterdir()
            if p.is_dir() and _VERSION_DIR.fullmatch(p.name)
        )

    def version_dir(self, version: int) -> Path:
        directory = self._versions_dir / version_name(version)
        if isinstance(version, bool) or version < 1 or not directory.is_dir():
            raise RegistryOpError(f"channel {self.channel} has no version {version}")
        return directory

    def manifest(self, version: int) -> Manifest:
        """The manifest as stored (unverified; see ``verify``)."""
        with self._lock:
            if version not in self._manifests:
                path = self.version_dir(version) / MANIFEST_FILE
                try:
                    self._manifests[version] = parse_manifest(path.read_bytes())
                except (OSError, WeightsError) as err:
                    raise RegistryOpError(
                        f"channel {self.channel} version {version}: unreadable manifest: {err}"
                    ) from err
            return self._manifests[version]

    def verify(self, version: int) -> Manifest:
        """The manifest, once the weights match its sha256 and a trusted key signed it."""
        return self.files(version)[0]

    def files(self, version: int) -> VersionFiles:
        """A verified version: the signature, then the weights and ONNX file it names."""
        directory = self.version_dir(version)
        what = f"channel {self.channel} version {version}"
        try:
            manifest_bytes = (directory / MANIFEST_FILE).read_bytes()
            weights = (directory / WEIGHTS_FILE).read_bytes()
            manifest = parse_manifest(manifest_bytes)
            verify_manifest(manifest, self._trusted)
            onnx = None if manifest.onnx is None else (directory / ONNX_FILE).read_bytes()
            if onnx is not None:
                verify_onnx(manifest, onnx)
        except (OSError, WeightsError) as err:
            raise RegistryOpError(f"{what} failed verification: {err}") from err
        actual = hashlib.sha256(weights).hexdigest()
        if actual != manifest.sha256:
            raise RegistryOpError(
                f"{what} failed verification: weights sha256 {actual} differs from the "
                f"manifest's {manifest.sha256}"
            )
        if _registry_stamp(manifest) != (self.channel, version):
            raise RegistryOpError(f"{what}: signed for {_registry_stamp(manifest)}")
        return VersionFiles(manifest, manifest_bytes, weights, onnx)

    def active(self) -> int:
        with self._lock:
            if self._state.active is None:
                raise RegistryOpError(f"channel {self.channel} has no active version")
            return self._state.active

    @property
    def staged(self) -> StagedRollout | None:
        return self.state.staged

    def sha256(self, version: int) -> str:
        return self.manifest(version).sha256

    def announce(self, trainer: str, *, ttl_s: float = 300.0) -> Announce:
        """The channel's whole state as the edges need it, valid for ``ttl_s`` from now."""
        with self._lock:
            state = self.state
            active = self.active()
            pins = {
                robot: PinnedVersion(version=v, sha256=self.manifest(v).sha256)
                for robot, v in sorted(state.pins.items())
            }
            staged = state.staged
            return Announce(
                channel=self.channel,
                active=active,
                sha256=self.manifest(active).sha256,
                pins=pins,
                activation=state.activation,
                stamp_ns=(now := self._clock_ns()),
                trainer=trainer,
                by_operator=state.active_by_operator,
                staged=None
                if staged is None
                else StagedVersion(staged.version, self.sha256(staged.version), staged.robots),
                recalled=state.recalled,
                expires_ns=now + int(ttl_s * 1e9),
            )

    def signed_announce(
        self, trainer: str, *, ttl_s: float, chain: Sequence[bytes] = ()
    ) -> SignedMessage:
        """``announce`` signed with the trainer's key, with the key's rotation ``chain``."""
        return sign_announce(self.announce(trainer, ttl_s=ttl_s), self._key, chain)

    def kept_versions(self, keep: int) -> set[int]:
        """The versions retention never removes: the newest ``keep``, the active one, every
        pinned one, the staged one, and the last known good (the version active before the
        current one, what an operator rolls back to first)."""
        with self._lock:
            state = self.state
            protected = set(self.versions()[-keep:]) | set(state.pins.values())
            if state.active is not None:
                protected.add(state.active)
            if state.staged is not None:
                protected.add(state.staged.version)
            for entry in reversed(self.audit()):
                if entry.action in _CHANGES_ACTIVE and entry.from_version is not None:
                    protected.add(entry.from_version)
                    break
            return protected

    def prune_versions(self, keep: int) -> list[int]:
        """Remove every version ``kept_versions`` does not keep (logged); their numbers.
        The audit log still names them; a rollback to one is an error ("no version")."""
        with self._lock:
            kept = self.kept_versions(keep)
            removed = [v for v in self.versions() if v not in kept]
            for version in removed:
                shutil.rmtree(self.version_dir(version))
                self._manifests.pop(version, None)
        if removed:
            _log.warning("%s: removed versions %s (retention)", self.channel, removed)
        return removed

    def resign_older(self) -> list[int]:
        """Re-sign, with the current key, every version that an older trusted key signed (a
        key rotation retires the old key on the edges, and they could no longer run those
        versions: a rollback to one must still work). The weights and their sha256 stay."""
        current = key_id(self._key.public_key())
        resigned = []
        with self._lock:
            for version in self.versions():
                manifest = self.manifest(version)
                if manifest.signature is None or _signer(manifest.signature) == current:
                    continue
                try:
                    self.verify(version)  # an older key's signature must hold to be vouched for
                except RegistryOpError as err:
                    _log.warning("%s: not re-signing version %d: %s", self.channel, version, err)
                    continue
                signed = sign_manifest(manifest, self._key)
                path = self.version_dir(version) / MANIFEST_FILE
                replace_file(path, signed.model_dump_json(indent=2).encode())
                self._manifests[version] = signed
                resigned.append(version)
        if resigned:
            _log.warning(
                "%s: re-signed versions %s (signed by an older key) with key %s",
                self.channel,
                resigned,
                current,
            )
        return resigned

    def summary(self, version: int) -> VersionSummary:
        manifest = self.manifest(version)
        parent = manifest.parent
        window = manifest.training.get("data_window")
        return VersionSummary(
            version=version,
            sha256=manifest.sha256,
            parent=int(parent) if parent is not None and parent.isdigit() else None,
            created_at=manifest.created_at,
            metrics=dict(manifest.metrics),
            data_window=dict(window) if isinstance(window, dict) else {},
            active=version == self.state.active,
        )

    def audit(self) -> list[AuditEntry]:
        return _read_audit(self.directory / AUDIT_FILE)

    # ------------------------------------------------------------ writing

    def seed(self, init_model: Path, *, by: str) -> int:
        """Version 1 (or the next number) from a weights directory, activated."""
        try:
            _, manifest = load_weights(init_model)
        except (OSError, WeightsError) as err:
            raise RegistryOpError(f"cannot seed {self.channel} from {init_model}: {err}") from err
        training = {
            **manifest.training,
            "registry_seed": {"from": str(init_model), "parent": manifest.parent},
        }
        base = manifest.model_copy(update={"training": training, "parent": None})
        version = self.add_version(init_model, base, DataWindow())
        self.activate(version, by=by, reason=f"seeded from {init_model}")
        return version

    def add_version(self, model_dir: Path, manifest: Manifest, window: DataWindow) -> int:
        """Store the weights of ``model_dir`` under ``manifest`` (signed here) as a new
        version, with their ONNX file where they have one; not activated."""
        weights = (Path(model_dir) / WEIGHTS_FILE).read_bytes()
        if hashlib.sha256(weights).hexdigest() != manifest.sha256:
            raise RegistryOpError(f"{model_dir}: weights do not match the manifest's sha256")
        onnx = self._export_onnx(manifest, weights)  # before the lock: it takes a second
        record = (
            None if onnx is None else OnnxFile(sha256=hashlib.sha256(onnx).hexdigest(), opset=OPSET)
        )
        with self._lock:
            version = self._state.next_version
            # Reserve the number first: after a crash below it is skipped, never reused.
            self._write_state(self._state.model_copy(update={"next_version": version + 1}))
            training = {
                **manifest.training,
                "registry": {"channel": self.channel, "version": version},
                "data_window": window.model_dump(mode="json"),
            }
            update = {"training": training, "onnx": record}
            signed = sign_manifest(manifest.model_copy(update=update), self._key)
            extra = {} if onnx is None else onnx_files(signed, onnx)
            manifest_bytes = signed.model_dump_json(indent=2).encode()
            self._write_version_dir(version, manifest_bytes, weights, extra)
            self._manifests[version] = signed
            _log.info(
                "%s: stored version %d (sha256 %s, %s)",
                self.channel,
                version,
                signed.sha256[:12],
                "no ONNX file" if onnx is None else f"ONNX file of {len(onnx)} bytes",
            )
            return version

    def _export_onnx(self, manifest: Manifest, weights: bytes) -> bytes | None:
        """The ONNX file of weights about to be stored, or None (logged: why not)."""
        if not exporter_available():
            _log.warning(
                "%s: versions carry no ONNX file: torch's exporter needs the onnx package "
                "(pip install 'rangeteach[onnx]')",
                self.channel,
            )
            return None
        try:
            network, _ = load_weights_bytes(manifest.model_dump_json().encode(), weights)
            return export_onnx(
                network, manifest.cutout.num_cutout_pts, num_scans=manifest.num_scans
            )
        except WeightsError as err:
            raise RegistryOpError(f"{self.channel}: weights that cannot be stored: {err}") from err
        except OnnxError as err:  # DR-SPAAM, DROW3 over T > 1 scans: no ONNX path
            _log.info("%s: the version carries no ONNX file: %s", self.channel, err)
            return None

    def activate(
        self,
        version: int,
        *,
        by: str,
        reason: str,
        action: AuditAction = "activate",
        replacing: int | None = None,
    ) -> AuditEntry | None:
        """Make ``version`` active through a new audited activation; None if it already is.

        With ``replacing``, only if that version is still the active one (ActiveChangedError
        otherwise): a round's candidate must not undo an operator's rollback meanwhile.
        """
        with self._lock:
            self.verify(version)
            current = self._state.active
            if replacing is not None and current != replacing:
                raise ActiveChangedError(
                    f"channel {self.channel}: version {current} became active while "
                    f"{version} was made from {replacing}"
                )
            if current == version:
                return None
            return self._record(action, current, version, None, by, reason)

    def rollback(self, version: int, *, by: str, reason: str) -> AuditEntry | None:
        return self.activate(version, by=by, reason=reason, action="rollback")

    def stage(
        self,
        version: int,
        robots: Collection[str],
        *,
        by: str,
        reason: str,
        replacing: int | None = None,
    ) -> AuditEntry | None:
        """Make ``version`` the one the canary ``robots`` run, replacing a staged version;
        None if it already is, on those robots.

        With ``replacing``, only if that version is still the active one (ActiveChangedError
        otherwise), as for ``activate``.
        """
        canaries = tuple(sorted({check_name(r, "robot") for r in robots}))
        if not canaries:
            raise RegistryOpError(f"channel {self.channel}: a staged version needs canaries")
        with self._lock:
            self.verify(version)
            current, staged = self._state.active, self._state.staged
            if replacing is not None and current != replacing:
                raise ActiveChangedError(
                    f"channel {self.channel}: version {current} became active while "
                    f"{version} was made from {replacing}"
                )
            if version == current:
                raise RegistryOpError(f"channel {self.channel}: version {version} is active")
            if staged is not None and (staged.version, staged.robots) == (version, canaries):
                return None
            if staged is not None:
                reason = f"{reason}; replaces staged version {staged.version}"
            return self._record("stage", current, version, None, by, reason, canaries)

    def promote(self, *, by: str, reason: str, version: int | None = None) -> AuditEntry:
        """The staged version becomes active for every robot (``version``: only if it is the
        staged one, StagedChangedError otherwise). RegistryOpError if none is staged."""
        with self._lock:
            staged = self._staged(version)
            self.verify(staged.version)
            return self._record("promote", self._state.active, staged.version, None, by, reason)

    def halt(
        self,
        *,
        by: str,
        reason: str,
        version: int | None = None,
        robots: Collection[str] = (),
    ) -> AuditEntry:
        """End the staged rollout and recall its canaries to the active version; ``robots``:
        the canaries whose failures halt it. ``version`` as for ``promote``."""
        with self._lock:
            staged = self._staged(version)
            failed = tuple(sorted(robots))
            return self._record("halt", staged.version, self.active(), None, by, reason, failed)

    def _staged(self, version: int | None) -> StagedRollout:
        staged = self._state.staged
        if staged is None and version is not None:
            raise StagedChangedError(f"channel {self.channel}: version {version} is not staged")
        if staged is None:
            raise RegistryOpError(f"channel {self.channel} has no staged version")
        if version is not None and version != staged.version:
            raise StagedChangedError(
                f"channel {self.channel}: version {version} is not staged "
                f"(version {staged.version} is)"
            )
        return staged

    def pin(self, robot: str, version: int, *, by: str, reason: str) -> AuditEntry | None:
        """``robot`` runs ``version`` whatever is active; None if it already was pinned so."""
        check_name(robot, "robot")
        with self._lock:
            self.verify(version)
            current = self._state.pins.get(robot)
            if current == version:
                return None
            return self._record("pin", current, version, robot, by, reason)

    def unpin(self, robot: str, *, by: str, reason: str) -> AuditEntry | None:
        """``robot`` follows the active version again; None if it was not pinned."""
        check_name(robot, "robot")
        with self._lock:
            current = self._state.pins.get(robot)
            if current is None:
                return None
            return self._record("unpin", current, self.active(), robot, by, reason)

    def mark_refused(
        self, version: int, sha256: str, *, robot: str, by: str, reason: str
    ) -> AuditEntry | None:
        """Note in the audit log that ``robot`` refused ``version`` (its probation failed,
        its weights or its first scan did, or it rolled the version back); None if that
        robot's refusal is already noted.

        A mark for the operator (``rangeteach models show``), never a change of what runs:
        the state, and so the announcement and its activation counter, stay as they are.
        The report is the robot's own (the service takes it only from a robot it trusts:
        ``common.wire.control.RobotTrust``), so it is trusted for nothing more than this.
        RegistryOpError if the channel has no such version.
        """
        check_name(robot, "robot")
        with self._lock:
            known = self.manifest(version).sha256
            if known != sha256:
                raise RegistryOpError(
                    f"channel {self.channel} version {version} has sha256 {known[:12]}, "
                    f"not {sha256[:12]}"
                )
            if any(
                e.action == "refused" and e.to_version == version and e.robot == robot
                for e in self.audit()
            ):
                return None
            entry = AuditEntry(
                activation=self._state.activation,  # not an activation: the counter stays
                stamp_ns=self._clock_ns(),
                by=by,
                action="refused",
                from_version=self._state.active,
                to_version=version,
                robot=robot,
                reason=reason,
            )
            _append_synced(self.directory / AUDIT_FILE, _audit_line(entry))
            _log.warning("%s: %s refused version %d: %s", self.channel, robot, version, reason)
            return entry

    def _record(
        self,
        action: AuditAction,
        from_version: int | None,
        to_version: int,
        robot: str | None,
        by: str,
        reason: str,
        robots: tuple[str, ...] = (),
    ) -> AuditEntry:
        entry = AuditEntry(
            activation=self._state.activation + 1,
            stamp_ns=self._clock_ns(),
            by=by,
            action=action,
            from_version=from_version,
            to_version=to_version,
            robot=robot,
            reason=reason,
            robots=robots,
        )
        _append_synced(self.directory / AUDIT_FILE, _audit_line(entry))
        self._write_state(apply_entry(self._state, entry))
        _log.info(
            "%s: %s %s -> %s%s by %s (%s)",
            self.channel,
            action,
            from_version,
            to_version,
            f" for {robot}" if robot else f" for {', '.join(robots)}" if robots else "",
            by,
            reason,
        )
        return entry

    # ------------------------------------------------------------ files

    def _recover(self) -> RegistryState:
        """state.json brought up to date with the audit log and the version directories,
        or rebuilt from the audit log where it is missing or damaged (see the module's
        docstring); RegistryOpError where the audit log itself is damaged."""
        path = self.directory / STATE_FILE
        audit = _repair_audit(self.directory / AUDIT_FILE)
        state = self._stored_state(path, audit)
        recovered = state
        for entry in audit:
            if entry.activation > recovered.activation:
                recovered = apply_entry(recovered, entry)
        if recovered.activation != state.activation:
            _log.warning(
                "%s: applied the audited changes %d to %d, which state.json did not hold "
                "(a crash between an audit append and the state's replacement, or a rebuild)",
                self.channel,
                state.activation + 1,
                recovered.activation,
            )
        numbered = [e.to_version for e in audit]
        highest = max(self.versions() + self._discard_partial_versions() + numbered, default=0)
        if highest >= recovered.next_version:
            recovered = recovered.model_copy(update={"next_version": highest + 1})
        if recovered != state or not path.exists():
            self._write_state(recovered)
        return recovered

    def _stored_state(self, path: Path, audit: Sequence[AuditEntry]) -> RegistryState:
        """``state.json`` as stored; an empty state to rebuild from the audit log where it
        is missing or damaged (then logged as an error, and a damaged one kept aside)."""
        try:
            return RegistryState.model_validate_json(path.read_bytes())
        except FileNotFoundError:
            if audit or self.versions():
                _log.error(
                    "%s: %s is missing: rebuilding the registry state from the %d entries of %s",
                    self.channel,
                    path,
                    len(audit),
                    AUDIT_FILE,
                )
        except ValidationError as err:
            kept = path.with_name(CORRUPT_STATE_FILE)
            os.replace(path, kept)
            _log.error(
                "%s: %s is not a registry state (%s): rebuilding it from the %d entries of "
                "%s; the damaged file is kept as %s",
                self.channel,
                path,
                _first_error(err),
                len(audit),
                AUDIT_FILE,
                kept,
            )
        return RegistryState()

    def _discard_partial_versions(self) -> list[int]:
        """Remove versions a crash left half-written; their numbers."""
        numbers = []
        for p in self._versions_dir.iterdir():
            match = _TMP_DIR.fullmatch(p.name)
            if match:
                _log.warning("%s: removing %s, left by a crash while writing it", self.channel, p)
                shutil.rmtree(p)
                numbers.append(int(match.group(1)))
        return numbers

    def _write_state(self, state: RegistryState) -> None:
        replace_file(self.directory / STATE_FILE, state.model_dump_json(indent=2).encode())
        self._state = state

    def _write_version_dir(
        self, version: int, manifest: bytes, weights: bytes, extra: Mapping[str, bytes]
    ) -> None:
        """Every file (``extra`` by name) in a temporary directory, then one rename: a
        version is whole or absent."""
        tmp = self._versions_dir / f".tmp-{version_name(version)}"
        final = self._versions_dir / version_name(version)
        if final.exists():
            raise RegistryOpError(f"{final} exists although version {version} was never issued")
        shutil.rmtree(tmp, ignore_errors=True)
        replace_file(tmp / WEIGHTS_FILE, weights)
        for name, data in extra.items():
            replace_file(tmp / name, data)
        replace_file(tmp / MANIFEST_FILE, manifest)
        _fsync_directory(tmp)
        os.rename(tmp, final)
        _fsync_directory(self._versions_dir)


def _signer(signature: str) -> str | None:
    """The key id ``signature`` names; None if it is malformed (verification says why)."""
    try:
        return signer_of(signature)
    except SignatureError:
        return None


def _registry_stamp(manifest: Manifest) -> tuple[object, object]:
    stamp = manifest.training.get("registry")
    if not isinstance(stamp, dict):
        return (None, None)
    return (stamp.get("channel"), stamp.get("version"))


def _audit_line(entry: AuditEntry) -> bytes:
    # Without an empty ``robots``: the lines of every other action stay as a trainer of
    # before staged rollouts wrote (and reads) them.
    return _AUDIT.dump_json(entry, exclude_defaults=True) + b"\n"


def _append_synced(path: Path, line: bytes) -> None:
    with open(path, "ab") as f:
        f.write(line)
        f.flush()
        os.fsync(f.fileno())


def _read_audit(path: Path) -> list[AuditEntry]:
    """Every entry of the complete lines (a line being appended right now is not one yet);
    RegistryOpError if one is not an entry."""
    if not path.exists():
        return []
    data = path.read_bytes()
    complete = data[: data.rfind(b"\n") + 1]
    return [_audit_entry(path, number, line) for number, line in _numbered(complete)]


def _repair_audit(path: Path) -> list[AuditEntry]:
    """Every entry, once a torn last line (a crash mid-append, never applied) is cut off,
    loudly; RegistryOpError for any earlier line that is not an entry (real damage)."""
    if not path.exists():
        return []
    data = path.read_bytes()
    lines = _numbered(data)
    torn = bool(data) and (not data.endswith(b"\n") or _parse_audit(lines[-1][1]) is None)
    if torn:
        number, line = lines.pop()
        keep = len(data) - len(line) - (1 if data.endswith(b"\n") else 0)
        _log.error(
            "%s:%d: cutting a torn last line of %d bytes (a crash mid-append; its change "
            "was never applied): %r",
            path,
            number,
            len(data) - keep,
            line[:80],
        )
        with open(path, "r+b") as f:
            f.truncate(keep)
            os.fsync(f.fileno())
    return [_audit_entry(path, number, line) for number, line in lines]


def _numbered(data: bytes) -> list[tuple[int, bytes]]:
    """The lines of ``data`` (the last one may lack its newline), numbered from 1; split at
    newlines only, as they were appended (a torn line may hold any byte)."""
    lines = data.split(b"\n")
    if lines[-1] == b"":
        lines.pop()
    return list(enumerate(lines, 1))


def _parse_audit(line: bytes) -> AuditEntry | None:
    try:
        return _AUDIT.validate_json(line)
    except ValidationError:
        return None


def _audit_entry(path: Path, number: int, line: bytes) -> AuditEntry:
    try:
        return _AUDIT.validate_json(line)
    except ValidationError as err:
        raise RegistryOpError(
            f"{path}:{number} is not an audit entry ({_first_error(err)}) and lines follow it: "
            "the audit log is damaged (a crash only ever tears the last line). Restore it from "
            f"a backup, or, to give up the history from there on, keep lines 1-{number - 1} "
            "and start the trainer again"
        ) from err


def _first_error(err: ValidationError) -> str:
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"])
    return f"{where}: {first['msg']}" if where else first["msg"]


class ModelRegistry:
    """Every channel a trainer serves, the operators' registry requests on them, and what the
    robots report: refusals (marked) and, for staged rollouts, their health."""

    def __init__(
        self,
        channels: Mapping[str, ChannelRegistry],
        trainer: str,
        *,
        rollouts: Mapping[str, RolloutConfig] | None = None,
        clock: Callable[[], float] = time.monotonic,
        announce_ttl_s: float = 300.0,
        key_rotations: Sequence[bytes] = (),
        key: Ed25519PrivateKey | None = None,
    ) -> None:
        self._channels = dict(channels)
        self.trainer = check_name(trainer, "trainer")
        self._rollouts = dict(rollouts or {})
        self._watch = FleetWatch(clock)
        self._announce_ttl_s = announce_ttl_s
        self._key_rotations = tuple(key_rotations)
        self._key = key  # the trainer's, as its channels sign with it

    @property
    def channels(self) -> list[str]:
        return sorted(self._channels)

    def channel(self, name: str) -> ChannelRegistry:
        registry = self._channels.get(name)  # one read: release() may swap the dict
        if registry is None:
            raise RegistryOpError(
                f"unknown channel {name!r}: this trainer serves {', '.join(self.channels)}"
            )
        return registry

    def release(self, channel: str) -> None:
        """Stop serving ``channel`` (another trainer owns it: trainer.ownership); its files
        stay on disk. A new dict, so that threads iterating the old one are unaffected."""
        self._channels = {name: r for name, r in self._channels.items() if name != channel}

    def rollout(self, channel: str) -> RolloutConfig:
        """The channel's staged rollout settings (off unless configured)."""
        return self._rollouts.get(channel, RolloutConfig())

    def announce(self, channel: str) -> Announce:
        return self.channel(channel).announce(self.trainer, ttl_s=self._announce_ttl_s)

    def sign(self, body: bytes) -> bytes:
        """``body`` signed with the trainer's key (an ack), as an encoded ``SignedMessage``."""
        if self._key is None:
            raise RegistryOpError("this registry was opened without the trainer's key")
        return sign_message(body, self._key)

    def signed_announce(self, channel: str) -> SignedMessage:
        """What goes on the wire: the announcement inside the trainer's signature."""
        return self.channel(channel).signed_announce(
            self.trainer, ttl_s=self._announce_ttl_s, chain=self._key_rotations
        )

    def followers(self, channel: str) -> set[str]:
        """Robots heard following ``channel`` (their events named it) since the start."""
        return self._watch.followers(channel)

    def note_alive(self, robot: str, alive: bool) -> None:
        """A robot's liveliness token appeared or went: a canary adds time only while up."""
        self._watch.set_alive(robot, alive)

    def note_event(self, event: ModelEvent) -> AuditEntry | None:
        """Hear a robot's event (for a staged version's health) and mark a refusal in its
        channel's audit log (``ChannelRegistry.mark_refused``); None for events that are not
        refusals and for a refusal already noted. RegistryOpError if a refusal names no
        channel or version this trainer has."""
        source = None if event.channel is None else self._channels.get(event.channel)
        self._watch.hear(event, source)
        if event.kind not in MARKED_EVENTS:
            return None
        if event.channel is None or event.version is None or event.sha256 is None:
            raise RegistryOpError(f"{event.kind} of {event.robot} names no channel and version")
        return self.channel(event.channel).mark_refused(
            event.version,
            event.sha256,
            robot=event.robot,
            by=f"robot {event.robot}",
            reason=f"{event.kind}: {event.reason}",
        )

    def review(self) -> list[tuple[str, AuditEntry]]:
        """Promote or halt each staged version whose canaries' health calls for it; the
        audited changes, by channel."""
        changes = []
        for name, registry in sorted(self._channels.items()):
            decision = self._watch.decision(name, registry, self.rollout(name))
            if decision is None:
                continue
            try:
                changes.append((name, self._apply(registry, decision)))
            except StagedChangedError:
                continue  # staged anew meanwhile: the next review judges the new one
            except RegistryOpError as err:
                _log.error(
                    "%s: cannot %s version %d: %s", name, decision.action, decision.version, err
                )
        return changes

    def _apply(self, registry: ChannelRegistry, decision: RolloutDecision) -> AuditEntry:
        by, version = self.trainer, decision.version
        if decision.action == "promote":
            try:
                return registry.promote(by=by, reason=decision.reason, version=version)
            except StagedChangedError:
                raise
            except RegistryOpError as err:
                # A version that can no longer be verified must not stay on the canaries.
                return registry.halt(by=by, reason=f"cannot promote: {err}", version=version)
        return registry.halt(by=by, reason=decision.reason, version=version, robots=decision.robots)

    def handle(
        self, channel: str, request: RegistryRequest, *, by: str
    ) -> tuple[RegistryReply, AuditEntry | None]:
        """Run an operator's request: the channel's state after it, and the audited change
        (None for queries and for requests that change nothing, like a repeated rollback).
        ``by``: who asked, as the caller established it (``common.wire.control``)."""
        registry = self.channel(channel)
        reason, version = request.reason, request.version
        staged_before = registry.staged
        changed: AuditEntry | None = None
        if request.op == "rollback" and version is not None:
            changed = registry.rollback(version, by=by, reason=reason)
        elif request.op == "pin" and version is not None and request.robot is not None:
            changed = registry.pin(request.robot, version, by=by, reason=reason)
        elif request.op == "unpin" and request.robot is not None:
            changed = registry.unpin(request.robot, by=by, reason=reason)
        elif request.op == "promote":
            changed = registry.promote(by=by, reason=reason, version=version)
        elif request.op == "halt":
            changed = registry.halt(by=by, reason=reason, version=version)
        manifest = None
        if request.op == "show" and version is not None:
            manifest = _json_manifest(registry.manifest(version))
        note = "" if changed is not None else _unchanged_note(request)
        if request.op == "rollback" and changed is not None and staged_before is not None:
            note = f"the staged rollout of version {staged_before.version} ended with it"
        return self.reply(channel, manifest=manifest, note=note), changed

    def reply(
        self, channel: str, *, manifest: dict[str, Any] | None = None, note: str = ""
    ) -> RegistryReply:
        registry = self.channel(channel)
        state = registry.state
        return RegistryReply(
            channel=channel,
            active=registry.active(),
            pins=dict(state.pins),
            versions=[registry.summary(v) for v in registry.versions()],
            audit=registry.audit()[-AUDIT_REPLY_ENTRIES:],
            manifest=manifest,
            note=note,
            staged=self._watch.summary(channel, registry, self.rollout(channel)),
            trainer=self.trainer,
        )


def _unchanged_note(request: RegistryRequest) -> str:
    """What an operator should read when a request was already in effect."""
    if request.op == "rollback":
        return f"version {request.version} is already active"
    if request.op == "pin":
        return f"{request.robot} is already pinned to version {request.version}"
    if request.op == "unpin":
        return f"{request.robot} has no pin"
    return ""


def _json_manifest(manifest: Manifest) -> dict[str, Any]:
    return manifest.model_dump(mode="json")
