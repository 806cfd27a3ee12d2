"""Zenoh over real sessions on 127.0.0.1 (scouting off): every message type, bulk data,
queries with errors, a client-to-router link, and the deploy configs."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.sim.scenarios import preset
from common.sim.simulation import simulate_frames
from common.wire import keys
from common.wire.bus import (
    ZenohSettings,
    encoding,
    open_session,
    put,
    session_identity,
    zenoh_config,
)
from common.wire.messages import (
    Announce,
    BoxesMsg,
    DetectionsMsg,
    FrameAck,
    Keyframe,
    ModelEvent,
    RegistryError,
    RegistryRequest,
    ScanMsg,
    WeightsBundle,
)
from tests.hermetic import ZenohLink, ZenohRouter, endpoint, free_port, hermetic, wait_until

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"
SHA = "c" * 64


class Inbox:
    """What a subscriber received: (key, encoding, payload), appended from the callback."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.samples: list[tuple[str, str, bytes]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self.samples.append(
                (str(sample.key_expr), str(sample.encoding), sample.payload.to_bytes())
            )

    def received_keys(self) -> list[str]:
        with self._lock:
            return [k for k, _, _ in self.samples]


@contextmanager
def sessions(*settings: ZenohSettings) -> Iterator[list[zenoh.Session]]:
    """Sessions opened in order, closed in reverse (an open one keeps the process alive)."""
    with ExitStack() as stack:
        yield [stack.enter_context(open_session(s)) for s in settings]


def until_delivered(sender: zenoh.Session, inbox: Inbox, key: str) -> bool:
    """Discovery takes a moment after a subscriber is declared: probe until one arrives."""

    def probe() -> bool:
        put(sender, key, b"probe", "text/plain")
        return key in inbox.received_keys()

    return wait_until(probe, 5.0)


def all_messages() -> list[tuple[str, object]]:
    p = preset("jrdb-like")
    frame = max(
        simulate_frames(p, seed=1, seconds=0.5), key=lambda f: sum(len(b.boxes) for b in f.boxes)
    )
    return [
        (keys.robot_scan("r1"), ScanMsg(frame.scan)),
        (keys.robot_boxes("r1", "pano"), BoxesMsg(frame.boxes[0])),
        (
            keys.robot_detections("r1"),
            DetectionsMsg("r1", 5, 2, np.ones((2, 2)), np.array([0.9, 0.3]), 7.0),
        ),
        (keys.robot_frames("r1"), Keyframe("r1", "boot1", 3, p.rig, frame)),
        (keys.robot_acks("r1"), FrameAck("r1", "boot1", (3,))),
        (keys.robot_events("r1"), ModelEvent("r1", 9, "activated", 2, SHA, "")),
        (keys.model_announce("c"), Announce("c", 2, SHA, {}, 1, 9, "gpu0")),
        (keys.model_weights("c", 2), WeightsBundle(b"{}", b"w" * 1000)),
    ]


def test_every_message_type_crosses_a_peer_link(zenoh_link: ZenohLink) -> None:
    inbox = Inbox()
    with sessions(zenoh_link.listener, zenoh_link.connector) as (listener, connector):
        listener.declare_subscriber("rt/**", inbox)
        assert until_delivered(connector, inbox, "rt/probe")
        messages = all_messages()
        for key, message in messages:
            bulk = isinstance(message, (Keyframe, WeightsBundle))
            put(connector, key, message.encode(), type(message).ENCODING, bulk=bulk)  # type: ignore[attr-defined]
        wanted = {key for key, _ in messages}
        assert wait_until(lambda: wanted <= set(inbox.received_keys()), 5.0)
    received = {k: (e, data) for k, e, data in inbox.samples}
    for key, message in messages:
        cls = type(message)
        got_encoding, data = received[key]
        assert got_encoding == cls.ENCODING  # type: ignore[attr-defined]
        assert data == message.encode()  # type: ignore[attr-defined]
        cls.decode(data)  # type: ignore[attr-defined]


def test_a_10_mb_bulk_put_arrives(zenoh_link: ZenohLink) -> None:
    inbox = Inbox()
    blob = WeightsBundle(b"{}", np.random.default_rng(0).bytes(10 * 1024 * 1024)).encode()
    with sessions(zenoh_link.listener, zenoh_link.connector) as (listener, connector):
        listener.declare_subscriber(keys.model_weights_all("c"), inbox)
        assert until_delivered(connector, inbox, keys.model_weights("c", 0))
        put(connector, keys.model_weights("c", 1), blob, WeightsBundle.ENCODING, bulk=True)
        assert wait_until(lambda: keys.model_weights("c", 1) in inbox.received_keys(), 10.0)
    assert inbox.samples[-1][2] == blob


