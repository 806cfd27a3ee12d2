"""Joining a ROS 2 graph the way rmw_zenoh does, with a plain Zenoh session.

A ``RosNode`` is one ROS node's presence: its liveliness token (``ros2 node list``), one
token per publisher and subscription (``ros2 topic list``, RViz), and publishers that put
CDR with the attachment rmw_zenoh subscribers require (without it they drop the message).
Subscribing matches any type hash, so one subscription hears Humble (no hashes) and
Jazzy/Kilted (RIHS01) publishers alike. A *latched* endpoint (``/tf_static``, CameraInfo:
transient-local durability in ROS) is what rmw_zenoh makes of it: an advanced publisher
that caches its last message, and an advanced subscriber that asks late-found publishers
for theirs, so an edge that starts after the robot still gets the robot's static transforms.
"""

from __future__ import annotations

import secrets
import struct
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Self

import zenoh
import zenoh.ext

from common.data.ros.messages import RosTypes, dds_type_name
from common.wire import keys

ATTACHMENT = struct.Struct("<qqB")  # sequence number, source timestamp ns, gid length
GID_BYTES = 16
CDR_ENCODING = "application/cdr"
LATCHED_QOS = ":1:,1:,:,:,,"  # reliable, transient local, keep last 1 (a /tf_static)
LATCHED_HISTORY = 16  # messages a latched subscription asks each late publisher for


def attachment(seq: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """rmw_zenoh's per-message attachment (Humble >= 0.1.2, Jazzy >= 0.2.4, Kilted, Rolling)."""
    if len(gid) != GID_BYTES:
        raise ValueError(f"a publisher gid has {GID_BYTES} bytes, got {len(gid)}")
    return ATTACHMENT.pack(seq, source_timestamp_ns, GID_BYTES) + gid


def parse_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(seq, source timestamp ns, gid) of an attachment; ValueError when it is not one."""
    if len(data) != ATTACHMENT.size + GID_BYTES:
        raise ValueError(f"attachment of {len(data)} bytes, not {ATTACHMENT.size + GID_BYTES}")
    seq, stamp, gid_len = ATTACHMENT.unpack_from(data)
    if gid_len != GID_BYTES:
        raise ValueError(f"attachment gid length {gid_len}")
    return seq, stamp, data[ATTACHMENT.size :]


def with_timestamping(config: zenoh.Config) -> zenoh.Config:
    """``config`` with timestamping on, as rmw_zenoh's own configs have it: latched
    publishers cache their last message with its timestamp and cannot be declared without."""
    config.insert_json5("timestamping/enabled", "true")
    return config


class RosPublisher:
    """Puts one topic's messages (CDR, attachment, sequence from 1), newest-wins (DROP).

    ``latched``: the last message stays in the publisher's cache for late subscribers.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        msgtype: str,
        types: RosTypes,
        *,
        latched: bool = False,
    ) -> None:
        self.key = key
        self.msgtype = msgtype
        self._types = types
        options: dict[str, Any] = {
            "encoding": zenoh.Encoding(CDR_ENCODING),
            "congestion_control": zenoh.CongestionControl.DROP,
            "priority": zenoh.Priority.DATA,
        }
        self._publisher: zenoh.Publisher | zenoh.ext.AdvancedPublisher = (
            zenoh.ext.declare_advanced_publisher(
                session,
                key,
                cache=zenoh.ext.CacheConfig(max_samples=1),
                publisher_detection=True,
                **options,
            )
            if latched
            else session.declare_publisher(key, **options)
        )
        self._gid = secrets.token_bytes(GID_BYTES)
        self._seq = 0
        self._lock = threading.Lock()

    def publish(self, message: Any) -> None:
        self.put(self._types.encode(message, self.msgtype))

    def put(self, cdr: bytes) -> None:
        """Put already-encoded CDR bytes."""
        with self._lock:
            self._seq += 1
            seq = self._seq
        self._publisher.put(cdr, attachment=attachment(seq, time.time_ns(), self._gid))

    def undeclare(self) -> None:
        self._publisher.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh 1.10


class RosNode:
    """A ROS 2 node on ``session``: ``publisher`` and ``subscribe`` declare its endpoints.

    Close it (or use it as a context manager) to withdraw its tokens and endpoints.
    """

    def __init__(
        self,
        session: zenoh.Session,
        types: RosTypes,
        *,
        domain_id: int,
        namespace: str,
        name: str,
    ) -> None:
        self.types = types
        self.domain_id = domain_id
        self.namespace = namespace
        self.name = name
        self._session = session
        self._zid = str(session.zid())
        self._node_id = 0
        self._next_entity = 1
        self._declared: list[Any] = [
            session.liveliness().declare_token(
                keys.ros2_node_token(domain_id, self._zid, self._node_id, namespace, name)
            )
        ]

    def topic(self, topic: str) -> str:
        """The fully qualified name of ``topic`` in this node's namespace."""
        return keys.ros2_topic_name(self.namespace, topic)

    def publisher(self, topic: str, msgtype: str, *, latched: bool = False) -> RosPublisher:
        fq = self.topic(topic)
        type_hash = self.types.type_hash(msgtype)
        key = keys.ros2_topic(self.domain_id, fq, dds_type_name(msgtype), type_hash)
        publisher = RosPublisher(self._session, key, msgtype, self.types, latched=latched)
        self._declared.append(publisher)
        self._declare_endpoint(fq, msgtype, type_hash, publisher=True, latched=latched)
        return publisher

    def subscribe(
        self,
        topic: str,
        msgtype: str,
        callback: Callable[[zenoh.Sample], None],
        *,
        latched: bool = False,
    ) -> str:
        """Hear ``topic``'s ``msgtype`` messages of any type hash; the key expression used.

        ``callback`` runs on Zenoh's thread: it must only hand the sample on.
        """
        fq = self.topic(topic)
        key = keys.ros2_topic(self.domain_id, fq, dds_type_name(msgtype), "*")
        if latched:
            history = zenoh.ext.HistoryConfig(
                detect_late_publishers=True, max_samples=LATCHED_HISTORY
            )
            self._declared.append(
                zenoh.ext.declare_advanced_subscriber(self._session, key, callback, history=history)
            )
        else:
            self._declared.append(self._session.declare_subscriber(key, callback))
        type_hash = self.types.type_hash(msgtype)
        self._declare_endpoint(fq, msgtype, type_hash, publisher=False, latched=latched)
        return key

    def _declare_endpoint(
        self, fq_topic: str, msgtype: str, type_hash: str, *, publisher: bool, latched: bool
    ) -> None:
        token = keys.ros2_endpoint_token(
            self.domain_id,
            self._zid,
            self._node_id,
            self._next_entity,
            publisher=publisher,
            namespace=self.namespace,
            node=self.name,
            fq_topic=fq_topic,
            dds_type=dds_type_name(msgtype),
            type_hash=type_hash,
            qos=LATCHED_QOS if latched else keys.ROS2_DEFAULT_QOS,
        )
        self._next_entity += 1
        self._declared.append(self._session.liveliness().declare_token(token))

    def close(self) -> None:
        for declared in reversed(self._declared):
            declared.undeclare()
        self._declared = []

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
