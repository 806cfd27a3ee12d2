"""Ed25519 over the manifest: signed weights pass, anything changed or unsigned is refused."""

from __future__ import annotations

import base64
import hashlib
import stat
from pathlib import Path

import orjson
import pytest
import torch

from common.perception.models.checkpoints import ArchConfig
from common.perception.weights import (
    Manifest,
    ModelInfo,
    OnnxFile,
    WeightsError,
    load_weights_bytes,
    parse_manifest,
    verify_onnx,
    weights_to_bytes,
)
from common.wire.messages import WeightsBundle
from common.wire.signing import (
    SigningKeyError,
    generate_keypair,
    key_id,
    load_private_key,
    load_public_key,
    sign_manifest,
    signing_payload,
    verify_manifest,
    write_keypair,
)


@pytest.fixture(scope="module")
def payload() -> tuple[Manifest, bytes]:
    torch.manual_seed(0)
    info = ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw", metrics={"AP0.5": 0.5})
    manifest_bytes, weights = weights_to_bytes(info.arch.build(), info)
    return parse_manifest(manifest_bytes), weights


@pytest.fixture
def keys(tmp_path: Path) -> tuple[Path, Path]:
    return write_keypair(tmp_path / "keys", "trainer")


def test_signed_weights_verify_after_travelling(
    payload: tuple[Manifest, bytes], keys: tuple[Path, Path]
) -> None:
    manifest, weights = payload
    private, public = load_private_key(keys[0]), load_public_key(keys[1])
    signed = sign_manifest(manifest, private)
    assert signed.signature is not None
    assert signed.signature.startswith(f"ed25519:{key_id(public)}:")
    bundle = WeightsBundle.decode(
        WeightsBundle(signed.model_dump_json(indent=2).encode(), weights).encode()
    )
    received = parse_manifest(bundle.manifest)
    verify_manifest(received, [public])
    _, loaded = load_weights_bytes(bundle.manifest, bundle.weights)
    assert loaded == signed


def test_the_payload_is_stable_across_parse_and_dump(payload: tuple[Manifest, bytes]) -> None:
    manifest, _ = payload
    again = parse_manifest(manifest.model_dump_json().encode())
    assert signing_payload(again) == signing_payload(manifest)
    assert b'"signature":null' in signing_payload(manifest)


def test_a_changed_manifest_is_refused(
    payload: tuple[Manifest, bytes], keys: tuple[Path, Path]
) -> None:
    manifest, _ = payload
    signed = sign_manifest(manifest, load_private_key(keys[0]))
    public = load_public_key(keys[1])
    tampered = signed.model_copy(update={"metrics": {"AP0.5": 0.99}})
    with pytest.raises(WeightsError, match="bad signature"):
        verify_manifest(tampered, [public])


def test_replaced_weights_are_refused(
    payload: tuple[Manifest, bytes], keys: tuple[Path, Path]
) -> None:
    manifest, weights = payload
    signed = sign_manifest(manifest, load_private_key(keys[0]))
    public = load_public_key(keys[1])
    other = bytearray(weights)
    other[-1] ^= 0xFF
    with pytest.raises(WeightsError, match="sha256"):
        load_weights_bytes(signed.model_dump_json().encode(), bytes(other))
    # Pointing the manifest at the replaced weights breaks the signature instead.
    resha = signed.model_copy(update={"sha256": hashlib.sha256(other).hexdigest()})
    with pytest.raises(WeightsError, match="bad signature"):
        verify_manifest(resha, [public])


def test_a_manifest_signed_before_onnx_files_existed_still_verifies(
    payload: tuple[Manifest, bytes], keys: tuple[Path, Path]
) -> None:
    manifest, _ = payload
    private = load_private_key(keys[0])
    # What a trainer of before Manifest.onnx signed and stored: no "onnx" key at all.
    fields = manifest.model_dump(mode="json")
    assert "onnx" not in fields
    old_payload = orjson.dumps({**fields, "signature": None}, option=orjson.OPT_SORT_KEYS)
    signature = base64.b64encode(private.sign(old_payload)).decode()
    stored = {**fields, "signature": f"ed25519:{key_id(private.public_key())}:{signature}"}
    verify_manifest(parse_manifest(orjson.dumps(stored)), [load_public_key(keys[1])])