def test_queries_get_replies_and_error_replies(zenoh_link: ZenohLink) -> None:
    bundle = WeightsBundle(b'{"m": 1}', b"weights")

    def serve(query: zenoh.Query) -> None:
        with query:
            version = keys.version_of(str(query.key_expr))
            if version == 1:
                query.reply(
                    str(query.key_expr), bundle.encode(), encoding=encoding(bundle.ENCODING)
                )
            else:
                error = RegistryError(f"unknown version {version}")
                query.reply_err(error.encode(), encoding=encoding(error.ENCODING))

    with sessions(zenoh_link.listener, zenoh_link.connector) as (trainer, edge):
        trainer.declare_queryable(keys.model_weights_all("c"), serve)

        def replies(version: int) -> list[zenoh.Reply]:
            return list(edge.get(keys.model_weights("c", version), timeout=3.0))

        assert wait_until(lambda: bool(replies(1)), 5.0)
        (ok,) = replies(1)
        assert ok.ok is not None
        assert WeightsBundle.decode(ok.ok.payload.to_bytes()) == bundle
        assert str(ok.ok.encoding) == WeightsBundle.ENCODING
        (err,) = replies(9)
        assert err.ok is None and err.err is not None
        assert RegistryError.decode(err.err.payload.to_bytes()).error == "unknown version 9"


def test_registry_parameters_survive_a_real_query(zenoh_link: ZenohLink) -> None:
    seen: list[RegistryRequest] = []
    request = RegistryRequest(op="rollback", version=2, reason="a=b & c%; ops")

    def serve(query: zenoh.Query) -> None:
        with query:
            seen.append(RegistryRequest.from_parameters_text(str(query.parameters)))
            query.reply(str(query.key_expr), b"ok")

    with sessions(zenoh_link.listener, zenoh_link.connector) as (trainer, operator):
        trainer.declare_queryable(keys.ALL_REGISTRIES, serve)
        selector = f"{keys.model_registry('site-a')}?{request.to_parameters()}"
        assert wait_until(lambda: bool(list(operator.get(selector, timeout=3.0))), 5.0)
    assert seen[0] == request


def test_clients_reach_each_other_through_a_router(zenoh_router: ZenohRouter) -> None:
    inbox = Inbox()
    a, b = zenoh_router.clients
    with sessions(zenoh_router.router, a, b) as (router, edge, trainer):
        assert session_identity(edge)["routers"] == [str(router.zid())]
        trainer.declare_subscriber(keys.ALL_FRAMES, inbox)
        assert until_delivered(edge, inbox, keys.robot_frames("r9"))
        assert session_identity(router)["peers"] == []


def test_both_deploy_configs_load_and_open() -> None:
    peer_file = DEPLOY / "zenoh-peer-loopback.json5"
    client_file = DEPLOY / "zenoh-client.json5"
    assert zenoh_config(ZenohSettings(config_file=peer_file)).get_json("mode") == '"peer"'
    client = zenoh_config(ZenohSettings(config_file=client_file))
    assert client.get_json("mode") == '"client"'
    assert "ROUTER_HOST" in client.get_json("connect/endpoints")
    port = endpoint(free_port())
    router = hermetic("router", listen=(port,))
    listener = ZenohSettings(config_file=peer_file, listen=(port,))
    with sessions(listener) as (peer,):
        assert session_identity(peer)["zid"] == str(peer.zid())
    with sessions(router, ZenohSettings(config_file=client_file, connect=(port,))) as (r, c):
        assert session_identity(c)["routers"] == [str(r.zid())]


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="connect"):
        ZenohSettings.model_validate({"connect": ["127.0.0.1:7447"]})
    with pytest.raises(ValueError, match="extra"):
        ZenohSettings.model_validate({"moed": "peer"})
    with pytest.raises(FileNotFoundError):
        zenoh_config(ZenohSettings(config_file=DEPLOY / "missing.json5"))


def test_a_taken_port_fails_to_open(zenoh_link: ZenohLink) -> None:
    with sessions(zenoh_link.listener), pytest.raises(zenoh.ZError):
        open_session(zenoh_link.listener)
