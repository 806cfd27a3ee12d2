"""A site's PKI and a router's access control, over real mutual-TLS Zenoh on 127.0.0.1: each
party reaches what its certificate's role allows and nothing more, and a certificate of
another CA is not let in."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from common.cli import main
from common.wire import bus, keys
from common.wire.acl import access_control
from common.wire.bus import TlsSettings, ZenohSettings, router_config
from common.wire.pki import PkiError, certificate_name, init_ca, issue, party_files
from tests.hermetic import endpoint, free_port, wait_until

CHANNEL = "site"


@dataclass
class Heard:
    samples: list[tuple[str, bytes]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_sample(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes()))

    def has(self, key: str, payload: bytes | None = None) -> bool:
        with self.lock:
            return any(k == key and payload in (None, p) for k, p in self.samples)


@dataclass(frozen=True)
class Site:
    pki: Path
    tls_endpoint: str

    def settings(self, role: str, name: str, pki: Path | None = None) -> ZenohSettings:
        certificate, key = party_files(pki or self.pki, role, name)  # type: ignore[arg-type]
        return ZenohSettings(
            mode="client",
            connect=(self.tls_endpoint,),
            multicast_scouting=False,
            gossip_scouting=False,
            tls=TlsSettings(
                root_ca=(pki or self.pki) / "ca.pem", certificate=certificate, private_key=key
            ),
        )


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    pki = tmp_path_factory.mktemp("pki")
    assert main(["pki", "init", "--dir", str(pki), "--site", "test"]) == 0
    assert main(["pki", "issue", "--dir", str(pki), "router", "edge", "--host", "127.0.0.1"]) == 0
    for role, name in (("trainer", "gpu0"), ("robot", "r1"), ("robot", "r2"), ("operator", "al")):
        issue(pki, role, name)  # type: ignore[arg-type]
    tls_endpoint = endpoint(free_port()).replace("tcp/", "tls/")
    config = pki / "router.json5"
    assert (
        main(
            [
                "pki", "router-config", "--dir", str(pki), "--name", "edge",
                "--listen", tls_endpoint, "--robots", "r1", "r2", "--trainers", "gpu0",
                "--operators", "al", "--out", str(config),
            ]
        )
        == 0
    )  # fmt: skip
    with zenoh.open(zenoh.Config.from_file(str(config))):
        yield Site(pki, tls_endpoint)


def test_certificates_name_their_role_and_are_never_replaced(site: Site) -> None:
    assert certificate_name(party_files(site.pki, "robot", "r1")[0]) == "robot.r1"
    assert (site.pki / "ca.key").stat().st_mode & 0o077 == 0
    assert party_files(site.pki, "robot", "r1")[1].stat().st_mode & 0o077 == 0
    with pytest.raises(FileExistsError):
        issue(site.pki, "robot", "r1")
    with pytest.raises(FileExistsError):
        init_ca(site.pki, "again")
    with pytest.raises(PkiError, match="role"):
        issue(site.pki, "admin", "x")  # type: ignore[arg-type]
    with pytest.raises(PkiError, match="no usable CA"):
        issue(site.pki / "nowhere", "robot", "r9")


def test_each_party_reaches_what_its_role_allows_and_nothing_more(site: Site) -> None:
    trainer_heard, operator_heard, robot_heard = Heard(), Heard(), Heard()
    with (
        bus.open_session(site.settings("trainer", "gpu0")) as trainer,
        bus.open_session(site.settings("operator", "al")) as operator,
        bus.open_session(site.settings("robot", "r1")) as r1,
        bus.open_session(site.settings("robot", "r2")) as r2,
    ):
        trainer.declare_subscriber(keys.ALL_FRAMES, trainer_heard.on_sample)
        operator.declare_subscriber(keys.ALL_ANNOUNCES, operator_heard.on_sample)
        r1.declare_subscriber(keys.ALL_ANNOUNCES, robot_heard.on_sample)
        weights = keys.model_weights(CHANNEL, 1)
        trainer.declare_queryable(weights, lambda q: q.reply(weights, b"genuine"))
        registry = keys.model_registry(CHANNEL)
        trainer.declare_queryable(registry, lambda q: q.reply(registry, b"state"))
        # The rogue robot tries to serve weights and to speak for another robot and a trainer.
        r1.declare_queryable(weights, lambda q: q.reply(weights, b"rogue"))
        own, other = keys.robot_frames("r1"), keys.robot_frames("r2")
        announce = keys.model_announce(CHANNEL)

        def delivered() -> bool:
            r1.put(own, b"frame")
            r2.put(other, b"frame")
            trainer.put(announce, b"state")
            return trainer_heard.has(own) and trainer_heard.has(other) and robot_heard.has(announce)

        assert wait_until(delivered, 10.0)  # the allowed paths work
        r1.put(other, b"forged frame")
        r1.put(announce, b"forged announce")
        # The same session's later puts: once they are heard, so would the forged ones be.
        r1.put(own, b"after")
        trainer.put(announce, b"after")
        assert wait_until(lambda: trainer_heard.has(own, b"after"), 5.0)
        assert wait_until(lambda: operator_heard.has(announce, b"after"), 5.0)
        assert not trainer_heard.has(other, b"forged frame")  # r1 cannot speak for r2
        assert not operator_heard.has(announce, b"forged announce")  # nor for a trainer
        answers = [
            r.ok.payload.to_bytes()
            for r in operator.get(weights, consolidation=zenoh.ConsolidationMode.NONE)
            if r.ok is not None
        ]
        assert answers == [b"genuine"]  # the rogue's queryable never reached anyone
        assert [r.ok is not None for r in operator.get(registry)] == [True]
        assert list(r1.get(registry, timeout=2.0)) == []  # robots never reach the registry


def test_each_service_answers_status_on_its_own_key_and_only_operators_ask(site: Site) -> None:
    with (
        bus.open_session(site.settings("trainer", "gpu0")) as trainer,
        bus.open_session(site.settings("operator", "al")) as operator,
        bus.open_session(site.settings("robot", "r1")) as r1,
    ):
        mine, theirs = keys.status_robot("r1"), keys.status_trainer("gpu0")
        trainer.declare_queryable(theirs, lambda q: q.reply(theirs, b"trainer"))
        r1.declare_queryable(mine, lambda q: q.reply(mine, b"robot"))
        r1.declare_queryable(theirs, lambda q: q.reply(theirs, b"rogue"))  # speaks for gpu0

        def answers() -> list[tuple[str, bytes]]:
            replies = operator.get(
                keys.ALL_STATUS, consolidation=zenoh.ConsolidationMode.NONE, timeout=2.0
            )
            return sorted(
                (str(r.ok.key_expr), r.ok.payload.to_bytes()) for r in replies if r.ok is not None
            )

        assert wait_until(lambda: answers() == [(mine, b"robot"), (theirs, b"trainer")], 10.0)
        # A robot cannot ask: it hears only its own session's queryables, never the router's.
        heard = [r.ok.payload.to_bytes() for r in r1.get(keys.ALL_STATUS, timeout=2.0) if r.ok]
        assert sorted(heard) == [b"robot", b"rogue"]


def test_a_trainer_declares_its_own_channel_tokens_and_nobody_speaks_for_another(
    site: Site,
) -> None:
    with (
        bus.open_session(site.settings("trainer", "gpu0")) as trainer,
        bus.open_session(site.settings("operator", "al")) as operator,
        bus.open_session(site.settings("robot", "r1")) as r1,
    ):
        own = keys.channel_owner(CHANNEL, "gpu0")
        tokens = [  # kept: a token is undeclared when it is dropped
            trainer.liveliness().declare_token(keys.channel_owner("lobby", "gpu9")),  # another's
            r1.liveliness().declare_token(keys.channel_owner("lobby", "r1")),  # not a trainer
            trainer.liveliness().declare_token(own),
        ]

        def owners() -> list[str]:
            replies = operator.liveliness().get(keys.ALL_CHANNEL_OWNERS, timeout=2.0)
            return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)

        assert wait_until(lambda: own in owners(), 10.0)
        assert owners() == [own]  # declared before it, the others would be there too
        assert len(tokens) == 3


def test_a_certificate_of_another_ca_is_not_let_in(site: Site, tmp_path: Path) -> None:
    init_ca(tmp_path, "elsewhere")
    issue(tmp_path, "robot", "r1")
    with pytest.raises(zenoh.ZError), bus.open_session(site.settings("robot", "r1", pki=tmp_path)):
        pass
    assert json.dumps(access_control(["r1"], [], []))  # the rules are plain JSON


def test_the_deploy_tls_configs_are_what_the_commands_make_and_load() -> None:
    deploy = Path(__file__).resolve().parents[3] / "deploy"
    tls = TlsSettings(
        root_ca=Path("var/pki/ca.pem"),
        certificate=Path("var/pki/router.site-a.pem"),
        private_key=Path("var/pki/router.site-a.key"),
    )
    fleet = access_control(["r1", "r2"], ["gpu0"], ["alice"])
    expected = router_config(["tls/0.0.0.0:7447"], tls, fleet)
    assert json.loads((deploy / "zenoh-router-tls.json5").read_text()) == expected
    cloud_tls = TlsSettings(
        root_ca=Path("var/pki/ca.pem"),
        certificate=Path("var/pki/router.cloud.pem"),
        private_key=Path("var/pki/router.cloud.key"),
    )
    site_a = [("robot", "r1"), ("robot", "r2")]
    cloud = access_control([], ["gpu0"], ["alice"], {"site-a": site_a})  # type: ignore[dict-item]
    expected = router_config(["tls/0.0.0.0:7447"], cloud_tls, cloud)
    assert json.loads((deploy / "zenoh-router-cloud-tls.json5").read_text()) == expected
    client = zenoh.Config.from_file(str(deploy / "zenoh-client-tls.json5"))
    assert json.loads(client.get_json("transport/link/tls/enable_mtls")) is True
    assert "ROUTER_HOST" in client.get_json("connect/endpoints")


def router_json5(pki: Path, name: str, listen: str, *fleet: str) -> Path:
    """``rangeteach pki router-config`` for router ``name`` (its certificate issued here)."""
    issue(pki, "router", name, hosts=("127.0.0.1",))
    out = pki / f"{name}.json5"
    argv = ["pki", "router-config", "--dir", str(pki), "--name", name, "--listen", listen]
    assert main([*argv, *fleet, "--out", str(out)]) == 0
    return out


def test_a_site_router_links_to_a_cloud_router_that_lets_each_site_speak_for_its_robots(
    tmp_path: Path,
) -> None:
    pki = tmp_path / "pki"
    init_ca(pki, "fleet")
    for role, name in (("trainer", "gpu0"), ("robot", "r1"), ("router", "site-b")):
        issue(pki, role, name)  # type: ignore[arg-type]
    cloud_at, site_at = (endpoint(free_port()).replace("tcp/", "tls/") for _ in range(2))
    cloud = router_json5(
        pki, "cloud", cloud_at, "--trainers", "gpu0",
        "--via", "site-a=robot.r1", "--via", "site-b=robot.r3",
    )  # fmt: skip
    site_a = router_json5(
        pki, "site-a", site_at, "--robots", "r1",
        "--via", "cloud=trainer.gpu0", "--connect", cloud_at,
    )  # fmt: skip
    at_cloud, at_site = Site(pki, cloud_at), Site(pki, site_at)
    heard, robot_heard = Heard(), Heard()
    announce, weights = keys.model_announce(CHANNEL), keys.model_weights(CHANNEL, 1)
    own, other_site = keys.robot_frames("r1"), keys.robot_frames("r3")
    with (
        zenoh.open(zenoh.Config.from_file(str(cloud))),
        zenoh.open(zenoh.Config.from_file(str(site_a))),
        bus.open_session(at_cloud.settings("trainer", "gpu0")) as trainer,
        bus.open_session(at_site.settings("robot", "r1")) as r1,
        # A site router that went rogue, on the cloud router with its own certificate.
        bus.open_session(at_cloud.settings("router", "site-b")) as rogue,
    ):
        trainer.declare_subscriber(keys.ALL_FRAMES, heard.on_sample)
        trainer.declare_queryable(weights, lambda q: q.reply(weights, b"genuine"))
        r1.declare_subscriber(keys.ALL_ANNOUNCES, robot_heard.on_sample)

        def linked() -> bool:
            r1.put(own, b"frame")
            trainer.put(announce, b"state")
            rogue.put(other_site, b"its own robot's")
            return heard.has(own) and robot_heard.has(announce) and heard.has(other_site)

        assert wait_until(linked, 20.0)  # robot -> site -> cloud -> trainer, and back
        answers = [r.ok.payload.to_bytes() for r in r1.get(weights, timeout=5.0) if r.ok]
        assert answers == [b"genuine"]
        rogue.put(own, b"forged by site-b")  # site-b speaks for r3 only
        rogue.put(other_site, b"after")
        assert wait_until(lambda: heard.has(other_site, b"after"), 5.0)
        assert not heard.has(own, b"forged by site-b")
