"""``rangeteach demo``: the whole system on one machine, as a user would run it.

First it measures this machine and sizes the rounds to the time budget (``demo.budget``).
trainer-service, the simulated ``jrdb-like`` robot (``rangeteach sim serve``: a ROS 2
robot over rmw_zenoh) and edge-agent (``--source ros2``, from the shipped ``drow-like``
checkpoint) then start as three processes talking Zenoh over loopback.
This process plays the operator: it watches the registry, the edge's model events and the
rounds' progress, waits for the fine-tuning rounds to end, rolls back one version and
forward again through registry queries, and finally scores every version on held-out
simulated ground truth.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import torch
import zenoh
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from pydantic import BaseModel, ConfigDict, Field

from common.config import load_config
from common.data.runlog import coverage
from common.wire import keys
from common.wire.bus import ZenohSettings, open_session
from common.wire.control import sign_request
from common.wire.messages import (
    RegistryError,
    RegistryReply,
    RegistryRequest,
    WeightsBundle,
)
from common.wire.registry_client import RegistryQueryError, query_registry
from common.wire.signing import load_private_key, load_public_key, write_keypair
from demo.budget import DemoPlan, Speeds, measure_speeds, plan_demo
from demo.report import (
    HeldOut,
    VersionScore,
    heldout_frames,
    plot_versions,
    round_table,
    score_versions,
    version_table,
)
from demo.session import free_port, query_one
from demo.watch import EdgeEvents, RoundRecord, RoundWatch

log = logging.getLogger("rangeteach.demo")

T = TypeVar("T")
MARKER = ".rangeteach-demo"  # only a directory holding this is wiped on a rerun
LOOPBACK_ZENOH = Path("deploy/zenoh-peer-loopback.json5")


class DemoConfig(BaseModel):
    """Every setting of the demo; the services' own settings are in deploy/demo-*.yaml."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    out: Path = Path("out/demo")
    init_model: Path = Path("models/student-drow-like/model")
    trainer_config: Path = Path("deploy/demo-trainer.yaml")
    edge_config: Path = Path("deploy/demo-edge.yaml")
    sim_robot_config: Path = Path("deploy/demo-sim-robot.yaml")
    channel: str = "demo"
    robot: str = "sim-jrdb"
    rounds: int = Field(2, ge=1, description="fine-tuning rounds to wait for")
    max_rounds: int = Field(
        4, ge=1, description="...or more, while the gate published none and the budget has room"
    )
    budget_s: float = Field(
        480.0, gt=0.0, description="the demo's time on this machine; the rounds are sized to it"
    )
    heldout_seed: int = Field(1000, description="never the edge's seed: unseen places and crowds")
    # Many places, few frames of each: a place's frames are alike, and the places' crowds
    # (0 to 25 people) make most of the score's spread.
    heldout_sequences: int = Field(40, ge=1, description="places: one crowd is no test")
    heldout_seconds: float = Field(2.0, gt=0.0)
    heldout_every: int = Field(15, ge=1, description="scans kept: one a second of each place")
    threads_per_service: int = Field(1, ge=1, description="torch threads of each service")
    timeout_s: float | None = Field(
        None, gt=0.0, description="give up waiting for the rounds; None: twice the budget"
    )
    query_timeout_s: float = Field(10.0, gt=0.0)
    scoring_workers: int = Field(2, ge=1, description="threads scoring (version, place) pairs")

    @property
    def held_out(self) -> HeldOut:
        return HeldOut(
            self.heldout_seed, self.heldout_sequences, self.heldout_seconds, self.heldout_every
        )


def registry(session: zenoh.Session, config: DemoConfig, request: RegistryRequest) -> RegistryReply:
    return query_registry(session, config.channel, request, config.query_timeout_s)


def fetch_bundle(session: zenoh.Session, config: DemoConfig, version: int) -> WeightsBundle:
    ok, payload = query_one(session, keys.model_weights(config.channel, version), 60.0)
    if not ok:
        raise RuntimeError(f"weights {version}: {RegistryError.decode(payload).error}")
    return WeightsBundle.decode(payload)


