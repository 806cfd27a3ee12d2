"""Staged rollout across a fleet: a round's version runs on canary robots first, then on all.

With a rollout configured (``RolloutConfig``: ``canary_robots``, ``canary_fraction``), a
version that passed the gate is **staged** (``trainer.registry``, audited ``stage``): its
canary robots run it, every other robot keeps the active version. A canary adds healthy
time while it runs the staged version (from its ``started``, ``activated`` or ``running``
event for it) and its liveliness token is up. Once the canaries together ran it for
``min_healthy_robot_minutes`` with fewer than ``halt_failures`` failures it is **promoted**
(the active version for every robot); a canary's ``probation_refused``, ``refused``,
``fallback`` or ``rolled_back_collapse`` of it is a failure, and ``halt_failures`` of them
(or every canary failing) **halt** it: the canaries are recalled to the active version.

The pure parts are here: which robots are canaries (``choose_canaries``) and one staged
version's health (``CanaryHealth``, whose time comes from an injected clock). ``FleetWatch``
keeps the robots' liveliness and each channel's health in step with the registry's staged
rollout; ``trainer.registry.ModelRegistry`` feeds it and applies its decisions.

The service hears events only from robots it trusts (``common.wire.control.RobotTrust``),
so a forged event can neither halt a rollout nor claim healthy time for a canary; a trusted
robot's report is still its own word.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections.abc import Callable, Collection, Iterable
from dataclasses import dataclass
from typing import Literal, Protocol

from pydantic import BaseModel, ConfigDict, Field

from common.wire.messages import (
    REFUSAL_KINDS,
    AuditEntry,
    EventKind,
    ModelEvent,
    RobotName,
    RolloutSummary,
)

# What a canary reports that says which version it runs now, and what says it failed one.
RUNS: frozenset[EventKind] = frozenset({"started", "activated", "running"})
FAILURES: frozenset[EventKind] = REFUSAL_KINDS


class RolloutConfig(BaseModel):
    """A channel's staged rollout; off (a published version is active for all) by default."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    canary_robots: tuple[RobotName, ...] = Field(
        default=(), description="robots that always run a staged version first"
    )
    canary_fraction: float = Field(
        default=0.0,
        ge=0.0,
        le=1.0,
        description="and this share of the channel's robots the trainer knows (at least "
        "one), chosen by a hash of their names; 0 and no canary_robots: no staged rollout",
    )
    min_healthy_robot_minutes: float = Field(
        default=60.0, gt=0.0, description="canaries' healthy time that promotes a version"
    )
    halt_failures: int = Field(default=1, ge=1, description="canaries' failures that halt it")

    @property
    def enabled(self) -> bool:
        return bool(self.canary_robots) or self.canary_fraction > 0.0


