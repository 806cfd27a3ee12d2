"""Ed25519 signatures: keys, signing and verifying bytes, and weights manifests.

A signature reads ``ed25519:<key id>:<base64 of 64 bytes>``; the key id is the first 16 hex
digits of the sha256 of the raw public key, so a verifier names the key it does not trust.
``sign_bytes`` and ``verify_bytes`` sign and check exact bytes (the trainer's announcements,
an operator's registry requests: ``common.wire.control``).

A weights manifest carries its own signature: the manifest's sha256 covers the weights file
and the signature covers the manifest, so together they cover both. The signed bytes are
``signing_payload``: the manifest as canonical JSON (sorted keys, compact) with
``signature`` set to null, which is the same for a manifest and for that manifest parsed
back from its JSON. ``verify_manifest_bytes`` checks them on the received JSON before the
manifest is validated as one, so that nothing an attacker wrote reaches the manifest's
parser or the network's builder.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import os
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path

import orjson
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from common.atomicfile import write_new
from common.names import check_name
from common.perception.weights import Manifest, WeightsError, parse_manifest

SCHEME = "ed25519"
PRIVATE_SUFFIX = ".key"
PUBLIC_SUFFIX = ".pub"
_SIGNATURE_BYTES = 64


class SigningKeyError(ValueError):
    """A key file that cannot be used: unreadable, not an Ed25519 key, or too open."""


class SignatureError(ValueError):
    """Bytes whose signature does not hold: none, malformed, by an unknown key, or wrong."""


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
    write_new(private_path, private, 0o600)
    write_new(public_path, public, 0o644)
    return private_path, public_path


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
    return hashlib.sha256(raw_public_key(public_key)).hexdigest()[:16]


def trust_map(keys: Sequence[Ed25519PublicKey]) -> dict[str, Ed25519PublicKey]:
    """``{key id: key}``: how a verifier looks up the signer a signature names."""
    return {key_id(k): k for k in keys}


def raw_public_key(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def public_key_from_raw(raw: bytes) -> Ed25519PublicKey:
    """The key of 32 raw bytes; SignatureError for anything else."""
    if len(raw) != 32:
        raise SignatureError(f"a public key is 32 bytes, not {len(raw)}")
    return Ed25519PublicKey.from_public_bytes(raw)


def sign_bytes(payload: bytes, key: Ed25519PrivateKey) -> str:
    """``ed25519:<key id>:<base64>`` over exactly ``payload``."""
    signature = base64.b64encode(key.sign(payload)).decode("ascii")
    return f"{SCHEME}:{key_id(key.public_key())}:{signature}"


def signer_of(signature: str) -> str:
    """The key id a signature names (not yet a proof of anything); SignatureError if
    malformed."""
    return _parse_signature(signature)[1]


def verify_bytes(
    signature: str | None, payload: bytes, trusted: Mapping[str, Ed25519PublicKey]
) -> str:
    """The id of the trusted key that signed ``payload``; SignatureError saying why not."""
    if signature is None:
        raise SignatureError("unsigned")
    scheme, signer, raw = _parse_signature(signature)
    if scheme != SCHEME:
        raise SignatureError(f"bad signature: scheme {scheme!r} is not {SCHEME!r}")
    key = trusted.get(signer)
    if key is None:
        raise SignatureError(f"signed by unknown key {signer} (trusted: {sorted(trusted)})")
    try:
        key.verify(raw, payload)
    except InvalidSignature:
        raise SignatureError(f"bad signature by key {signer}: changed after signing") from None
    return signer


def signing_payload(manifest: Manifest) -> bytes:
    """The bytes a signature covers: canonical JSON of the manifest with signature=None."""
    return _canonical_manifest(manifest.model_dump(mode="json"))


def _canonical_manifest(fields: dict[str, object]) -> bytes:
    fields = {**fields, "signature": None}
    return orjson.dumps(fields, option=orjson.OPT_SORT_KEYS)


def sign_manifest(manifest: Manifest, key: Ed25519PrivateKey) -> Manifest:
    """``manifest`` with ``signature`` set (any previous signature is replaced)."""
    return manifest.model_copy(update={"signature": sign_bytes(signing_payload(manifest), key)})


def verify_manifest(manifest: Manifest, trusted: Sequence[Ed25519PublicKey]) -> None:
    """Return if a trusted key signed ``manifest``; else WeightsError saying why not."""
    if manifest.signature is None:
        raise WeightsError("unsigned manifest: the edge accepts only signed weights")
    try:
        verify_bytes(manifest.signature, signing_payload(manifest), trust_map(trusted))
    except SignatureError as err:
        raise WeightsError(f"manifest: {err}") from None


def verify_manifest_bytes(data: bytes, trusted: Sequence[Ed25519PublicKey]) -> Manifest:
    """The manifest of ``data`` (manifest.json as received) once a trusted key is known to
    have signed it; WeightsError otherwise. Only the JSON syntax is read before the
    signature is checked: the manifest's fields are validated after."""
    try:
        raw = orjson.loads(data)
    except orjson.JSONDecodeError as err:
        raise WeightsError(f"manifest is not JSON: {err}") from None
    if not isinstance(raw, dict):
        raise WeightsError("manifest must be a JSON object")
    signature = raw.get("signature")
    if not isinstance(signature, str):
        raise WeightsError("unsigned manifest: the edge accepts only signed weights")
    try:
        verify_bytes(signature, _canonical_manifest(raw), trust_map(trusted))
    except SignatureError as err:
        raise WeightsError(f"manifest: {err}") from None
    return parse_manifest(data)  # its models forbid fields this release does not know


def _parse_signature(text: str) -> tuple[str, str, bytes]:
    parts = text.split(":")
    if len(parts) != 3:
        raise SignatureError("bad signature: expected 'ed25519:<key id>:<base64>'")
    try:
        signature = base64.b64decode(parts[2], validate=True)
    except (binascii.Error, ValueError):
        raise SignatureError("bad signature: not base64") from None
    if len(signature) != _SIGNATURE_BYTES:
        raise SignatureError(f"bad signature: {len(signature)} bytes, expected {_SIGNATURE_BYTES}")
    return parts[0], parts[1], signature


def _public_pem(key: Ed25519PublicKey) -> bytes:
    return key.public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
