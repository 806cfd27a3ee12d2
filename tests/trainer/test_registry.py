"""The model registry on disk: versions, activations, rollback, pins, staged rollouts, audit,
crash recovery; and the trainer's view of its channels, which promotes or halts a staged
rollout on what the canary robots report."""

from __future__ import annotations

import hashlib
import json
import logging
import sys
from pathlib import Path

import orjson
import pytest
import torch
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from pydantic import TypeAdapter

from common.perception.detector import load_model
from common.perception.models import ArchConfig
from common.perception.onnx_backend import ONNX_FILE, OPSET, read_onnx
from common.perception.weights import (
    MANIFEST_FILE,
    WEIGHTS_FILE,
    ModelInfo,
    parse_manifest,
    save_weights,
)
from common.wire.cli import format_reply
from common.wire.messages import AuditEntry, EventKind, ModelEvent, RegistryRequest
from common.wire.signing import verify_manifest
from tests.clock import ManualClock
from trainer.registry import (
    AUDIT_FILE,
    CORRUPT_STATE_FILE,
    STATE_FILE,
    ActiveChangedError,
    ChannelRegistry,
    DataWindow,
    ModelRegistry,
    RegistryOpError,
    RegistryState,
    StagedChangedError,
    version_name,
)
from trainer.rollout import RolloutConfig

CHANNEL = "site-a"


def make_model(directory: Path, seed: int) -> Path:
    """A freshly initialised small student in the project's format (the registry exports
    every version it stores to ONNX: a tenth of a second for it, a second for DROW3)."""
    torch.manual_seed(seed)
    arch = ArchConfig.of("student", width=4, context=4, stages=2)
    save_weights(directory, arch.build(), ModelInfo(arch=arch, beam_order="cw"))
    return directory


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    root = tmp_path_factory.mktemp("models")
    return [make_model(root / f"m{i}", seed=i) for i in range(3)]


@pytest.fixture
def key() -> Ed25519PrivateKey:
    return Ed25519PrivateKey.generate()


def open_registry(root: Path, key: Ed25519PrivateKey) -> ChannelRegistry:
    return ChannelRegistry(root, CHANNEL, key)


def add(registry: ChannelRegistry, model: Path, frames: int = 10) -> int:
    manifest = parse_manifest((model / MANIFEST_FILE).read_bytes())
    window = DataWindow(robots=("r1",), frames=frames, first_stamp_ns=1, last_stamp_ns=2)
    return registry.add_version(model, manifest.model_copy(update={"parent": "1"}), window)


@pytest.fixture
def seeded(tmp_path: Path, key: Ed25519PrivateKey, models: list[Path]) -> ChannelRegistry:
    registry = open_registry(tmp_path, key)
    registry.seed(models[0], by="trainer")
    return registry


def test_seed_is_version_one_active_signed_and_audited(
    seeded: ChannelRegistry, key: Ed25519PrivateKey
) -> None:
    assert seeded.versions() == [1]
    assert seeded.active() == 1
    manifest = seeded.verify(1)
    verify_manifest(manifest, [key.public_key()])
    assert manifest.training["registry"] == {"channel": CHANNEL, "version": 1}
    [entry] = seeded.audit()
    assert (entry.action, entry.from_version, entry.to_version, entry.activation) == (
        "activate",
        None,
        1,
        1,
    )


