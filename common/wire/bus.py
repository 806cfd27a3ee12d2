"""Opening Zenoh sessions and putting messages: the one place that knows Zenoh's knobs.

``ZenohSettings`` names a Zenoh JSON5 file (``deploy/zenoh-*.json5``) and the few fields a
deployment overrides (mutual TLS among them); ``open_session`` builds the config, opens the
session and logs who it is; ``router_config`` is a fleet router's whole config. ``put``
picks congestion control and priority by what is sent: sensor streams drop when the link
is full (only the newest scan matters), bulk data (keyframes, weights) blocks at low
priority so it never delays scans and is never silently lost.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field, StringConstraints

_log = logging.getLogger(__name__)

Mode = Literal["peer", "client", "router"]
# zenoh locators: tcp/127.0.0.1:7447, udp/[::1]:7447, tls/host:7447, ...
Endpoint = Annotated[str, StringConstraints(pattern=r"^[a-z0-9]+/\S+$")]


class TlsSettings(BaseModel):
    """Mutual TLS (``tls/`` endpoints): the site's CA and this party's certificate and key
    (``rangeteach pki``). Both ends prove who they are; a client also checks that the
    router's certificate names the host it connects to."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    root_ca: Path
    certificate: Path
    private_key: Path


class ZenohSettings(BaseModel):
    """How a service joins Zenoh: a JSON5 file, then these overrides (None = keep the file's)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    config_file: Path | None = None
    tls: TlsSettings | None = Field(default=None, description="mutual TLS for tls/ endpoints")
    mode: Mode | None = None
    connect: tuple[Endpoint, ...] = Field(default=(), description="e.g. tcp/127.0.0.1:7447")
    listen: tuple[Endpoint, ...] = ()
    multicast_scouting: bool | None = None
    gossip_scouting: bool | None = None
    shared_memory: bool | None = None


def zenoh_config(settings: ZenohSettings) -> zenoh.Config:
    """The zenoh.Config of ``settings``: the file (or Zenoh's defaults), then the overrides."""
    config = zenoh.Config() if settings.config_file is None else _read_config(settings.config_file)
    overrides: dict[str, object] = {
        "mode": settings.mode,
        "connect/endpoints": list(settings.connect) if settings.connect else None,
        "listen/endpoints": list(settings.listen) if settings.listen else None,
        "scouting/multicast/enabled": settings.multicast_scouting,
        "scouting/gossip/enabled": settings.gossip_scouting,
        "transport/shared_memory/enabled": settings.shared_memory,
    }
    if settings.tls is not None:
        for file in (settings.tls.root_ca, settings.tls.certificate, settings.tls.private_key):
            if not file.is_file():
                raise FileNotFoundError(f"TLS file {file} does not exist (rangeteach pki issue)")
        overrides["transport/link/tls"] = tls_section(settings.tls)
    for path, value in overrides.items():
        if value is not None:
            config.insert_json5(path, json.dumps(value))
    return config


def tls_section(tls: TlsSettings) -> dict[str, object]:
    """Zenoh's ``transport/link/tls``: the same certificate listens and connects."""
    return {
        "root_ca_certificate": str(tls.root_ca),
        "listen_certificate": str(tls.certificate),
        "listen_private_key": str(tls.private_key),
        "connect_certificate": str(tls.certificate),
        "connect_private_key": str(tls.private_key),
        "enable_mtls": True,
    }


def router_config(
    listen: Sequence[str],
    tls: TlsSettings,
    access_control: Mapping[str, object],
    connect: Sequence[str] = (),
) -> dict[str, object]:
    """A whole router config (``zenohd -c``): TLS only, mutual, no scouting, and the fleet's
    access control (``common.wire.acl``); ``connect``: the routers it links to (a site
    router's cloud router), which it retries in the background."""
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        **({"connect": {"endpoints": list(connect)}} if connect else {}),
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls_section(tls)}},
        "access_control": dict(access_control),
    }


def _read_config(path: Path) -> zenoh.Config:
    if not path.is_file():
        raise FileNotFoundError(f"zenoh config {path} does not exist")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as err:
        raise ValueError(f"invalid zenoh config {path}: {err}") from err


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """An open session (close it, or use it as a context manager); logs its identity."""
    config = zenoh_config(settings)
    session = zenoh.open(config)
    _log.info(
        "zenoh session open: mode=%s listen=%s connect=%s %s",
        _json_value(config, "mode") or "peer",
        _json_value(config, "listen/endpoints"),
        _json_value(config, "connect/endpoints"),
        session_identity(session),
    )
    return session


def _json_value(config: zenoh.Config, path: str) -> object:
    try:
        return json.loads(config.get_json(path))
    except (zenoh.ZError, ValueError):
        return None


def session_identity(session: zenoh.Session) -> dict[str, object]:
    """zid, connected routers and peers, and links, for start-up logs."""
    info = session.info
    return {
        "zid": str(info.zid()),
        "routers": [str(z) for z in info.routers_zid()],
        "peers": [str(z) for z in info.peers_zid()],
        "links": [f"{link.src}->{link.dst}" for link in info.links()],
    }


def encoding(name: str) -> zenoh.Encoding:
    """The zenoh.Encoding of a message's ``ENCODING`` string."""
    return zenoh.Encoding(name)


def put(
    session: zenoh.Session, key: str, payload: bytes, encoding_name: str, *, bulk: bool = False
) -> None:
    """Put ``payload``: bulk=True blocks at DATA_LOW (keyframes, weights), else drops at DATA."""
    session.put(
        key,
        payload,
        encoding=encoding(encoding_name),
        congestion_control=zenoh.CongestionControl.BLOCK if bulk else zenoh.CongestionControl.DROP,
        priority=zenoh.Priority.DATA_LOW if bulk else zenoh.Priority.DATA,
    )