class StagedRollout(BaseModel):
    """The staged version of a channel's registry state (``state.json``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    version: int = Field(ge=1)
    robots: tuple[RobotName, ...] = Field(min_length=1)
    since_ns: int = Field(ge=0)  # the stage's audit stamp
    activation: int = Field(ge=1)  # the stage's audit entry: which rollout this is


def _rank(robot: str) -> str:
    # A hash, not the names' order: "r1", "r2", ... would always make the same end of the
    # fleet (one site, one batch) the canaries; sha256 is the same in every process.
    return hashlib.sha256(robot.encode()).hexdigest()


def choose_canaries(config: RolloutConfig, known: Iterable[str]) -> tuple[str, ...]:
    """The canary robots of a new staged version: ``canary_robots`` and ``canary_fraction``
    of the ``known`` robots (at least one), sorted; none when the rollout is off."""
    if not config.enabled:
        return ()
    ranked = sorted(set(known), key=_rank)
    count = 0
    if config.canary_fraction > 0.0 and ranked:
        # round(): 0.3 * 10 is 3.0000000000000004, which must not make four canaries.
        count = max(1, math.ceil(round(config.canary_fraction * len(ranked), 9)))
    return tuple(sorted({*config.canary_robots, *ranked[:count]}))


@dataclass(frozen=True)
class RolloutDecision:
    """What a staged version's health calls for, and the audit entry's reason and robots."""

    action: Literal["promote", "halt"]
    version: int  # the staged version it is about
    robots: tuple[str, ...]  # halt: the canaries that failed
    reason: str


@dataclass
class _Canary:
    alive: bool
    running: bool = False  # its latest report says it runs the staged version
    since: float | None = None  # clock time it last began running it while alive
    healthy_s: float = 0.0  # before ``since``
    failure: str | None = None


class CanaryHealth:
    """One staged version on its canaries: healthy robot-time and failures (not thread-safe).

    Only the canaries' reports of this version (and sha256) count; a canary stops adding
    time when it fails, runs another version or its liveliness token goes.
    """

    def __init__(
        self,
        version: int,
        sha256: str,
        robots: Collection[str],
        *,
        alive: Collection[str],
        clock: Callable[[], float],
    ) -> None:
        self.version = version
        self.sha256 = sha256
        self._clock = clock
        self._canaries = {robot: _Canary(alive=robot in alive) for robot in robots}

    @property
    def robots(self) -> tuple[str, ...]:
        return tuple(sorted(self._canaries))

    def set_alive(self, robot: str, alive: bool) -> None:
        if robot in self._canaries:
            self._update(robot, alive=alive)

    def hear(self, event: ModelEvent) -> bool:
        """Take a robot's event into account; whether it was a canary's that counts."""
        if event.robot not in self._canaries:
            return False
        ours = (event.version, event.sha256) == (self.version, self.sha256)
        if event.kind in FAILURES and ours:
            self.fail(event.robot, f"{event.kind}: {event.reason}")
            return True
        if event.kind in RUNS:
            self._update(event.robot, running=ours)
            return True
        return False

    def fail(self, robot: str, reason: str) -> None:
        """``robot`` failed the staged version (the first reason is kept)."""
        canary = self._canaries.get(robot)
        if canary is not None and canary.failure is None:
            self._update(robot, running=False, failure=reason)

    def healthy_minutes(self) -> float:
        now = self._clock()
        seconds = sum(
            c.healthy_s + (0.0 if c.since is None else now - c.since)
            for c in self._canaries.values()
        )
        return seconds / 60.0

    def running(self) -> tuple[str, ...]:
        """The canaries adding healthy time now."""
        return tuple(sorted(r for r, c in self._canaries.items() if c.since is not None))

    def failures(self) -> dict[str, str]:
        return {r: c.failure for r, c in sorted(self._canaries.items()) if c.failure is not None}

    def decision(self, config: RolloutConfig) -> RolloutDecision | None:
        """Halt on enough failures (or when every canary failed), promote on enough healthy
        time; None while neither."""
        failures = self.failures()
        canaries = len(self._canaries)
        if failures and (len(failures) >= config.halt_failures or len(failures) == canaries):
            listed = "; ".join(f"{robot} {why}" for robot, why in failures.items())
            return RolloutDecision(
                "halt",
                self.version,
                tuple(failures),
                f"{len(failures)} of {canaries} canaries failed "
                f"(halt at {config.halt_failures}): {listed}",
            )
        minutes = self.healthy_minutes()
        if minutes >= config.min_healthy_robot_minutes:
            return RolloutDecision(
                "promote",
                self.version,
                (),
                f"{minutes:.1f} healthy robot-minutes on canaries {', '.join(self.robots)} "
                f"({config.min_healthy_robot_minutes:g} needed), {len(failures)} of "
                f"{canaries} failed (halt at {config.halt_failures})",
            )
        return None

    def summary(self, config: RolloutConfig, since_ns: int) -> RolloutSummary:
        return RolloutSummary(
            version=self.version,
            sha256=self.sha256,
            robots=self.robots,
            since_ns=since_ns,
            healthy_robot_minutes=self.healthy_minutes(),
            needed_robot_minutes=config.min_healthy_robot_minutes,
            running=self.running(),
            failures=self.failures(),
            halt_failures=config.halt_failures,
        )

    def _update(
        self,
        robot: str,
        *,
        alive: bool | None = None,
        running: bool | None = None,
        failure: str | None = None,
    ) -> None:
        """Close the canary's healthy stretch so far, change it, and open a new one if it
        now runs the version, alive and without a failure."""
        canary, now = self._canaries[robot], self._clock()
        if canary.since is not None:
            canary.healthy_s += max(0.0, now - canary.since)
        canary.alive = canary.alive if alive is None else alive
        canary.running = canary.running if running is None else running
        canary.failure = canary.failure if failure is None else failure
        healthy = canary.alive and canary.running and canary.failure is None
        canary.since = now if healthy else None


def failures_marked(audit: Iterable[AuditEntry], version: int) -> dict[str, str]:
    """The robots' refusals of ``version`` marked in a channel's audit log, by robot (the
    failures a restarted trainer must not forget: a robot reports a refusal once a boot)."""
    return {
        e.robot: e.reason
        for e in audit
        if e.action == "refused" and e.to_version == version and e.robot is not None
    }


class StagedSource(Protocol):
    """A channel's registry as the watch reads it (``trainer.registry.ChannelRegistry``)."""

    @property
    def staged(self) -> StagedRollout | None: ...

    def sha256(self, version: int) -> str: ...

    def audit(self) -> list[AuditEntry]: ...