def test_versions_are_monotonic_across_restarts(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    assert add(seeded, models[1]) == 2
    reopened = open_registry(tmp_path, key)
    assert reopened.versions() == [1, 2]
    assert add(reopened, models[2]) == 3
    assert open_registry(tmp_path, key).state.next_version == 4


def test_a_number_is_never_reused_after_a_crash(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    state_path = seeded.directory / STATE_FILE
    before = state_path.read_bytes()
    assert add(seeded, models[1]) == 2
    # A state snapshot older than the versions on disk (written before the version) ...
    state_path.write_bytes(before)
    # ... and a version a crash left half-written.
    partial = seeded.directory / "versions" / f".tmp-{version_name(3)}"
    partial.mkdir()
    (partial / WEIGHTS_FILE).write_bytes(b"half")
    reopened = open_registry(tmp_path, key)
    assert not partial.exists()
    assert reopened.versions() == [1, 2]
    assert add(reopened, models[2]) == 4


def test_an_audited_change_lost_from_the_state_is_reapplied(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    add(seeded, models[1])
    # The crash came after the audit append and before state.json was replaced.
    entry = AuditEntry(
        activation=2,
        stamp_ns=5,
        by="alice",
        action="activate",
        from_version=1,
        to_version=2,
        robot=None,
        reason="r",
    )
    with open(seeded.directory / AUDIT_FILE, "ab") as f:
        f.write(TypeAdapter(AuditEntry).dump_json(entry) + b"\n")
        f.write(b'{"activation": 3, "stamp')  # and a torn line of a later append
    reopened = open_registry(tmp_path, key)
    assert reopened.active() == 2
    assert reopened.state.activation == 2
    assert [e.activation for e in reopened.audit()] == [1, 2]
    assert (seeded.directory / AUDIT_FILE).read_bytes().endswith(b"\n")


def history(seeded: ChannelRegistry, models: list[Path]) -> None:
    """Every kind of audited change, so that a rebuilt state must get each field right."""
    add(seeded, models[1])
    add(seeded, models[2])
    seeded.activate(2, by="trainer", reason="round")
    seeded.pin("r1", 1, by="bob", reason="trial")
    seeded.pin("r2", 3, by="bob", reason="trial")
    seeded.unpin("r2", by="bob", reason="done")
    seeded.rollback(1, by="alice", reason="misses children")
    seeded.mark_refused(2, seeded.sha256(2), robot="r4", by="robot r4", reason="fallback")
    seeded.stage(3, ["r3", "r4"], by="trainer", reason="round from 1: pass")
    seeded.halt(by="trainer", reason="r4 probation_refused", robots=["r4"])


@pytest.mark.parametrize(
    "damage",
    [b"", b"\x00" * 300, b'{"active": 2, "pins": {"r1"', b'{"active": "two"}', None],
    ids=["empty", "zeroed", "cut", "not-a-state", "missing"],
)
def test_a_damaged_or_missing_state_is_rebuilt_from_the_audit_log(
    tmp_path: Path,
    seeded: ChannelRegistry,
    key: Ed25519PrivateKey,
    models: list[Path],
    damage: bytes | None,
    caplog: pytest.LogCaptureFixture,
) -> None:
    history(seeded, models)
    want = seeded.state
    assert want.pins and want.recalled and want.active_by_operator  # what a rebuild must redo
    state_path = seeded.directory / STATE_FILE
    if damage is None:
        state_path.unlink()
    else:
        state_path.write_bytes(damage)
    with caplog.at_level(logging.ERROR, logger="trainer.registry"):
        reopened = open_registry(tmp_path, key)
    assert reopened.state == want
    assert RegistryState.model_validate_json(state_path.read_bytes()) == want
    [logged] = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert "rebuilding" in logged and "9 entries" in logged
    kept = seeded.directory / CORRUPT_STATE_FILE
    assert (kept.read_bytes() if kept.exists() else None) == damage
    assert add(reopened, models[0]) == 4  # the next number too


def test_a_new_channel_starts_without_a_rebuild(
    tmp_path: Path, key: Ed25519PrivateKey, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="trainer.registry"):
        registry = open_registry(tmp_path, key)
    assert registry.state == RegistryState() and caplog.records == []


@pytest.mark.parametrize("tear", ["half", "zeroed"])
def test_a_torn_last_audit_line_is_cut_and_its_change_never_happened(
    tmp_path: Path,
    seeded: ChannelRegistry,
    key: Ed25519PrivateKey,
    models: list[Path],
    tear: str,
    caplog: pytest.LogCaptureFixture,
) -> None:
    history(seeded, models)
    state_path, audit_path = seeded.directory / STATE_FILE, seeded.directory / AUDIT_FILE
    before = seeded.state, state_path.read_bytes(), audit_path.read_bytes()
    seeded.rollback(3, by="alice", reason="all on 3")
    # The crash came mid-append: state.json is the one before, the line is torn as a
    # filesystem leaves it (a prefix; or, with delayed allocation, the size but zeros).
    line = audit_path.read_bytes()[len(before[2]) :]
    torn = line[: len(line) // 2] if tear == "half" else b"\x00" * len(line)
    audit_path.write_bytes(before[2] + torn)
    state_path.write_bytes(before[1])
    with caplog.at_level(logging.ERROR, logger="trainer.registry"):
        reopened = open_registry(tmp_path, key)
    assert reopened.state == before[0]
    assert audit_path.read_bytes() == before[2]
    [logged] = [r.getMessage() for r in caplog.records if r.levelno == logging.ERROR]
    assert f"{AUDIT_FILE}:10: cutting a torn last line of {len(torn)} bytes" in logged
    again = reopened.rollback(3, by="alice", reason="again")
    assert again is not None and again.activation == 9  # and it appends on


def test_a_damaged_audit_line_before_the_last_is_an_error_that_keeps_the_log(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    history(seeded, models)
    audit_path = seeded.directory / AUDIT_FILE
    lines = audit_path.read_bytes().splitlines(keepends=True)
    lines[4] = b"\x00" * (len(lines[4]) - 1) + b"\n"  # a bad sector, not a crash
    audit_path.write_bytes(b"".join(lines))
    with pytest.raises(RegistryOpError, match=f"{AUDIT_FILE}:5 is not an audit entry") as err:
        open_registry(tmp_path, key)
    assert "keep lines 1-4" in str(err.value)
    assert audit_path.read_bytes() == b"".join(lines)  # nothing cut: history is the operator's


def test_rollback_is_a_new_audited_activation_and_idempotent(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    add(seeded, models[1])
    seeded.activate(2, by="trainer", reason="round")
    entry = seeded.rollback(1, by="alice", reason="worse in the lobby")
    assert entry is not None
    assert (entry.action, entry.from_version, entry.to_version, entry.by) == (
        "rollback",
        2,
        1,
        "alice",
    )
    assert seeded.active() == 1 and seeded.announce("t").by_operator
    assert seeded.rollback(1, by="alice", reason="again") is None
    history = seeded.audit()
    assert [e.action for e in history] == ["activate", "activate", "rollback"]
    assert [e.activation for e in history] == [1, 2, 3]
    assert seeded.announce("trainer").activation == 3
    add(seeded, models[2])
    seeded.activate(3, by="trainer", reason="a round")  # a round's version: not an operator's
    assert not seeded.announce("trainer").by_operator


def test_a_candidate_never_undoes_an_activation_made_while_it_trained(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    candidate = add(seeded, models[1])  # trained from version 1 ...
    add(seeded, models[2])
    seeded.rollback(3, by="alice", reason="")  # ... while an operator activated 3
    with pytest.raises(ActiveChangedError, match="version 3 became active"):
        seeded.activate(candidate, by="trainer", reason="round", replacing=1)
    assert seeded.active() == 3


def test_state_and_audit_files_are_whole_after_each_change(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    add(seeded, models[1])
    seeded.activate(2, by="t", reason="")
    seeded.pin("r1", 1, by="t", reason="")
    state = json.loads((seeded.directory / STATE_FILE).read_text())
    assert state == {
        "active": 2,
        "pins": {"r1": 1},
        "next_version": 3,
        "activation": 3,
        "active_by_operator": False,
        "staged": None,
        "recalled": [],
    }
    lines = (seeded.directory / AUDIT_FILE).read_bytes().splitlines()
    assert [orjson.loads(line)["action"] for line in lines] == ["activate", "activate", "pin"]
    leftovers = [p.name for p in seeded.directory.rglob("*") if p.name.startswith(".")]
    assert leftovers == []


def test_tampered_or_foreign_versions_are_refused(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    add(seeded, models[1])
    add(seeded, models[2])
    seeded.activate(3, by="t", reason="")
    weights = seeded.version_dir(1) / WEIGHTS_FILE
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    with pytest.raises(RegistryOpError, match="sha256"):
        seeded.rollback(1, by="alice", reason="")

    manifest_path = seeded.version_dir(2) / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    manifest["metrics"] = {"AP0.5": 0.99}
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(RegistryOpError, match="bad signature"):
        seeded.rollback(2, by="alice", reason="")

    other = ChannelRegistry(tmp_path / "other", CHANNEL, Ed25519PrivateKey.generate())
    other.seed(models[0], by="x")
    with pytest.raises(RegistryOpError, match="unknown key"):
        ChannelRegistry(tmp_path / "other", CHANNEL, key).verify(1)
    assert seeded.active() == 3
    assert [e.action for e in seeded.audit()] == ["activate", "activate"]


def test_a_version_carries_its_onnx_file_under_the_signature(seeded: ChannelRegistry) -> None:
    directory = seeded.version_dir(1)
    files = seeded.files(1)
    assert files.manifest.onnx is not None and files.onnx is not None
    assert files.onnx == (directory / ONNX_FILE).read_bytes()
    assert hashlib.sha256(files.onnx).hexdigest() == files.manifest.onnx.sha256
    assert files.manifest.onnx.opset == OPSET
    # A version directory is a model directory: precision onnx runs its file, checked
    # against its onnx.json and its signed manifest.
    assert read_onnx(directory, files.manifest) == files.onnx
    load_model(directory, precision="onnx")

    flipped = bytearray(files.onnx)
    flipped[len(flipped) // 2] ^= 0xFF
    (directory / ONNX_FILE).write_bytes(bytes(flipped))
    with pytest.raises(RegistryOpError, match="failed verification: ONNX sha256"):
        seeded.files(1)
    (directory / ONNX_FILE).unlink()
    with pytest.raises(RegistryOpError, match="failed verification"):
        seeded.files(1)


def test_dr_spaam_versions_and_trainers_without_the_onnx_extra_carry_no_onnx_file(
    seeded: ChannelRegistry,
    models: list[Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="trainer.registry")
    arch = ArchConfig.of("dr_spaam")
    dr_spaam = tmp_path / "dr-spaam"
    save_weights(dr_spaam, arch.build(), ModelInfo(arch=arch, beam_order="cw"))
    version = add(seeded, dr_spaam)
    assert seeded.files(version).onnx is None and seeded.manifest(version).onnx is None
    assert not (seeded.version_dir(version) / ONNX_FILE).exists()
    assert "DR-SPAAM has no ONNX path" in caplog.text
    drow3 = tmp_path / "drow3-over-two-scans"
    arch = ArchConfig.of("drow3")
    save_weights(drow3, arch.build(), ModelInfo(arch=arch, num_scans=2, beam_order="cw"))
    assert seeded.files(add(seeded, drow3)).onnx is None
    assert "DROW3 over num_scans 2 has no ONNX path" in caplog.text

    monkeypatch.setitem(sys.modules, "onnx", None)  # as if the extra were not installed
    version = add(seeded, models[1])
    assert seeded.files(version).onnx is None
    assert b'"onnx"' not in (seeded.version_dir(version) / MANIFEST_FILE).read_bytes()
    assert "versions carry no ONNX file" in caplog.text and "rangeteach[onnx]" in caplog.text


def test_pins_override_the_active_version_per_robot(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    add(seeded, models[1])
    seeded.activate(2, by="t", reason="")
    assert seeded.pin("r1", 1, by="bob", reason="trial") is not None
    assert seeded.pin("r1", 1, by="bob", reason="trial") is None
    announce = seeded.announce("trainer")
    assert announce.wanted("r1") == (1, seeded.manifest(1).sha256)
    assert announce.wanted("r2") == (2, seeded.manifest(2).sha256)
    entry = seeded.unpin("r1", by="bob", reason="done")
    assert entry is not None
    assert (entry.action, entry.from_version, entry.to_version, entry.robot) == (
        "unpin",
        1,
        2,
        "r1",
    )
    assert seeded.unpin("r1", by="bob", reason="") is None
    assert seeded.announce("trainer").pins == {}
    with pytest.raises(ValueError, match="robot"):
        seeded.pin("r/*", 1, by="bob", reason="")
    with pytest.raises(RegistryOpError, match="no version 9"):
        seeded.pin("r1", 9, by="bob", reason="")


def test_requests_reply_the_channel_state_or_a_clear_error(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    add(seeded, models[1], frames=42)
    registry = ModelRegistry({CHANNEL: seeded}, "trainer")
    reply, change = registry.handle(CHANNEL, RegistryRequest(op="list"), by="t")
    assert change is None
    assert [(v.version, v.active, v.parent) for v in reply.versions] == [
        (1, True, None),
        (2, False, 1),
    ]
    assert reply.versions[1].data_window["frames"] == 42
    reply, change = registry.handle(CHANNEL, RegistryRequest(op="rollback", version=2), by="al")
    assert change is not None and change.by == "al"
    assert reply.active == 2
    reply, _ = registry.handle(CHANNEL, RegistryRequest(op="show", version=1), by="t")
    assert reply.manifest is not None and reply.manifest["sha256"] == seeded.manifest(1).sha256
    with pytest.raises(RegistryOpError, match="unknown channel 'nope'"):
        registry.handle("nope", RegistryRequest(op="list"), by="t")
    with pytest.raises(RegistryOpError, match="no version 7"):
        registry.handle(CHANNEL, RegistryRequest(op="rollback", version=7), by="t")


def test_a_robots_refusal_is_a_mark_that_changes_nothing_that_runs(
    tmp_path: Path, seeded: ChannelRegistry, models: list[Path], key: Ed25519PrivateKey
) -> None:
    add(seeded, models[1])
    seeded.activate(2, by="trainer", reason="round")
    before, announced = seeded.state, seeded.announce("t")
    sha = seeded.manifest(2).sha256
    entry = seeded.mark_refused(2, sha, robot="r7", by="edge r7", reason="probation: -0.19")
    assert entry is not None
    assert (entry.action, entry.robot, entry.from_version, entry.to_version) == (
        "refused",
        "r7",
        2,
        2,
    )
    assert seeded.mark_refused(2, sha, robot="r7", by="edge r7", reason="again") is None
    assert seeded.mark_refused(2, sha, robot="r8", by="edge r8", reason="too") is not None
    after = seeded.announce("t")
    assert seeded.state == before and seeded.active() == 2
    assert (after.active, after.activation) == (announced.active, announced.activation)
    assert [e.action for e in seeded.audit()] == ["activate", "activate", "refused", "refused"]
    reopened = open_registry(tmp_path, key)  # recovery re-applies nothing for a mark
    assert reopened.state == before
    with pytest.raises(RegistryOpError, match="sha256"):
        seeded.mark_refused(2, "0" * 64, robot="r7", by="edge r7", reason="")
    with pytest.raises(RegistryOpError, match="no version 9"):
        seeded.mark_refused(9, sha, robot="r7", by="edge r7", reason="")
    # What the operator reads: the refusal under `models show`, and in the audit list.
    reply = ModelRegistry({CHANNEL: seeded}, "t").reply(CHANNEL)
    shown = format_reply(reply, "show", 2)
    assert "r7 refused version 2 (by edge r7): probation: -0.19" in shown
    assert "r8 refused version 2" in shown and "their own reports" in shown
    assert "refused" not in format_reply(reply, "show", 1)
    assert "r7 refused version 2" in format_reply(reply, "list")


# ---------------------------------------------------------------- staged rollouts


def test_a_staged_version_runs_on_its_canaries_until_it_is_promoted(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    add(seeded, models[1])
    add(seeded, models[2])
    sha = {v: seeded.sha256(v) for v in (1, 2, 3)}
    seeded.activate(2, by="trainer", reason="round")
    seeded.rollback(1, by="alice", reason="")  # the active version is an operator's choice
    entry = seeded.stage(2, ["r3", "r1"], by="trainer", reason="round from 1: pass")
    assert entry is not None
    assert (entry.action, entry.from_version, entry.to_version, entry.robots) == (
        "stage",
        1,
        2,
        ("r1", "r3"),
    )
    announce = seeded.announce("t")
    assert announce.activation == entry.activation == 4
    assert (announce.active, announce.wanted("r1"), announce.wanted("r2")) == (
        1,
        (2, sha[2]),
        (1, sha[1]),
    )
    assert not announce.without_probation("r1")  # a round's version: probation on r1
    assert seeded.stage(2, ["r1", "r3"], by="trainer", reason="again") is None
    newer = seeded.stage(3, ["r1"], by="trainer", reason="round from 1: pass")
    assert newer is not None and newer.reason.endswith("; replaces staged version 2")
    assert seeded.announce("t").wanted("r3") == (1, sha[1])  # no longer a canary
    with pytest.raises(StagedChangedError, match="version 2 is not staged"):
        seeded.promote(by="trainer", reason="", version=2)
    promoted = seeded.promote(by="trainer", reason="31.0 healthy robot-minutes", version=3)
    assert (promoted.action, promoted.from_version, promoted.to_version) == ("promote", 1, 3)
    assert promoted.activation == 6 and seeded.active() == 3 and seeded.staged is None
    announce = seeded.announce("t")
    assert announce.staged is None and not announce.by_operator  # a round's, for every robot
    with pytest.raises(RegistryOpError, match="no staged version"):
        seeded.promote(by="trainer", reason="")
    with pytest.raises(RegistryOpError, match="version 3 is active"):
        seeded.stage(3, ["r1"], by="trainer", reason="")
    # The audit log alone rebuilds it all.
    (seeded.directory / STATE_FILE).unlink()
    assert open_registry(tmp_path, key).state == seeded.state


def test_a_halt_recalls_the_canaries_and_survives_a_crash_before_the_state_is_written(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    add(seeded, models[1])
    seeded.stage(2, ["r1", "r2"], by="trainer", reason="round from 1: pass")
    staged_state = (seeded.directory / STATE_FILE).read_bytes()
    entry = seeded.halt(by="trainer", reason="r2 probation_refused", version=2, robots=["r2"])
    assert (entry.action, entry.from_version, entry.to_version, entry.robots) == (
        "halt",
        2,
        1,
        ("r2",),
    )
    announce = seeded.announce("t")
    assert announce.staged is None and announce.recalled == ("r1", "r2")
    assert announce.wanted("r1") == (1, seeded.sha256(1)) and announce.without_probation("r1")
    assert not announce.by_operator  # robots that are not canaries take nothing new
    # The crash came after the halt's audit append, before state.json was replaced.
    (seeded.directory / STATE_FILE).write_bytes(staged_state)
    reopened = open_registry(tmp_path, key)
    assert reopened.state == seeded.state and reopened.state.recalled == ("r1", "r2")
    reopened.stage(2, ["r3"], by="alice", reason="once more, elsewhere")
    assert not reopened.state.recalled


def test_a_rollback_ends_a_staged_rollout_and_a_pin_still_wins(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    add(seeded, models[1])
    add(seeded, models[2])
    seeded.stage(3, ["r1", "r2"], by="trainer", reason="round")
    seeded.pin("r2", 2, by="bob", reason="trial")
    announce = seeded.announce("t")
    assert announce.wanted("r2") == (2, seeded.sha256(2)) and announce.wanted("r1")[0] == 3
    registry = ModelRegistry({CHANNEL: seeded}, "t")
    request = RegistryRequest(op="rollback", version=2, reason="all on 2")
    reply, entry = registry.handle(CHANNEL, request, by="alice")
    assert entry is not None and reply.note == "the staged rollout of version 3 ended with it"
    assert reply.staged is None and seeded.staged is None
    announce = seeded.announce("t")
    assert announce.wanted("r1") == (2, seeded.sha256(2)) and announce.without_probation("r1")


def test_a_state_and_audit_log_of_before_staged_rollouts_still_load(
    tmp_path: Path, seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path]
) -> None:
    add(seeded, models[1])
    seeded.pin("r1", 2, by="bob", reason="trial")
    lines = (seeded.directory / AUDIT_FILE).read_bytes().splitlines()
    assert all("robots" not in orjson.loads(line) for line in lines)  # as they were written
    state_path = seeded.directory / STATE_FILE
    state = json.loads(state_path.read_text())
    del state["staged"], state["recalled"]  # as the previous release wrote it
    state_path.write_text(json.dumps(state))
    reopened = open_registry(tmp_path, key)
    assert reopened.state == seeded.state
    assert reopened.state.staged is None and reopened.state.recalled == ()


def report(
    registry: ModelRegistry, robot: str, kind: EventKind, version: int, sha256: str
) -> AuditEntry | None:
    event = ModelEvent(robot, 1, kind, version, sha256, "AP0.5 -0.2", channel=CHANNEL)
    return registry.note_event(event)


MINUTE = 60.0


def test_the_trainer_promotes_on_the_canaries_healthy_minutes_and_halts_on_their_failures(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    clock = ManualClock()
    rollout = RolloutConfig(canary_robots=("r1", "r2"), min_healthy_robot_minutes=30.0)
    registry = ModelRegistry({CHANNEL: seeded}, "t", rollouts={CHANNEL: rollout}, clock=clock)
    add(seeded, models[1])
    add(seeded, models[2])
    seeded.stage(2, ["r1", "r2"], by="t", reason="round from 1")
    for robot in ("r1", "r2", "r9"):
        registry.note_alive(robot, True)
    report(registry, "r1", "activated", 2, seeded.sha256(2))
    report(registry, "r9", "activated", 2, seeded.sha256(2))  # r9 is no canary of it
    clock.advance(20 * MINUTE)
    assert registry.review() == []
    report(registry, "r2", "activated", 2, seeded.sha256(2))
    clock.advance(5 * MINUTE)
    staged = registry.reply(CHANNEL).staged
    assert staged is not None and (staged.version, staged.robots, staged.running) == (
        2,
        ("r1", "r2"),
        ("r1", "r2"),
    )
    assert staged.healthy_robot_minutes == 30.0 and staged.failures == {}
    shown = format_reply(registry.reply(CHANNEL), "list")
    assert "staged: version 2 on canaries r1, r2 since" in shown
    assert (
        "30.0 of 30 healthy robot-minutes (running it now: r1, r2); 0 of 2 failed (halt at 1)"
        in shown
    )
    [(channel, promoted)] = registry.review()
    assert (channel, promoted.action, promoted.to_version, promoted.by) == (
        CHANNEL,
        "promote",
        2,
        "t",
    )
    assert promoted.reason == (
        "30.0 healthy robot-minutes on canaries r1, r2 (30 needed), 0 of 2 failed (halt at 1)"
    )
    assert seeded.active() == 2 and registry.reply(CHANNEL).staged is None

    seeded.stage(3, ["r1", "r2"], by="t", reason="round from 2")
    report(registry, "r2", "probation_refused", 3, seeded.sha256(3))  # marked in the audit
    # A trainer that restarts now remembers the refusal: it was marked in the audit log.
    restarted = ModelRegistry({CHANNEL: seeded}, "t", rollouts={CHANNEL: rollout}, clock=clock)
    [(_, halted)] = restarted.review()
    assert (halted.action, halted.from_version, halted.to_version, halted.robots) == (
        "halt",
        3,
        2,
        ("r2",),
    )
    assert halted.reason == ("1 of 2 canaries failed (halt at 1): r2 probation_refused: AP0.5 -0.2")
    assert seeded.announce("t").recalled == ("r1", "r2") and seeded.active() == 2
    assert registry.review() == []  # nothing staged any more
    shown = format_reply(registry.reply(CHANNEL), "list")
    assert "stage 1 -> 2 on canaries r1, r2 by t: round from 1" in shown
    assert "halt 3 -> 2 (failed on r2) by t: 1 of 2 canaries failed" in shown


def test_an_operator_promotes_or_halts_a_staged_rollout_by_request(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    registry = ModelRegistry({CHANNEL: seeded}, "t")
    with pytest.raises(RegistryOpError, match="no staged version"):
        registry.handle(CHANNEL, RegistryRequest(op="promote"), by="t")
    add(seeded, models[1])
    seeded.stage(2, ["r1"], by="t", reason="round from 1")
    with pytest.raises(StagedChangedError, match="version 3 is not staged"):
        registry.handle(CHANNEL, RegistryRequest(op="promote", version=3), by="t")
    halt = RegistryRequest(op="halt", reason="bumps into carts")
    reply, entry = registry.handle(CHANNEL, halt, by="alice")
    assert entry is not None and (entry.action, entry.by, entry.robots) == ("halt", "alice", ())
    assert reply.staged is None and reply.active == 1
    assert "halt 2 -> 1 by alice: bumps into carts" in format_reply(reply, "list")
    seeded.stage(2, ["r1"], by="t", reason="round from 1")
    reply, entry = registry.handle(CHANNEL, RegistryRequest(op="promote", version=2), by="bob")
    assert entry is not None and (entry.action, entry.by) == ("promote", "bob")
    assert reply.active == 2 and reply.staged is None


def test_after_a_key_rotation_older_versions_are_re_signed_and_unknown_ones_never_are(
    seeded: ChannelRegistry, key: Ed25519PrivateKey, models: list[Path], tmp_path: Path
) -> None:
    add(seeded, models[1])
    new = Ed25519PrivateKey.generate()
    # The old key is still trusted on this trainer: its versions are vouched for anew.
    rotated = ChannelRegistry(tmp_path, CHANNEL, new, trusted=[key.public_key()])
    assert rotated.resign_older() == [1, 2]
    for version in (1, 2):
        verify_manifest(rotated.verify(version), [new.public_key()])  # edges trust only it
        assert rotated.sha256(version) == seeded.sha256(version)  # the same weights
    assert rotated.resign_older() == []
    # A trainer that does not trust the signer re-signs nothing it cannot verify.
    stranger = ChannelRegistry(tmp_path, CHANNEL, Ed25519PrivateKey.generate())
    assert stranger.resign_older() == []
    with pytest.raises(RegistryOpError, match="failed verification"):
        stranger.verify(1)


def test_retention_keeps_the_newest_the_active_pinned_staged_and_last_known_good_versions(
    seeded: ChannelRegistry, models: list[Path]
) -> None:
    for _ in range(7):
        add(seeded, models[1])  # versions 2..8
    seeded.activate(3, by="t", reason="a round")
    seeded.activate(4, by="t", reason="a round")  # 3 is now the last known good
    seeded.pin("r1", 2, by="bob", reason="trial")
    seeded.stage(8, ["r2"], by="t", reason="round from 4")
    assert seeded.kept_versions(keep=1) == {2, 3, 4, 8}
    assert seeded.prune_versions(keep=1) == [1, 5, 6, 7]
    assert seeded.versions() == [2, 3, 4, 8]
    seeded.verify(3)  # a kept one is whole
    with pytest.raises(RegistryOpError, match="no version 5"):
        seeded.rollback(5, by="alice", reason="")
    assert [e.to_version for e in seeded.audit()][:1] == [1]  # history still names it
