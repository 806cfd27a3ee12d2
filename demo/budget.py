"""Sizing the demo by time: measure this machine for a few seconds, then choose how much
work fits in the budget.

The demo's time goes to four things, each a count times a measured speed: keyframes
arriving until the first round can start, two rounds of training updates, validating
candidate and active version on held-out keyframes in each round, and scoring every
version on the held-out simulation at the end. The held-out simulation is the same on
every machine (so versions compare across machines); the rounds' updates, keyframes and
validation frames shrink or grow with the machine. The simulated robot runs at real time,
as a robot does (the edge must keep up with it): a round's window comes sooner by taking
more keyframes of each second of sensor time, not by a faster robot.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import torch
from pydantic import BaseModel, ConfigDict, Field

from common.machine import cpu_features
from common.perception.detector import Detector, load_model
from common.perception.models import Student
from common.perception.weights import load_weights
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames

# What the trainer gets of its measured speed beside the edge and the simulated robot: with
# DROW3 on the edge (busy half the time, deploy/demo-edge-drow3.yaml) the trainer took 88-94 %
# of a core and its rounds ran at 0.92 of the measured speeds on a 2-core AMD EPYC (AVX2);
# the student's edge (deploy/demo-edge.yaml) needs less than DROW3's.
CONTENTION = 0.9
PLANNED_FRACTION = 0.9  # of the budget; the rest absorbs a noisy machine
STARTUP_S = 10.0  # two services up, version 1 seeded, the edge's first model running (8-10 s)
ROLLBACKS_S = 10.0  # two rollbacks, the listing and fetching every version
STOP_S = 5.0
# The last round's version in shadow on the edge: 20 shadow scans, each beside a detection
# and its duty cycle's rest, while the trainer runs its next round.
PROBATION_S = 75.0
BATCH = 8  # the rounds' batch (the online schedule's)
CUTOUTS_PER_SCAN = 16  # the rounds' DROW3 sample per scan on a CPU
SCAN_BEAMS = 1091  # the demo robot's LiDAR (jrdb-like)
# The gate of deploy/demo-trainer.yaml: the newest fifth of a window validates (thinned to
# the plan's validation frames), the two places before it (1 s of sensor time) train nothing.
HOLDOUT_FRACTION = 0.2
GUARD_S = 1.0
# Keyframes that become training samples: one whose camera boxes did not pair with the scan
# (the first scan of a place) or that has no one in view has nothing labelled (0.87-0.88 of
# the training keyframes in `make demo` runs).
SAMPLE_SHARE = 0.87
MIN_STEPS = 20
MAX_STEPS = 150
PASSES = 2
# Of sensor time: 2 to 5 keyframes of each 0.5-s place (deploy/demo-sim-robot.yaml); more
# are alike (the robot scans at 15 Hz), fewer make a window wait.
KEYFRAME_HZ = (4.0, 10.0)
FIRST_KEYFRAMES_S = 90.0  # the first round's keyframes should take about this long
SIM_SPEED = 1.0  # real time: the edge detects on a robot's scan rate, not on three times it
# Tried in turn. 30 frames of the newest fifteen places are fewer than the gate could use,
# but each validation frame costs what two training updates do, and the updates are what
# the demo lacks (20-30 a round learn in about half the rounds; the round-recipe bench).
VAL_FRAMES = (30, 20)


class Speeds(BaseModel):
    """This machine, one torch thread, nothing else running."""

    model_config = ConfigDict(frozen=True)

    updates_per_s: float = Field(gt=0.0, description="a round's update of batch 8")
    scans_per_s: float = Field(gt=0.0, description="the detector on a 1091-beam scan")
    cpu: str

    def summary(self) -> str:
        return (
            f"{self.updates_per_s:.2f} training updates/s, {self.scans_per_s:.2f} scans/s "
            f"(one thread; {self.cpu})"
        )


class DemoPlan(BaseModel):
    """What the demo asks of the services, and how long each part should take."""

    model_config = ConfigDict(frozen=True)

    round_steps: int
    round_keyframes: int = Field(description="new keyframes that start a round; its window")
    passes: int
    val_frames: int
    keyframe_hz: float
    sim_speed: float
    estimate_s: dict[str, float]
    budget_s: float
    version_scoring_s: float = Field(description="one version on the held-out frames")

    def room_for_another_round(self, elapsed_s: float) -> bool:
        """Whether, with nothing published yet, one more round and what follows a publish
        (probation, rollbacks, scoring two versions, stopping) still end within the budget."""
        e = self.estimate_s
        one_round = e["rounds"] / 2
        after = e["probation"] + e["rollbacks"] + 2 * self.version_scoring_s + STOP_S
        return elapsed_s + one_round + after <= self.budget_s

    @property
    def rounds_s(self) -> float:
        """Expected seconds from the start until the last round has ended."""
        e = self.estimate_s
        return e["startup"] + e["first keyframes"] + e["rounds"]

    def trainer_env(self) -> dict[str, str]:
        """The rounds' settings as trainer-service environment overrides."""
        prefix = "RANGETEACH_TRAINER_ROUNDS__"
        values = {
            "MIN_NEW_FRAMES": self.round_keyframes,
            "WINDOW_FRAMES": self.round_keyframes,
            "PASSES": self.passes,
            "MAX_STEPS": self.round_steps,
            "GATE__MIN_FRAMES": self.val_frames // 2,
            "GATE__MAX_FRAMES": self.val_frames,
        }
        return {prefix + k: str(v) for k, v in values.items()}

    def edge_args(self) -> list[str]:
        return ["--keyframe-hz", f"{self.keyframe_hz:g}"]

    def sim_args(self) -> list[str]:
        """The simulated robot's pace (``rangeteach sim serve``)."""
        return ["--speed", f"{self.sim_speed:g}"]

    def summary(self) -> str:
        parts = ", ".join(f"{k} {v:.0f} s" for k, v in self.estimate_s.items())
        return (
            f"rounds of {self.round_steps} updates on {self.round_keyframes} keyframes "
            f"({self.passes} pass{'es' if self.passes > 1 else ''}), {self.val_frames} "
            f"validation frames, keyframes at "
            f"{self.keyframe_hz:g} Hz, simulation at {self.sim_speed:g}x; expected: {parts}"
        )


