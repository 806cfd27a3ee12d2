"""Ed25519 signatures over weights manifests: the trainer signs, the edge verifies.

The manifest's sha256 covers the weights file and the signature covers the manifest, so
together they cover both. The signed bytes are ``signing_payload``: the manifest as
canonical JSON (sorted keys, compact) with ``signature`` set to null, which is the same for
a manifest and for that manifest parsed back from its JSON. A signature reads
``ed25519:<key id>:<base64 of 64 bytes>``; the key id is the first 16 hex digits of the
sha256 of the raw public key, so a verifier names the key it does not trust.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import stat
from collections.abc import Sequence
from pathlib import Path

import orjson
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from common.names import check_name
from common.perception.weights import Manifest, WeightsError

SCHEME = "ed25519"
PRIVATE_SUFFIX = ".key"
PUBLIC_SUFFIX = ".pub"
_SIGNATURE_BYTES = 64


class SigningKeyError(ValueError):
    """A key file that cannot be used: unreadable, not an Ed25519 key, or too open."""


def generate_keypair() -> tuple[bytes, bytes]:
    """(private key PEM (PKCS8, unencrypted), public key PEM (SubjectPublicKeyInfo))."""
    key = Ed25519PrivateKey.generate()
    private = key.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    return private, _public_pem(key.public_key())


def write_keypair(directory: Path, name: str) -> tuple[Path, Path]:
    """Write ``NAME.key`` (mode 0600) and ``NAME.pub``; FileExistsError if either exists."""
    check_name(name, "key")
    directory = Path(directory)
    private_path = directory / f"{name}{PRIVATE_SUFFIX}"
    public_path = directory / f"{name}{PUBLIC_SUFFIX}"
    for path in (private_path, public_path):
        if path.exists():
            raise FileExistsError(f"{path} exists: refusing to replace a signing key")
    directory.mkdir(parents=True, exist_ok=True)
    private, public = generate_keypair()
    _write_new(private_path, private, 0o600)
    _write_new(public_path, public, 0o644)
    return private_path, public_path


def _write_new(path: Path, data: bytes, mode: int) -> None:
    # O_EXCL: never follow or replace an existing file; the mode applies from creation on.
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """The signing key at ``path``; SigningKeyError if it is not one or others can read it."""
    path = Path(path)
    mode = _stat(path).st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise SigningKeyError(
            f"{path} is accessible by group or others (mode {stat.S_IMODE(mode):o}): chmod 600"
        )
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError) as err:
        raise SigningKeyError(f"{path} is not an unencrypted PEM private key: {err}") from err
    if not isinstance(key, Ed25519PrivateKey):
        raise SigningKeyError(f"{path} holds a {type(key).__name__}, not an Ed25519 key")
    return key


def load_public_key(path: Path) -> Ed25519PublicKey:
    """A trusted verification key from its PEM file."""
    path = Path(path)
    _stat(path)
    try:
        key = serialization.load_pem_public_key(path.read_bytes())
    except (ValueError, TypeError) as err:
        raise SigningKeyError(f"{path} is not a PEM public key: {err}") from err
    if not isinstance(key, Ed25519PublicKey):
        raise SigningKeyError(f"{path} holds a {type(key).__name__}, not an Ed25519 key")
    return key


def _stat(path: Path) -> os.stat_result:
    try:
        return path.stat()
    except OSError as err:
        raise SigningKeyError(f"cannot read key file {path}: {err}") from err


def key_id(public_key: Ed25519PublicKey) -> str:
    """16 hex digits of sha256 over the raw 32-byte public key."""
    raw = public_key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def signing_payload(manifest: Manifest) -> bytes:
    """The bytes a signature covers: canonical JSON of the manifest with signature=None."""
    fields = manifest.model_dump(mode="json")
    fields["signature"] = None
    return orjson.dumps(fields, option=orjson.OPT_SORT_KEYS)


def sign_manifest(manifest: Manifest, key: Ed25519PrivateKey) -> Manifest:
    """``manifest`` with ``signature`` set (any previous signature is replaced)."""
    signature = base64.b64encode(key.sign(signing_payload(manifest))).decode("ascii")
    return manifest.model_copy(
        update={"signature": f"{SCHEME}:{key_id(key.public_key())}:{signature}"}
    )


def verify_manifest(manifest: Manifest, trusted: Sequence[Ed25519PublicKey]) -> None:
    """Return if a trusted key signed ``manifest``; else WeightsError saying why not."""
    if manifest.signature is None:
        raise WeightsError("unsigned manifest: the edge accepts only signed weights")
    scheme, signer, signature = _parse_signature(manifest.signature)
    if scheme != SCHEME:
        raise WeightsError(f"bad signature: scheme {scheme!r} is not {SCHEME!r}")
    keys = {key_id(k): k for k in trusted}
    if signer not in keys:
        raise WeightsError(f"signed by unknown key {signer} (trusted: {sorted(keys)})")
    try:
        keys[signer].verify(signature, signing_payload(manifest))
    except InvalidSignature:
        raise WeightsError(
            f"bad signature by key {signer}: the manifest was changed after signing"
        ) from None


def _parse_signature(text: str) -> tuple[str, str, bytes]:
    parts = text.split(":")
    if len(parts) != 3:
        raise WeightsError("bad signature: expected 'ed25519:<key id>:<base64>'")
    try:
        signature = base64.b64decode(parts[2], validate=True)
    except (binascii.Error, ValueError):
        raise WeightsError("bad signature: not base64") from None
    if len(signature) != _SIGNATURE_BYTES:
        raise WeightsError(f"bad signature: {len(signature)} bytes, expected {_SIGNATURE_BYTES}")
    return parts[0], parts[1], signature


def _public_pem(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
