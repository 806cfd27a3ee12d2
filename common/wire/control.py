"""The signed control plane: who may change what runs, and how a receiver knows it was them.

It holds in plain peer mode too, whatever the transport's TLS and access control do:

- **Operators** sign registry mutations (``sign_request``: Ed25519 over the channel, the
  request, a random nonce and the time). The trainer checks them with ``RequestGuard``
  against its allow-listed operator keys (``load_operator_keys``), refuses stale requests,
  replays and requests made before it started (it remembers nonces only since then), and
  writes the key that signed as the audit entry's ``by``.
- **The trainer** signs its announcements (``sign_announce``: a ``SignedMessage`` around the
  ``Announce``, which carries channel, activation counter and expiry). An edge opens them
  with ``TrainerTrust.open_announce``: the signature first, by a key it trusts, then the
  announcement. A new trainer key takes over through a ``KeyRotation`` signed by the old one
  (``sign_rotation``), which the trainer sends with every announcement; an edge that
  accepts it trusts the new key from then on and the old one no more.
"""

from __future__ import annotations

import base64
import binascii
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from common.wire.messages import (
    Announce,
    KeyRotation,
    MessageError,
    RegistryRequest,
    SignedMessage,
)
from common.wire.signing import (
    SignatureError,
    key_id,
    load_public_key,
    public_key_from_raw,
    raw_public_key,
    sign_bytes,
    signer_of,
    verify_bytes,
)

NANOS = 1_000_000_000
DEFAULT_MAX_NONCES = 4096


class AuthError(ValueError):
    """A request or announcement whose origin cannot be established: refused."""


# ---------------------------------------------------------------- operators' requests


@dataclass(frozen=True)
class OperatorKey:
    """An allow-listed operator: the name the audit log gives them and their public key."""

    name: str
    key: Ed25519PublicKey

    @property
    def id(self) -> str:
        return key_id(self.key)

    def describe(self) -> str:
        return f"{self.name} ({self.id})"


def load_operator_keys(paths: Iterable[Path]) -> dict[str, OperatorKey]:
    """``{key id: operator}`` from public key files; an operator is named by the file's stem
    (``keys/alice.pub`` is ``alice``)."""
    operators: dict[str, OperatorKey] = {}
    for path in paths:
        operator = OperatorKey(Path(path).stem, load_public_key(Path(path)))
        operators[operator.id] = operator
    return operators


def sign_request(
    request: RegistryRequest,
    channel: str,
    key: Ed25519PrivateKey,
    *,
    stamp_ns: int | None = None,
    nonce: str | None = None,
) -> RegistryRequest:
    """``request`` with a fresh nonce, the time and the operator's signature over both."""
    unsigned = request.model_copy(
        update={
            "nonce": nonce or secrets.token_hex(16),
            "stamp_ns": time.time_ns() if stamp_ns is None else stamp_ns,
            "signature": None,
        }
    )
    signature = sign_bytes(unsigned.signed_payload(channel), key)
    return unsigned.model_copy(update={"signature": signature})


