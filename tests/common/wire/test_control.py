"""The signed control plane's checks, each shown to refuse its bad case: operators' requests
(``RequestGuard``), trainer announcements and key rotations (``TrainerTrust``), manifests
verified before they are parsed (``tests/edge/test_control.py``: the edge against them over
Zenoh)."""

from __future__ import annotations

import base64
import dataclasses

import orjson
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from common.perception.weights import WeightsError
from common.wire.control import (
    AuthError,
    OperatorKey,
    RequestGuard,
    TrainerTrust,
    check_rotation_chain,
    sign_announce,
    sign_request,
    sign_rotation,
)
from common.wire.messages import Announce, KeyRotation, RegistryRequest, SignedMessage
from common.wire.signing import key_id, raw_public_key, sign_bytes, verify_manifest_bytes
from tests.edge.tiny_models import tiny_model

SECOND = 10**9
T0 = 1_800_000_000 * SECOND


class Clock:
    def __init__(self) -> None:
        self.now = T0

    def __call__(self) -> int:
        return self.now


def keys(n: int) -> list[Ed25519PrivateKey]:
    return [Ed25519PrivateKey.generate() for _ in range(n)]


def test_the_guard_names_the_signer_and_refuses_every_other_request() -> None:
    alice, mallory = keys(2)
    clock = Clock()
    operators = {key_id(alice.public_key()): OperatorKey("alice", alice.public_key())}
    guard = RequestGuard(operators, max_age_s=60.0, clock_ns=clock, max_nonces=3)
    request = RegistryRequest(op="pin", version=1, robot="r1", reason="trial")
    clock.now += SECOND
    signed = sign_request(request, "site-a", alice, stamp_ns=clock.now)
    assert guard.check(signed, "site-a") == f"alice ({key_id(alice.public_key())})"
    refusals = {
        "replayed": signed,
        "must be signed": request,
        "unknown key": sign_request(request, "site-a", mallory, stamp_ns=clock.now),
        "changed after signing": signed.model_copy(update={"robot": "r2"}),
        "stale": sign_request(request, "site-a", alice, stamp_ns=clock.now - 61 * SECOND),
        "before this trainer started": sign_request(request, "site-a", alice, stamp_ns=T0 - 1),
    }
    for reason, bad in refusals.items():
        with pytest.raises(AuthError, match=reason):
            guard.check(bad, "site-a")
    with pytest.raises(AuthError, match="changed after signing"):
        guard.check(sign_request(request, "site-b", alice, stamp_ns=clock.now), "site-a")
    # A request from the future beyond the window is as stale as one from the past.
    with pytest.raises(AuthError, match="stale"):
        future = sign_request(request, "site-a", alice, stamp_ns=clock.now + 61 * SECOND)
        guard.check(future, "site-a")
    # Nonces are bounded: a flood is refused, and forgotten once out of the window.
    for _ in range(2):
        guard.check(sign_request(request, "site-a", alice, stamp_ns=clock.now), "site-a")
    with pytest.raises(AuthError, match="more than 3 registry changes"):
        guard.check(sign_request(request, "site-a", alice, stamp_ns=clock.now), "site-a")
    clock.now += 120 * SECOND
    assert guard.check(sign_request(request, "site-a", alice, stamp_ns=clock.now), "site-a")
    with pytest.raises(AuthError, match="no operator keys"):
        RequestGuard({}, max_age_s=60.0).check(signed, "site-a")


def announce(activation: int = 3) -> Announce:
    return Announce("site-a", 2, "a" * 64, {}, activation, T0, "t1", expires_ns=T0 + SECOND)


def test_an_announcement_opens_only_with_a_trusted_key_and_a_rotation_hands_over() -> None:
    old, new, rogue = keys(3)
    trust = TrainerTrust([old.public_key()])
    assert trust.open_announce(sign_announce(announce(), old).encode()) == (announce(), False)
    with pytest.raises(AuthError, match="unknown key"):
        trust.open_announce(sign_announce(announce(), rogue).encode())
    message = sign_announce(announce(), old)
    tampered = dataclasses.replace(message, body=message.body.replace(b'"t1"', b'"t2"'))
    with pytest.raises(AuthError, match="changed after signing"):
        trust.open_announce(tampered.encode())
    # A rotation signed by a key it does not trust teaches it nothing.
    forged = sign_rotation(rogue, rogue.public_key())
    with pytest.raises(AuthError, match="unknown key"):
        trust.open_announce(sign_announce(announce(), rogue, [forged]).encode())
    # One the old key signed does: the new key counts from then on, the old one no more.
    handover = sign_rotation(old, new.public_key(), reason="rotated yearly")
    assert trust.open_announce(sign_announce(announce(), new, [handover]).encode())[1]
    assert [key_id(k) for k in trust.keys] == [key_id(new.public_key())]
    with pytest.raises(AuthError, match="unknown key"):
        trust.open_announce(sign_announce(announce(), old).encode())
    # Sent again with every announcement, the handover changes nothing more.
    assert not trust.open_announce(sign_announce(announce(), new, [handover]).encode())[1]
    # A restarted edge re-applies what it accepted.
    again = TrainerTrust([old.public_key()], trust.rotations)
    assert [key_id(k) for k in again.keys] == [key_id(new.public_key())]


def test_a_rotation_that_lies_about_its_old_key_is_refused() -> None:
    old, new, other = keys(3)
    record = KeyRotation(
        old_key=key_id(other.public_key()),  # not the key that signs it
        new_key=base64.b64encode(raw_public_key(new.public_key())).decode(),
        stamp_ns=T0,
    ).encode()
    relabelled = SignedMessage(record, sign_bytes(record, old)).encode()
    with pytest.raises(AuthError, match="signed by"):
        TrainerTrust([old.public_key()], [relabelled])


def test_a_trainer_refuses_a_rotation_chain_that_does_not_end_at_its_key() -> None:
    old, new, other = keys(3)
    chain = [sign_rotation(old, new.public_key())]
    check_rotation_chain(chain, [old.public_key()], new.public_key())
    with pytest.raises(AuthError, match="not at the signing key"):
        check_rotation_chain(chain, [old.public_key()], other.public_key())
    with pytest.raises(AuthError, match="not signed by a key of trusted_keys"):
        check_rotation_chain(chain, [other.public_key()], new.public_key())


def test_a_manifest_is_verified_before_it_is_parsed_and_its_network_is_bounded() -> None:
    key, rogue = keys(2)
    model = tiny_model(1, key)
    assert verify_manifest_bytes(model.manifest, [key.public_key()]).sha256 == model.sha256
    with pytest.raises(WeightsError, match="unknown key"):
        verify_manifest_bytes(model.manifest, [rogue.public_key()])
    with pytest.raises(WeightsError, match="not JSON"):
        verify_manifest_bytes(b"\xff{", [key.public_key()])
    with pytest.raises(WeightsError, match="unsigned"):
        verify_manifest_bytes(tiny_model(1, None).manifest, [key.public_key()])
    # A network of gigabytes, signed by the trainer's key, is still not built.
    fields = orjson.loads(model.manifest)
    fields["arch"] = {"arch": "dr_spaam", "embedding_length": 10**6}
    fields["signature"] = None
    payload = orjson.dumps(fields, option=orjson.OPT_SORT_KEYS)
    fields["signature"] = sign_bytes(payload, key)
    with pytest.raises(WeightsError, match="embedding_length"):
        verify_manifest_bytes(orjson.dumps(fields), [key.public_key()])