class FleetWatch:
    """The robots' liveliness, who follows which channel, and each channel's staged
    version's health, kept in step with its registry's staged rollout; thread-safe."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._alive: set[str] = set()
        self._followers: dict[str, set[str]] = {}
        self._health: dict[str, tuple[int, CanaryHealth]] = {}  # channel -> (stage, health)

    def set_alive(self, robot: str, alive: bool) -> None:
        with self._lock:
            if alive:
                self._alive.add(robot)
            else:
                self._alive.discard(robot)
            for _, health in self._health.values():
                health.set_alive(robot, alive)

    def hear(self, event: ModelEvent, source: StagedSource | None) -> None:
        """A robot's event: it follows its channel (``source``: that channel's registry, if
        this trainer serves it), and it may count for the channel's staged version."""
        if event.channel is None:
            return
        with self._lock:
            self._followers.setdefault(event.channel, set()).add(event.robot)
            health = None if source is None else self._synced(event.channel, source)
            if health is not None:
                health.hear(event)

    def followers(self, channel: str) -> set[str]:
        """Robots whose events named ``channel`` since the trainer started."""
        with self._lock:
            return set(self._followers.get(channel, ()))

    def decision(
        self, channel: str, source: StagedSource, config: RolloutConfig
    ) -> RolloutDecision | None:
        """What the health of the channel's staged version calls for now, if one is."""
        with self._lock:
            health = self._synced(channel, source)
            return None if health is None else health.decision(config)

    def summary(
        self, channel: str, source: StagedSource, config: RolloutConfig
    ) -> RolloutSummary | None:
        """The channel's staged version as the operator sees it, if one is."""
        with self._lock:
            staged, health = source.staged, self._synced(channel, source)
            if staged is None or health is None:
                return None
            return health.summary(config, staged.since_ns)

    def _synced(self, channel: str, source: StagedSource) -> CanaryHealth | None:
        """The health of the channel's staged version; a newly staged one starts afresh,
        with the refusals of it that the audit log already holds."""
        staged = source.staged
        if staged is None:
            self._health.pop(channel, None)
            return None
        known = self._health.get(channel)
        if known is not None and known[0] == staged.activation:
            return known[1]
        health = CanaryHealth(
            staged.version,
            source.sha256(staged.version),
            staged.robots,
            alive=self._alive,
            clock=self._clock,
        )
        for robot, reason in failures_marked(source.audit(), staged.version).items():
            health.fail(robot, reason)
        self._health[channel] = (staged.activation, health)
        return health