class Services:
    """The service processes, their logs, and a clean stop (SIGINT, then SIGKILL)."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self._procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(
        self, name: str, args: Sequence[str], threads: int, env: dict[str, str] | None = None
    ) -> None:
        env = {
            **os.environ,
            **(env or {}),
            "OMP_NUM_THREADS": str(threads),
            "PYTHONUNBUFFERED": "1",
        }
        logfile = open(self.out / f"{name}.log", "wb")  # noqa: SIM115 - lives with the process
        self._procs[name] = subprocess.Popen(
            [sys.executable, *args], stdout=logfile, stderr=subprocess.STDOUT, env=env
        )
        log.info("started %s (pid %d), log %s", name, self._procs[name].pid, logfile.name)

    def check_alive(self) -> None:
        for name, proc in self._procs.items():
            if proc.poll() is not None:
                raise RuntimeError(
                    f"{name} exited with {proc.returncode}; see {self.out / (name + '.log')}"
                )

    def stop(self, timeout_s: float = 30.0) -> None:
        for proc in self._procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        for name, proc in self._procs.items():
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop in %.0f s: killing it", name, timeout_s)
                proc.kill()
                proc.wait()


def prepare_out(out: Path) -> None:
    if out.exists():
        if not (out / MARKER).exists() and any(out.iterdir()):
            raise ValueError(f"{out} exists and is not a demo directory: choose another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True)
    (out / MARKER).write_text("made by rangeteach demo\n")


@dataclass(frozen=True)
class Link:
    """Loopback endpoints. Peers do not relay for each other (a fleet puts a router in
    between), so the edge connects to the trainer, to the operator, which is up first, and
    to the simulated robot (where a robot's router would be); the robot's truth reaches the
    trainer on a link of its own."""

    trainer: str
    operator: str
    robot: str

    @classmethod
    def on_free_ports(cls) -> Link:
        return cls(*(f"tcp/127.0.0.1:{free_port()}" for _ in range(3)))

    def operator_settings(self) -> ZenohSettings:
        return ZenohSettings(
            config_file=LOOPBACK_ZENOH, listen=(self.operator,), connect=(self.trainer,)
        )


def trainer_args(
    config: DemoConfig, endpoint: str, key: Path, operator: Path, robot: Path
) -> list[str]:
    return [
        "-m", "trainer.service_main",
        "--config", str(config.trainer_config),
        "--channel", config.channel,
        "--data-dir", str(config.out / "trainer"),
        "--signing-key", str(key),
        "--operator-key", str(operator),
        "--robot-key", f"{config.robot}={robot}",
        "--init-model", str(config.init_model),
        "--listen", endpoint,
    ]  # fmt: skip


def sim_robot_args(config: DemoConfig, link: Link) -> list[str]:
    return [
        "-m", "common.cli", "sim", "serve",
        "--config", str(config.sim_robot_config),
        "--listen", link.robot,
        "--connect", link.trainer,
        "--truth-robot", config.robot,
    ]  # fmt: skip


def edge_args(config: DemoConfig, link: Link, public_key: Path, robot_key: Path) -> list[str]:
    return [
        "-m", "edge.main",
        "--config", str(config.edge_config),
        "--robot", config.robot,
        "--channel", config.channel,
        "--connect", link.trainer, link.operator, link.robot,
        "--trusted-key", str(public_key),
        "--signing-key", str(robot_key),
        "--log-dir", str(config.out / "edge" / "logs"),
        "--cache-dir", str(config.out / "edge" / "models"),
        "--initial-model", str(config.init_model),
    ]  # fmt: skip


@dataclass(frozen=True)
class Sizing:
    """What the demo measured and what it chose to ask of the services."""

    speeds: Speeds
    plan: DemoPlan

    def summary(self) -> str:
        return f"measured {self.speeds.summary()}; planned {self.plan.summary()}"


class Operator:
    """What a person at the console does, through the same queries they would send."""

    def __init__(
        self,
        session: zenoh.Session,
        config: DemoConfig,
        services: Services,
        events: EdgeEvents,
        watch: RoundWatch,
        sizing: Sizing,
        key: Ed25519PrivateKey,
    ) -> None:
        self.session = session
        self.config = config
        self.key = key  # signs the operator's registry changes
        self.services = services
        self.events = events
        self.watch = watch
        self.sizing = sizing
        self.started = time.monotonic()
        timeout_s = config.timeout_s or 2.0 * sizing.plan.budget_s
        self.deadline = self.started + timeout_s
        self._last_state: tuple[list[int], int, int | None] | None = None
        self._wanted = config.rounds  # rounds to wait for; grows in rounds_done
        self._probation_left = False  # the edge's probation outlasted the plan's time for it

    def wait_for(
        self, what: str, predicate: Callable[[], T | None], timeout_s: float | None = None
    ) -> T:
        """Poll ``predicate`` every second until it gives a value (services must stay up),
        showing the rounds' progress meanwhile."""
        deadline = self.deadline if timeout_s is None else time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.services.check_alive()
            news = self.watch.news()
            if news is not None:
                log.info("%s", news)
            value = predicate()
            if value is not None:
                return value
            time.sleep(1.0)
        elapsed = time.monotonic() - self.started
        raise TimeoutError(
            f"gave up waiting for {what} after {elapsed:.0f} s; last round progress: "
            f"{self.watch.describe()}; {self.sizing.summary()}; see the logs in "
            f"{self.config.out}"
        )

    def listing(self) -> RegistryReply | None:
        try:
            return registry(self.session, self.config, RegistryRequest(op="list"))
        except RegistryQueryError:
            return None

    def rounds_done(self) -> list[RoundRecord] | None:
        """The rounds, once ``config.rounds`` of them ended (published or rejected by the
        gate), or more (``_more_wanted``), and the edge runs the channel's active version."""
        listing = self.listing()
        if listing is None:
            return None
        running = self.events.running()
        state = ([v.version for v in listing.versions], listing.active, running)
        if state != self._last_state:
            log.info("versions %s, active %d, edge runs %s", *state)
            self._last_state = state
        finished = self.watch.finished()
        # The edge runs the active version, or decided against it (probation, a collapse),
        # or has not decided in the time the plan gave its probation.
        settled = (
            running == listing.active
            or self.events.held_back(listing.active)
            or self._probation_overdue(finished, listing.active)
        )
        if self._more_wanted(finished):
            self._wanted += 1
            log.info(
                "no version published in %d rounds and the budget has room: waiting for round %d",
                len(finished),
                self._wanted,
            )
        done = len(finished) >= self._wanted and settled
        return finished[: self._wanted] if done else None

    def _probation_overdue(self, finished: Sequence[RoundRecord], active: int) -> bool:
        """Whether the rounds waited for ended longer ago than the plan's probation, with
        the edge still trying the active version in shadow (it goes on deciding after)."""
        ended = finished[self._wanted - 1].ended if len(finished) >= self._wanted else None
        if ended is None:
            return False
        waited = time.monotonic() - ended
        if waited < self.sizing.plan.estimate_s["probation"]:
            return False
        if not self._probation_left:
            log.info(
                "the edge has not decided on version %d in %.0f s of probation: going on",
                active,
                waited,
            )
            self._probation_left = True
        return True

    def _more_wanted(self, finished: Sequence[RoundRecord]) -> bool:
        """Whether the rounds waited for all ended with nothing published (the gate could
        not tell, say) while the budget has room for another, up to ``max_rounds``."""
        return (
            self._wanted < self.config.max_rounds
            and len(finished) >= self._wanted
            and not any(r.outcome == "published" for r in finished[: self._wanted])
            and self.sizing.plan.room_for_another_round(time.monotonic() - self.started)
        )

    def rollback(self, version: int) -> float:
        """Roll the channel to ``version``; seconds until the edge reported running it."""
        sent = time.monotonic()
        request = sign_request(
            RegistryRequest(op="rollback", version=version, reason="operator checks rollback"),
            self.config.channel,
            self.key,
        )
        reply = registry(self.session, self.config, request)
        log.info("rollback to %d: active is now %d", version, reply.active)
        if self.events.running() == version:  # it refused the newer one: nothing to switch
            log.info("the edge already runs version %d", version)
            return 0.0
        return self.wait_for(
            f"the edge to run version {version}",
            lambda: self.events.activated_since(version, sent),
            timeout_s=30.0,
        )

    def fetch_all(self, listing: RegistryReply) -> list[WeightsBundle]:
        return [fetch_bundle(self.session, self.config, v.version) for v in listing.versions]


@dataclass(frozen=True)
class DemoRun:
    """What the services did: the registry at the end, every version, the rounds."""

    listing: RegistryReply
    bundles: list[WeightsBundle]
    rounds: list[RoundRecord]
    timings: dict[str, float]


def drive(operator: Operator, robot: list[str], edge: list[str]) -> DemoRun:
    """Start the robot and the edge once the registry answers, wait for the rounds, roll
    back and forth."""
    start = time.monotonic()
    timings: dict[str, float] = {}
    operator.wait_for("the trainer's registry", operator.listing)
    operator.services.start("sim-robot", robot, operator.config.threads_per_service)
    operator.services.start("edge-agent", edge, operator.config.threads_per_service)
    operator.wait_for("the edge's first model", operator.events.running)
    timings["edge running"] = time.monotonic() - start
    rounds = operator.wait_for(f"{operator.config.rounds} fine-tuning rounds", operator.rounds_done)
    timings["rounds done"] = time.monotonic() - start
    listing = registry(operator.session, operator.config, RegistryRequest(op="list"))
    if len(listing.versions) < 2:
        log.warning("the gate published no version: nothing to roll back")
    else:
        newest = listing.versions[-1].version
        for version in (listing.versions[-2].version, newest):
            timings[f"rollback to v{version} running on the edge"] = operator.rollback(version)
        listing = registry(operator.session, operator.config, RegistryRequest(op="list"))
    return DemoRun(listing, operator.fetch_all(listing), rounds, timings)


def size_demo(config: DemoConfig) -> Sizing:
    """Measure this machine (a few seconds) and fit the rounds into the budget."""
    speeds = measure_speeds(config.init_model)
    log.info("measured %s", speeds.summary())
    plan = plan_demo(speeds, config.budget_s, config.held_out.frames, versions=1 + config.rounds)
    log.info("planned %s", plan.summary())
    return Sizing(speeds, plan)


def run(config: DemoConfig) -> int:
    start = time.monotonic()
    prepare_out(config.out)
    sizing = size_demo(config)
    measured = time.monotonic() - start
    private_key, public_key = write_keypair(config.out / "keys", "trainer")
    operator_key, operator_public = write_keypair(config.out / "keys", "operator")
    robot_key, robot_public = write_keypair(config.out / "keys", config.robot)
    link = Link.on_free_ports()
    services = Services(config.out)
    events, watch = EdgeEvents(), RoundWatch()
    # The held-out places are simulated while the services start and collect keyframes.
    background = ThreadPoolExecutor(max_workers=1)
    simulated = background.submit(heldout_frames, config.held_out)
    try:
        trainer = trainer_args(config, link.trainer, private_key, operator_public, robot_public)
        services.start(
            "trainer-service", trainer, config.threads_per_service, sizing.plan.trainer_env()
        )
        with open_session(link.operator_settings()) as session:
            session.declare_subscriber(keys.robot_events(config.robot), events.on_sample)
            session.declare_subscriber(keys.model_progress(config.channel), watch.on_sample)
            operator = Operator(
                session, config, services, events, watch, sizing, load_private_key(operator_key)
            )
            robot = sim_robot_args(config, link) + sizing.plan.sim_args()
            edge = edge_args(config, link, public_key, robot_key) + sizing.plan.edge_args()
            demo = drive(operator, robot, edge)
    finally:
        services.stop()
        background.shutdown()
    simulated.result()
    # One torch thread per task, two tasks side by side: two threads per process stall
    # each other whenever anything else runs on a 2-core machine (measured 3.5x slower).
    torch.set_num_threads(1)
    scoring_started = time.monotonic()
    scores = score_versions(
        demo.listing,
        demo.bundles,
        trusted=[load_public_key(public_key)],
        held_out=config.held_out,
        workers=config.scoring_workers,
    )
    timings = demo.timings
    timings["scoring"] = time.monotonic() - scoring_started
    timings["measuring"] = measured
    timings["total"] = time.monotonic() - start
    return report(config, demo, scores, sizing)


def report(config: DemoConfig, demo: DemoRun, scores: list[VersionScore], sizing: Sizing) -> int:
    versions, rounds = version_table(demo.listing, scores), round_table(demo.rounds)
    detected = coverage(config.out / "edge" / "logs")
    print(versions + "\n\n" + rounds)
    (config.out / "versions.md").write_text(versions + "\n\n" + rounds + "\n")
    plot_versions(scores, config.out / "ap_per_version.png")
    shipped, final = scores[0].ap05, scores[-1].ap05
    timings = demo.timings
    summary = {
        "versions": [s.as_json() for s in scores],
        "rounds": [r.as_json() for r in demo.rounds],
        "improvement_ap05": round(final - shipped, 2),
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
        "machine": sizing.speeds.model_dump(),
        "plan": sizing.plan.model_dump(),
        "held_out_frames": config.held_out.frames,
        "edge": detected.as_json(),
    }
    (config.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\nAP0.5 on held-out ground truth: shipped {shipped:.1f} -> latest {final:.1f} "
          f"({final - shipped:+.1f} points)")  # fmt: skip
    print("timings (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    print(f"the edge detected {detected.detected} of the robot's {detected.scans} scans "
          f"({detected.rate:.1%})")  # fmt: skip
    print(sizing.summary())
    print(f"MCAP logs: {config.out}/edge/logs, {config.out}/trainer/logs; plot "
          f"{config.out}/ap_per_version.png")  # fmt: skip
    return 0


def register(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "demo", help="trainer-service and edge-agent on loopback", description=__doc__
    )
    parser.add_argument("--config", type=Path, help="YAML overrides of DemoConfig")
    parser.add_argument("--out", type=Path, help="demo directory (wiped on a rerun)")
    parser.add_argument("--rounds", type=int)
    parser.add_argument("--budget", type=float, dest="budget_s", help="seconds (default 480)")
    parser.add_argument("--timeout", type=float, dest="timeout_s")
    parser.set_defaults(run=_run)


def _run(args: argparse.Namespace) -> int:
    cli = {
        "out": args.out,
        "rounds": args.rounds,
        "budget_s": args.budget_s,
        "timeout_s": args.timeout_s,
    }
    config = load_config(DemoConfig, path=args.config, env_prefix="RANGETEACH_DEMO_", cli=cli)
    log.info("resolved config: %s", config.model_dump_json())
    return run(config)