class RequestGuard:
    """The trainer's check of operators' registry mutations (the module docstring)."""

    def __init__(
        self,
        operators: Mapping[str, OperatorKey],
        *,
        max_age_s: float,
        clock_ns: Callable[[], int] = time.time_ns,
        max_nonces: int = DEFAULT_MAX_NONCES,
    ) -> None:
        self._operators = dict(operators)
        self._keys = {key: operator.key for key, operator in operators.items()}
        self._max_age_ns = int(max_age_s * NANOS)
        self._clock_ns = clock_ns
        self._max_nonces = max_nonces
        # Nonces are remembered only from now on: a request stamped before cannot be told
        # from a replay of one this trainer answered before a restart.
        self._started_ns = clock_ns()
        self._nonces: OrderedDict[str, int] = OrderedDict()  # nonce -> stamp, oldest first
        self._lock = threading.Lock()

    def check(self, request: RegistryRequest, channel: str) -> str:
        """Who signed ``request`` (the audit's ``by``); AuthError saying why it is refused."""
        if not self._operators:
            raise AuthError(
                "this trainer accepts no registry changes: no operator keys are configured "
                "(operator_keys)"
            )
        if request.nonce is None or request.stamp_ns is None or request.signature is None:
            raise AuthError(
                f"op={request.op} changes the registry: it must be signed by an operator key "
                "(rangeteach models ... --key KEY)"
            )
        try:
            signer = verify_bytes(request.signature, request.signed_payload(channel), self._keys)
        except SignatureError as err:
            raise AuthError(f"operator signature: {err}") from None
        self._check_fresh(request.nonce, request.stamp_ns)
        return self._operators[signer].describe()

    def _check_fresh(self, nonce: str, stamp_ns: int) -> None:
        now = self._clock_ns()
        if abs(now - stamp_ns) > self._max_age_ns:
            raise AuthError(
                f"stale request: stamped {(now - stamp_ns) / NANOS:+.1f} s from the trainer's "
                f"clock, more than {self._max_age_ns / NANOS:g} s (clocks out of sync?)"
            )
        if stamp_ns < self._started_ns:
            raise AuthError("request stamped before this trainer started: sign it again")
        with self._lock:
            self._forget_older_than(now - self._max_age_ns)
            if nonce in self._nonces:
                raise AuthError(f"replayed request (nonce {nonce} was used)")
            if len(self._nonces) >= self._max_nonces:
                raise AuthError(
                    f"more than {self._max_nonces} registry changes within "
                    f"{self._max_age_ns / NANOS:g} s: refused, try again"
                )
            self._nonces[nonce] = stamp_ns

    def _forget_older_than(self, oldest_ns: int) -> None:
        # Stamps arrive nearly in order; an early one left behind a late one is dropped a
        # little later, which only keeps it refused for longer.
        while self._nonces and next(iter(self._nonces.values())) < oldest_ns:
            self._nonces.popitem(last=False)


# ---------------------------------------------------------------- trainer's announcements


def signed(body: bytes, key: Ed25519PrivateKey, chain: Sequence[bytes] = ()) -> SignedMessage:
    """``body`` with ``key``'s signature over exactly its bytes (and a rotation ``chain``)."""
    return SignedMessage(body, sign_bytes(body, key), tuple(chain))


def sign_announce(
    announce: Announce, key: Ed25519PrivateKey, chain: Sequence[bytes] = ()
) -> SignedMessage:
    """What the trainer puts on ``rt/models/{channel}/announce``."""
    return signed(announce.encode(), key, chain)


def sign_rotation(
    old: Ed25519PrivateKey, new: Ed25519PublicKey, *, stamp_ns: int | None = None, reason: str = ""
) -> bytes:
    """An encoded ``SignedMessage``: ``old`` hands over to ``new``."""
    rotation = KeyRotation(
        old_key=key_id(old.public_key()),
        new_key=base64.b64encode(raw_public_key(new)).decode("ascii"),
        stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
        reason=reason,
    )
    return signed(rotation.encode(), old).encode()


def _rotation_link(link: bytes, trusted: Mapping[str, Ed25519PublicKey]) -> KeyRotation | None:
    """The rotation ``link`` holds if a trusted key signed it, None if it names another key
    (a link this edge is past or never trusted); AuthError if it is forged or garbage."""
    try:
        message = SignedMessage.decode(link)
        signer = signer_of(message.signature)
        if signer not in trusted:
            return None
        verify_bytes(message.signature, message.body, trusted)
        rotation = KeyRotation.decode(message.body)
    except (MessageError, SignatureError) as err:
        raise AuthError(f"key rotation: {err}") from None
    if rotation.old_key != signer:
        raise AuthError(f"key rotation of {rotation.old_key} signed by {signer}")
    return rotation


