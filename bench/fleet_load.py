"""How many robots one trainer takes in (issue 12): N edge agents into one trainer service.

    .venv/bin/python -m bench.fleet_load [--robots 1 2 4 8] [--seconds 20] [--keyframe-hz 3]

Each robot is a real ``EdgeAgent`` replaying the same recorded 15 Hz drow-like robot at real
time (looped), with no model (it follows a channel nobody serves: the detector is off, as
the issue asks) and its own key, which signs every keyframe; one ``TrainerService`` (no
rounds) verifies, spools, fsyncs and acks them, signing every ack, which each edge verifies.
All run in this process on 127.0.0.1 (the trainer's session is the router, every robot a
client of it with its own session), so the figure is
what 2 cores do with every party's work, the robots' included. An observer session hears
each keyframe's first put and the ack that names it: the ack latency.

For each N, after ``--seconds`` the robots stop and the trainer gets ``--drain`` seconds
for the keyframes in flight; a run holds when the keyframes put (distinct, as the observer
heard them) = spooled = acked (named by an ack the observer heard) and the ack p99 is
under 1 s. The last line names the largest N that held. Back-pressure: a trainer that
falls behind drops keyframes at its inbox (``inbox_full``) or a robot's share
(``rate_limited``) without acking them; each edge keeps them in its outbox and resends after
``ack_timeout_s``, so a slow trainer costs latency and resends, never frames, until an
outbox is full (``outbox_size``), when the oldest unacked keyframe is evicted (counted).
"""

from __future__ import annotations

import argparse
import socket
import tempfile
import threading
import time
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from common.machine import cpu_features
from common.sim.export import write_sequence
from common.sim.scenarios import drow_like
from common.sim.simulation import SequenceSimulator
from common.wire import bus, keys
from common.wire.bus import ZenohSettings
from common.wire.control import unsigned_body
from common.wire.messages import FrameAck, Keyframe, MessageError
from common.wire.signing import write_keypair
from edge.agent import EdgeAgent
from edge.config import EdgeConfig, LogConfig, SourceConfig
from edge.main import open_source
from trainer.rounds import RoundConfig
from trainer.service import TrainerService
from trainer.service_config import TrainerServiceConfig

ACK_P99_S = 1.0
INIT_MODEL = Path("models/drow3-drow-like/model")