def test_the_signature_covers_the_onnx_file(
    payload: tuple[Manifest, bytes], keys: tuple[Path, Path]
) -> None:
    manifest, _ = payload
    onnx = b"an onnx file's bytes"
    record = OnnxFile(sha256=hashlib.sha256(onnx).hexdigest(), opset=17)
    signed = sign_manifest(manifest.model_copy(update={"onnx": record}), load_private_key(keys[0]))
    received = parse_manifest(signed.model_dump_json().encode())
    public = load_public_key(keys[1])
    verify_manifest(received, [public])
    verify_onnx(received, onnx)
    with pytest.raises(WeightsError, match="ONNX sha256"):
        verify_onnx(received, onnx + b"!")
    with pytest.raises(WeightsError, match="does not name"):
        verify_onnx(manifest, onnx)
    # Pointing the manifest at other ONNX bytes breaks the signature instead.
    other = OnnxFile(sha256=hashlib.sha256(b"other").hexdigest(), opset=17)
    with pytest.raises(WeightsError, match="bad signature"):
        verify_manifest(received.model_copy(update={"onnx": other}), [public])
    with pytest.raises(WeightsError, match="bad signature"):
        verify_manifest(received.model_copy(update={"onnx": None}), [public])


def test_unknown_keys_and_unsigned_manifests_are_refused(
    payload: tuple[Manifest, bytes], keys: tuple[Path, Path], tmp_path: Path
) -> None:
    manifest, _ = payload
    _, stranger_pub = write_keypair(tmp_path / "other", "stranger")
    stranger = load_public_key(stranger_pub)
    signed = sign_manifest(manifest, load_private_key(keys[0]))
    signer = key_id(load_public_key(keys[1]))
    with pytest.raises(WeightsError, match=f"signed by unknown key {signer}"):
        verify_manifest(signed, [stranger])
    with pytest.raises(WeightsError, match="unknown key"):
        verify_manifest(signed, [])
    with pytest.raises(WeightsError, match="unsigned"):
        verify_manifest(manifest, [stranger])


@pytest.mark.parametrize(
    "signature",
    ["garbage", "ed25519:abc", "rsa:0011223344556677:AAAA", "ed25519:00:!!!", "ed25519:00:AAAA"],
)
def test_malformed_signatures_are_bad_signatures(
    payload: tuple[Manifest, bytes], keys: tuple[Path, Path], signature: str
) -> None:
    manifest, _ = payload
    with pytest.raises(WeightsError, match="bad signature"):
        verify_manifest(
            manifest.model_copy(update={"signature": signature}), [load_public_key(keys[1])]
        )


def test_key_files_are_private_and_never_replaced(keys: tuple[Path, Path]) -> None:
    private, public = keys
    assert stat.S_IMODE(private.stat().st_mode) == 0o600
    assert public.read_bytes().startswith(b"-----BEGIN PUBLIC KEY-----")
    with pytest.raises(FileExistsError):
        write_keypair(private.parent, "trainer")
    private.chmod(0o644)
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_private_key(private)


def test_files_that_are_not_keys_are_refused(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pub"
    junk.write_bytes(b"not a key")
    junk.chmod(0o600)
    with pytest.raises(SigningKeyError):
        load_public_key(junk)
    with pytest.raises(SigningKeyError):
        load_private_key(junk)
    with pytest.raises(SigningKeyError):
        load_public_key(tmp_path / "missing.pub")
    private_pem, public_pem = generate_keypair()
    swapped = tmp_path / "swapped.pub"
    swapped.write_bytes(private_pem)
    with pytest.raises(SigningKeyError):
        load_public_key(swapped)
    assert public_pem.startswith(b"-----BEGIN PUBLIC KEY-----")
