"""``rangeteach status`` over real Zenoh on 127.0.0.1: a trainer service and an edge agent
behind a router answer it, the fleet table lists both, and a garbage or impostor reply is
named and left out."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from common.cli import main
from common.wire import bus, keys
from common.wire.messages import ServiceStatus
from edge.agent import EdgeAgent
from edge.config import EdgeConfig, LogConfig, SourceConfig
from edge.main import open_source
from tests.hermetic import ZenohRouter, wait_until
from tests.trainer.test_service import CHANNEL, make_config
from trainer.rounds import RoundConfig
from trainer.service import TrainerService


def status(
    router: ZenohRouter, capsys: pytest.CaptureFixture[str], *flags: str
) -> tuple[int, str, str]:
    code = main(["status", "--connect", router.router.listen[0], "--timeout", "5", *flags])
    out, err = capsys.readouterr()
    return code, out, err


def test_status_lists_every_live_service_and_names_bad_replies(
    tmp_path: Path, zenoh_router: ZenohRouter, capsys: pytest.CaptureFixture[str]
) -> None:
    client = zenoh_router.clients[0]
    never = RoundConfig(min_new_frames=10**6, min_frames=10**6)
    trainer_config = make_config(tmp_path / "trainer", 0, never).model_copy(
        update={"zenoh": client}
    )
    edge_config = EdgeConfig(
        robot="r1",
        channel=CHANNEL,
        source=SourceConfig(preset="budget-robot", seed=1),
        zenoh=client,
        cache_dir=tmp_path / "edge",
        trusted_keys=(trainer_config.key_path.with_suffix(".pub"),),
        log=LogConfig(directory=None),
        detector_duty=0.1,  # DROW3 on this CPU: leave the trainer and the test the rest
    )
    with (
        zenoh.open(bus.zenoh_config(zenoh_router.router)),
        TrainerService(trainer_config) as service,
        open_source(edge_config.source) as source,
        bus.open_session(edge_config.zenoh) as session,
        EdgeAgent(edge_config, session, source) as agent,
        bus.open_session(client) as rogue,
    ):
        assert wait_until(lambda: agent.stats().model_version == 1, 60), agent.stats()
        assert wait_until(lambda: service.readings().spooled.get("r1", 0) >= 1, 30)
        impostor = ServiceStatus("trainer", "t1", 1, 1.0, True).encode()
        rogue.declare_queryable(
            keys.status_robot("r2"), lambda q: q.reply(keys.status_robot("r2"), b"{garbage")
        )
        rogue.declare_queryable(
            keys.status_robot("r3"), lambda q: q.reply(keys.status_robot("r3"), impostor)
        )

        def both_answer() -> bool:
            code, out, _ = status(zenoh_router, capsys, "--json")
            return code == 0 and {(s["role"], s["name"]) for s in json.loads(out)} == {
                ("trainer", "t1"),
                ("edge", "r1"),
            }

        assert wait_until(both_answer, 30)
        code, table, err = status(zenoh_router, capsys)
        _, listed, _ = status(zenoh_router, capsys, "--json")

    assert code == 0
    header, *rows = table.splitlines()
    assert header.split()[:5] == ["role", "name", "health", "uptime", "versions"]
    assert rows[0].split()[:5][:3] == ["trainer", "t1", "ok"] and f"{CHANNEL}:1" in rows[0]
    assert rows[1].split()[:3] == ["edge", "r1", "ok"] and f"{CHANNEL}:1" in rows[1]
    assert "scans/s" in rows[1] and "frames/s" in rows[0]
    assert "rt/status/robots/r2: ServiceStatus" in err  # garbage: named, not shown
    assert "rt/status/robots/r3: claims to be trainer t1" in err  # an impostor likewise
    replies = {s["name"]: s for s in json.loads(listed)}
    assert replies["r1"]["versions"] == replies["t1"]["versions"] == {CHANNEL: 1}
    assert replies["r1"]["counters"]["keyframes_acked"] >= 1  # the trainer's acks came back
    assert replies["t1"]["counters"]["frames_acked"] >= 1


def test_status_with_nobody_answering_says_so(
    zenoh_router: ZenohRouter, capsys: pytest.CaptureFixture[str]
) -> None:
    with zenoh.open(bus.zenoh_config(zenoh_router.router)):
        code, out, err = status(zenoh_router, capsys)
    assert code == 1 and out == "" and "no service answered on rt/status/**" in err