@dataclass
class AckClock:
    """First put of each keyframe and the first ack naming it, as an observer hears them."""

    sent: dict[tuple[str, str, int], float] = field(default_factory=dict)
    acked: dict[tuple[str, str, int], float] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_frame(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            keyframe = Keyframe.decode(unsigned_body(sample.payload.to_bytes()))
        except MessageError:
            return
        with self.lock:
            self.sent.setdefault((keyframe.robot, keyframe.boot, keyframe.seq), now)

    def on_ack(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        try:
            ack = FrameAck.decode(unsigned_body(sample.payload.to_bytes()))
        except MessageError:
            return
        with self.lock:
            for seq in ack.seqs:
                self.acked.setdefault((ack.robot, ack.boot, seq), now)

    def latencies(self) -> np.ndarray:
        with self.lock:
            return np.array([self.acked[k] - t for k, t in self.sent.items() if k in self.acked])


@dataclass(frozen=True)
class Result:
    robots: int
    sent: int
    spooled: int
    acked: int
    p50_s: float
    p99_s: float
    resent: int
    drops: dict[str, int]
    cpu_s: float

    @property
    def held(self) -> bool:
        return self.sent == self.spooled == self.acked > 0 and self.p99_s < ACK_P99_S


def loopback(*, listen: str | None = None, connect: str | None = None) -> ZenohSettings:
    """The trainer as the router on 127.0.0.1 (``listen``) or a client of it (``connect``),
    reaching nothing else (no scouting): the observer hears what the robots put."""
    return ZenohSettings(
        mode="router" if listen is not None else "client",
        listen=() if listen is None else (listen,),
        connect=() if connect is None else (connect,),
        multicast_scouting=False,
        gossip_scouting=False,
        shared_memory=False,
    )


def free_endpoint() -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def recording(directory: Path, seconds: float) -> Path:
    path = directory / "robot.mcap"
    preset = drow_like()
    write_sequence(path, preset, list(SequenceSimulator(preset, 3, 0).run(seconds)), {})
    return path


def run_fleet(
    n: int, work: Path, replay: Path, *, seconds: float, drain_s: float, keyframe_hz: float
) -> Result:
    port = free_endpoint()
    keys_dir = work / "keys"
    trainer_key, trainer_pub = write_keypair(keys_dir, "trainer")
    robots = [f"r{i}" for i in range(n)]
    robot_keys = {r: write_keypair(keys_dir, r) for r in robots}
    trainer = TrainerServiceConfig(
        name="t1",
        channels=("fleet",),
        data_dir=work / "trainer",
        signing_key=trainer_key,
        robot_keys={r: pub for r, (_, pub) in robot_keys.items()},
        truth_robots=tuple(robots),  # the replayed recording is simulated
        init_model=INIT_MODEL,
        zenoh=loopback(listen=port),
        rounds=RoundConfig(min_new_frames=10**9, min_frames=10**9),
        device="cpu",
    )
    clock = AckClock()
    cpu0 = time.process_time()
    with ExitStack() as stack:
        service = stack.enter_context(TrainerService(trainer))
        observer = stack.enter_context(bus.open_session(loopback(connect=port)))
        observer.declare_subscriber(keys.ALL_FRAMES, clock.on_frame)
        observer.declare_subscriber(keys.ALL_ACKS, clock.on_ack)
        agents = []
        for robot in robots:
            config = EdgeConfig(
                robot=robot,
                channel="nobody-serves-this",  # no model: the detector is off
                source=SourceConfig(kind="replay", replay=(replay,), loop=True, speed=1.0),
                keyframe_hz=keyframe_hz,
                zenoh=loopback(connect=port),
                cache_dir=work / robot / "models",
                trusted_keys=(trainer_pub,),
                signing_key=robot_keys[robot][0],
                log=LogConfig(directory=None),
            )
            source = stack.enter_context(open_source(config.source))
            session = stack.enter_context(bus.open_session(config.zenoh))
            agents.append(stack.enter_context(EdgeAgent(config, session, source)))
        time.sleep(seconds)
        for agent in agents:  # no new keyframes: what was put must all be spooled and acked
            agent.close()
        time.sleep(drain_s)
        stats = [a.stats() for a in agents]
        trainer_stats = service.stats()
        drops = {**trainer_stats["drops"]}
    latencies = clock.latencies()
    with clock.lock:
        sent, acked = len(clock.sent), len(clock.acked.keys() & clock.sent.keys())
    return Result(
        robots=n,
        sent=sent,
        spooled=int(trainer_stats["spooled"]),
        acked=acked,
        p50_s=float(np.percentile(latencies, 50)) if len(latencies) else float("nan"),
        p99_s=float(np.percentile(latencies, 99)) if len(latencies) else float("nan"),
        resent=sum(s.keyframes_resent for s in stats),
        drops=drops,
        cpu_s=time.process_time() - cpu0,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--drain", type=float, default=5.0)
    parser.add_argument("--keyframe-hz", type=float, default=3.0)
    args = parser.parse_args(argv)
    print(f"machine: {cpu_features().describe()}")
    print(
        f"{args.seconds:g} s of 15 Hz scans per robot, keyframes at {args.keyframe_hz:g} Hz, "
        f"ack p99 must be < {ACK_P99_S:g} s"
    )
    print("robots  sent  spooled  acked  ack p50 s  ack p99 s  resent  CPU s  held  drops")
    largest = 0
    for n in args.robots:
        with tempfile.TemporaryDirectory(prefix="fleet-") as directory:
            work = Path(directory)
            replay = recording(work, 20.0)
            r = run_fleet(
                n,
                work,
                replay,
                seconds=args.seconds,
                drain_s=args.drain,
                keyframe_hz=args.keyframe_hz,
            )
        print(
            f"{r.robots:6d} {r.sent:5d} {r.spooled:8d} {r.acked:6d} {r.p50_s:10.3f} "
            f"{r.p99_s:10.3f} {r.resent:7d} {r.cpu_s:6.1f}  {'yes' if r.held else 'no':4s}  "
            f"{r.drops}"
        )
        if r.held:
            largest = max(largest, n)
    print(f"largest fleet that held: {largest} robots")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
