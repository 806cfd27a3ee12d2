"""``rangeteach models list|show|rollback|pin|unpin`` against a running trainer service."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from common.cli import main
from common.perception.weights import read_manifest
from common.wire import bus, keys
from common.wire.messages import Announce, SignedMessage
from common.wire.signing import key_id, load_public_key, write_keypair
from tests.hermetic import endpoint, free_port, hermetic, wait_until
from trainer.registry import DataWindow
from trainer.rounds import RoundConfig
from trainer.service import TrainerService
from trainer.service_config import TrainerServiceConfig

INIT_MODEL = Path(__file__).resolve().parents[3] / "models" / "drow3-drow-like" / "model"
CHANNEL = "lobby"


@dataclass
class Trainer:
    service: TrainerService
    connect: str
    keys: Path  # alice.key: an allow-listed operator; mallory.key: not


@pytest.fixture(scope="module")
def trainer(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Trainer]:
    """A trainer that never trains, with versions 1 (active) and 2."""
    data_dir = tmp_path_factory.mktemp("trainer")
    private, _ = write_keypair(data_dir / "keys", "trainer")
    assert main(["models", "new-key", "alice", "--dir", str(data_dir / "keys")]) == 0
    write_keypair(data_dir / "keys", "mallory")
    port = free_port()
    config = TrainerServiceConfig(
        name="t9",
        channels=(CHANNEL,),
        data_dir=data_dir,
        signing_key=private,
        operator_keys=(data_dir / "keys" / "alice.pub",),
        init_model=INIT_MODEL,
        zenoh=hermetic(listen=(endpoint(port),)),
        rounds=RoundConfig(min_new_frames=10**6, min_frames=10**6),
        announce_interval_s=0.3,
    )
    with TrainerService(config) as service:
        registry = service.registry.channel(CHANNEL)
        manifest = read_manifest(registry.version_dir(1)).model_copy(update={"parent": "1"})
        registry.add_version(registry.version_dir(1), manifest, DataWindow(robots=("r1",)))
        yield Trainer(service, endpoint(port), data_dir / "keys")


def unsigned(payload: bytes) -> Announce:
    return Announce.decode(SignedMessage.decode(payload).body)


def models(trainer: Trainer, *args: str) -> list[str]:
    return ["models", *args, "--channel", CHANNEL, "--connect", trainer.connect]


def test_list_shows_every_version_and_the_active_one(
    trainer: Trainer, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(models(trainer, "list")) == 0
    out = capsys.readouterr().out
    rows = [line.split() for line in out.splitlines() if line.strip()[:1].isdigit()]
    assert [(row[0], row[1]) for row in rows] == [("1", "*"), ("2", "1")]
    assert f"channel {CHANNEL}: active version 1 (trainer t9)" in out
    assert "audit" in out


def test_rollback_pin_and_unpin_change_what_is_announced(
    trainer: Trainer, capsys: pytest.CaptureFixture[str]
) -> None:
    heard: list[Announce] = []
    with bus.open_session(hermetic(connect=(trainer.connect,))) as session:
        session.declare_subscriber(
            keys.model_announce(CHANNEL),
            lambda s: heard.append(
                Announce.decode(SignedMessage.decode(s.payload.to_bytes()).body)
            ),
        )
        alice = ["--key", str(trainer.keys / "alice.key")]
        args = ["--version", "2", *alice, "--reason", "better at night"]
        assert main(models(trainer, "rollback", *args)) == 0
        assert "active version 2" in capsys.readouterr().out
        assert wait_until(lambda: bool(heard) and heard[-1].active == 2, 3.0)

        assert main(models(trainer, "pin", "--robot", "r7", "--version", "1", *alice)) == 0
        assert "pins: r7 -> 1" in capsys.readouterr().out
        assert wait_until(lambda: heard[-1].wanted("r7")[0] == 1, 3.0)
        assert main(models(trainer, "unpin", "--robot", "r7", *alice)) == 0
        assert wait_until(lambda: heard[-1].pins == {}, 3.0)
    audit = trainer.service.registry.channel(CHANNEL).audit()
    who = f"alice ({key_id(load_public_key(trainer.keys / 'alice.pub'))})"
    assert [(e.action, e.by, e.reason) for e in audit[-3:]] == [
        ("rollback", who, "better at night"),
        ("pin", who, ""),
        ("unpin", who, ""),
    ]


def test_show_json_holds_the_signed_manifest(
    trainer: Trainer, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*models(trainer, "show", "--version", "1"), "--json"]) == 0
    reply = json.loads(capsys.readouterr().out)
    assert reply["manifest"]["signature"].startswith("ed25519:")
    assert reply["manifest"]["training"]["registry"] == {"channel": CHANNEL, "version": 1}


def test_errors_are_clear_and_exit_non_zero(
    trainer: Trainer, capsys: pytest.CaptureFixture[str]
) -> None:
    alice = ["--key", str(trainer.keys / "alice.key")]
    assert main(models(trainer, "rollback", "--version", "7", *alice)) == 2
    assert "no version 7" in capsys.readouterr().err
    mallory = ["--key", str(trainer.keys / "mallory.key")]
    assert main(models(trainer, "rollback", "--version", "1", *mallory)) == 2
    assert "signed by unknown key" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a change without a key is not even sent
        main(models(trainer, "rollback", "--version", "1"))
    assert "--key" in capsys.readouterr().err
    wrong = ["models", "list", "--channel", "elsewhere", "--connect", trainer.connect]
    assert main(wrong) == 2  # only a channel's owner answers for it
    assert "no trainer answered on rt/models/elsewhere/registry" in capsys.readouterr().err
    nobody = ["models", "list", "--channel", CHANNEL, "--connect", endpoint(free_port())]
    assert main(nobody) == 2
    assert "cannot join zenoh" in capsys.readouterr().err