def measure_speeds(init_model: Path, repeats: int = 3) -> Speeds:
    """Time the detector and a training update of ``init_model`` on this machine, one
    torch thread (the services' setting), after one warm-up each: about 5 s."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        scan = simulate_frames(jrdb_like(), 0, 0.1)[0].scan
        detector = Detector(load_model(init_model))
        scans_per_s = 1.0 / _seconds_per_call(lambda: detector(scan), repeats)
        network, _ = load_weights(init_model)
        updates_per_s = 1.0 / _seconds_per_call(_training_update(network), repeats)
    finally:
        torch.set_num_threads(threads)
    return Speeds(
        updates_per_s=updates_per_s,
        scans_per_s=scans_per_s,
        cpu=cpu_features().describe(threads=1),
    )


def _training_update(network: torch.nn.Module) -> Callable[[], object]:
    """A round's update: forward, backward and Adam twice (mixup's two steps) on a batch of
    8 scans x 16 cutouts, or of 8 whole 1091-beam scans for a network over the polar scan
    (the student); random inputs cost what real ones do."""
    network.train()
    optimizer = torch.optim.Adam(network.parameters(), lr=1e-5, amsgrad=True)
    if isinstance(network, Student):
        ranges = 1.0 + 10.0 * torch.rand(BATCH, SCAN_BEAMS)  # (B, N)
        bearings = torch.linspace(-math.pi, math.pi, SCAN_BEAMS).expand_as(ranges)
        cutouts = torch.stack([ranges, bearings], dim=1)  # (B, 2, N)
    else:
        num_pts = int(getattr(network, "num_pts", 56))
        cutouts = torch.randn(BATCH, CUTOUTS_PER_SCAN, 1, num_pts)  # (B, N, T, L)

    def update() -> None:
        for _ in range(2):
            out = network(cutouts)
            loss = out.cls_logits.mean() + out.reg.mean()
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()

    return update


def _seconds_per_call(work: Callable[[], object], repeats: int) -> float:
    """The fastest of ``repeats`` calls of ``work``, after one untimed warm-up call: a busy
    moment only ever slows a call down (``CONTENTION`` covers the services' sharing)."""
    work()
    seconds = []
    for _ in range(repeats):
        started = time.perf_counter()
        work()
        seconds.append(time.perf_counter() - started)
    return min(seconds)


def plan_demo(speeds: Speeds, budget_s: float, heldout_frames: int, versions: int = 3) -> DemoPlan:
    """The most training that fits ``budget_s``; ValueError when not even ``MIN_STEPS``
    updates per round fit, naming what was measured."""
    trainer_updates = speeds.updates_per_s * CONTENTION
    trainer_scans = speeds.scans_per_s * CONTENTION
    # After the services stop, both cores score the versions' held-out frames.
    scoring = versions * heldout_frames / (2.0 * speeds.scans_per_s)
    fixed = STARTUP_S + PROBATION_S + ROLLBACKS_S + STOP_S + scoring
    for val_frames in VAL_FRAMES:
        validation = 2 * val_frames / trainer_scans
        # The first keyframes' wait depends on the window the updates need: two guesses.
        keyframes = min_keyframes(val_frames)
        for _ in range(2):
            hz = keyframe_hz_for(keyframes)
            first_keyframes = keyframes / (hz * CONTENTION * SIM_SPEED)
            training = PLANNED_FRACTION * budget_s - fixed - first_keyframes - 2 * validation
            steps = min(MAX_STEPS, math.floor(trainer_updates * training / 2))
            passes, keyframes = window_for(steps, val_frames, hz)
        if steps >= MIN_STEPS:
            break
    else:
        raise ValueError(
            f"{budget_s:.0f} s do not fit two rounds of {MIN_STEPS} updates on this machine "
            f"({speeds.summary()}): scoring alone takes {scoring:.0f} s; give --budget more"
        )
    hz = keyframe_hz_for(keyframes)
    return DemoPlan(
        round_steps=steps,
        round_keyframes=keyframes,
        passes=passes,
        val_frames=val_frames,
        keyframe_hz=hz,
        sim_speed=SIM_SPEED,
        estimate_s={
            "startup": STARTUP_S,
            "first keyframes": keyframes / (hz * CONTENTION * SIM_SPEED),
            "rounds": 2 * (steps / trainer_updates + validation),
            "probation": PROBATION_S,
            "rollbacks": ROLLBACKS_S,
            "scoring": scoring,
        },
        budget_s=budget_s,
        version_scoring_s=scoring / versions,
    )


def min_keyframes(val_frames: int) -> int:
    """A window whose newest segment holds ``val_frames``."""
    return math.ceil(val_frames / HOLDOUT_FRACTION)


def training_keyframes(window: int, keyframe_hz: float) -> int:
    """What trains of a window: all but its newest segment and the guard before it."""
    return window - math.ceil(HOLDOUT_FRACTION * window) - math.ceil(GUARD_S * keyframe_hz)


def window_for(steps: int, val_frames: int, keyframe_hz: float) -> tuple[int, int]:
    """(passes, keyframes) of a round window whose samples ``steps`` updates of batch 8
    cover exactly, so that the learning rate decays to its end; at most ``PASSES`` passes."""
    smallest = min_keyframes(val_frames)
    samples = SAMPLE_SHARE * training_keyframes(smallest, keyframe_hz)
    passes = min(PASSES, max(1, round(steps * BATCH / samples)))
    guard = math.ceil(GUARD_S * keyframe_hz)
    training = steps * BATCH / (passes * SAMPLE_SHARE)
    wanted = math.ceil((training + guard) / (1.0 - HOLDOUT_FRACTION))
    return passes, max(smallest, wanted)


def keyframe_hz_for(keyframes: int) -> float:
    """Keyframes per second of sensor time such that a window's come within
    ``FIRST_KEYFRAMES_S`` at real time, within ``KEYFRAME_HZ``."""
    wanted = keyframes / (SIM_SPEED * FIRST_KEYFRAMES_S)
    return round(min(max(wanted, KEYFRAME_HZ[0]), KEYFRAME_HZ[1]), 1)