class TrainerTrust:
    """The trainer keys an edge accepts: its configured ones, with every key rotation it
    accepted applied in order (each adds the new key and retires the old one)."""

    def __init__(self, configured: Sequence[Ed25519PublicKey], rotations: Iterable[bytes] = ()):
        self._keys: dict[str, Ed25519PublicKey] = {key_id(k): k for k in configured}
        self._retired: set[str] = set()
        self._accepted: list[bytes] = []
        for link in rotations:
            self._apply(link)

    @property
    def keys(self) -> tuple[Ed25519PublicKey, ...]:
        """The keys whose signatures count now (announcements and weights manifests)."""
        return tuple(self._current().values())

    @property
    def rotations(self) -> tuple[bytes, ...]:
        """The rotation links accepted, in order: what to keep across restarts."""
        return tuple(self._accepted)

    def open_announce(self, data: bytes) -> tuple[Announce, bool]:
        """The announcement in ``data`` once its signature is known to be a trusted key's,
        and whether its chain taught this edge a new key (to persist); AuthError or
        MessageError otherwise. Nothing signed is parsed before its signature holds."""
        message = SignedMessage.decode(data)
        learnt = False
        for link in message.chain:
            learnt = self._apply(link) or learnt
        try:
            verify_bytes(message.signature, message.body, self._current())
        except SignatureError as err:
            raise AuthError(f"announcement: {err}") from None
        return Announce.decode(message.body), learnt

    def _current(self) -> dict[str, Ed25519PublicKey]:
        return {i: k for i, k in self._keys.items() if i not in self._retired}

    def _apply(self, link: bytes) -> bool:
        """Accept ``link`` if a current key signed it; whether it changed the trust."""
        rotation = _rotation_link(link, self._current())
        if rotation is None:
            return False
        try:
            new = public_key_from_raw(base64.b64decode(rotation.new_key, validate=True))
        except (binascii.Error, ValueError, SignatureError) as err:
            raise AuthError(f"key rotation: bad new key: {err}") from None
        self._retired.add(rotation.old_key)
        self._keys[key_id(new)] = new
        self._accepted.append(link)
        return True


def check_rotation_chain(
    chain: Sequence[bytes], older: Sequence[Ed25519PublicKey], current: Ed25519PublicKey
) -> None:
    """Return if ``chain`` leads from one of the ``older`` keys to ``current``; AuthError
    (with what is wrong) if it does not, so that a trainer never sends a chain its edges
    would find useless."""
    if not chain:
        return
    trust = TrainerTrust(older, chain)
    if len(trust.rotations) != len(chain):
        raise AuthError(
            f"key_rotations: {len(chain) - len(trust.rotations)} of {len(chain)} rotations "
            "are not signed by a key of trusted_keys or of an earlier rotation"
        )
    if key_id(current) not in {key_id(k) for k in trust.keys}:
        raise AuthError(
            f"key_rotations end at {[key_id(k) for k in trust.keys]}, not at the signing "
            f"key {key_id(current)}"
        )


# ---------------------------------------------------------------- robots' messages and acks


def sign_message(body: bytes, key: Ed25519PrivateKey) -> bytes:
    """``body`` in an encoded ``SignedMessage`` of ``key``: a robot's keyframe or event, an
    ack."""
    return signed(body, key).encode()


def unsigned_body(payload: bytes) -> bytes:
    """The message of ``payload`` for a reader that only watches (an operator's console):
    the body of a ``SignedMessage`` unchecked, or ``payload`` itself. Never for deciding."""
    try:
        return SignedMessage.decode(payload).body
    except MessageError:
        return payload


def open_signed(payload: bytes, trusted: Mapping[str, Ed25519PublicKey]) -> bytes:
    """The body of ``payload`` once one of ``trusted`` is known to have signed it;
    MessageError (not a SignedMessage) or AuthError (not signed by one of them)."""
    message = SignedMessage.decode(payload)
    try:
        verify_bytes(message.signature, message.body, trusted)
    except SignatureError as err:
        raise AuthError(str(err)) from None
    return message.body


class RobotTrust:
    """Which robots' keyframes and events a trainer takes, and how it knows them: a robot
    with a key (``robot_keys``) signs each one; a robot the transport vouches for
    (``unsigned_robots``: the TLS router lets ``robot.R`` put only under its own keys, or
    ``*`` for any) may send them bare. Anyone else is refused."""

    def __init__(self, keys: Mapping[str, Ed25519PublicKey], unsigned: Sequence[str]) -> None:
        self._keys = {robot: {key_id(k): k} for robot, k in keys.items()}
        self._unsigned = frozenset(unsigned)

    @property
    def trusts_anyone(self) -> bool:
        return bool(self._keys) or bool(self._unsigned)

    def open(self, robot: str, payload: bytes) -> bytes:
        """The message ``robot`` sent in ``payload``; AuthError or MessageError if it is not
        established that ``robot`` sent it."""
        key = self._keys.get(robot)
        if key is not None:
            try:
                return open_signed(payload, key)
            except MessageError as err:
                raise AuthError(
                    f"robot {robot} signs its messages; this is not signed: {err}"
                ) from None

        if robot in self._unsigned or "*" in self._unsigned:
            return payload
        raise AuthError(f"robot {robot} is not trusted (robot_keys, unsigned_robots)")
