"""Scoring the demo's versions on held-out simulated ground truth, and showing them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from common.data.frame import Frame, GroundTruth
from common.figures import save_figure
from common.perception.cli import detect_frames
from common.perception.detector import LoadedModel, prepare_model
from common.perception.evaluation import ap_report
from common.perception.weights import load_weights_bytes
from common.sim.scenarios import jrdb_like
from common.sim.simulation import simulate_frames
from common.wire.messages import RegistryReply, VersionSummary, WeightsBundle
from common.wire.signing import verify_manifest
from demo.watch import RoundRecord


@dataclass(frozen=True)
class VersionScore:
    version: int
    parent: int | None
    frames_trained: int | None  # keyframes in the round's data window; None for the seed
    val_ap05: float | None  # the trainer's own gate metric on its held-out keyframes
    ap03: float
    ap05: float

    def as_json(self) -> dict[str, float | int | None]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class HeldOut:
    """The held-out simulation: ``sequences`` places of ``seconds`` each, every ``every``-th
    scan (nearby scans of one place add cost, not information)."""

    seed: int
    sequences: int
    seconds: float
    every: int

    @property
    def frames(self) -> int:
        """How many frames ``heldout_frames`` gives, without simulating them."""
        per_sequence = math.ceil(self.seconds * jrdb_like().rig.lidar.rate_hz / self.every)
        return self.sequences * per_sequence


@cache
def heldout_frames(held_out: HeldOut) -> tuple[tuple[Frame, ...], ...]:
    """Simulated jrdb-like sequences no service has seen (other places, crowds and routes)."""
    return tuple(
        tuple(simulate_frames(jrdb_like(), held_out.seed, held_out.seconds, sequence=i))[
            :: held_out.every
        ]
        for i in range(held_out.sequences)
    )


def verified_model(
    listing: RegistryReply, bundle: WeightsBundle, trusted: Sequence[Ed25519PublicKey]
) -> tuple[VersionSummary, LoadedModel]:
    """A fetched version, verified as an edge would verify it, ready to run."""
    network, manifest = load_weights_bytes(bundle.manifest, bundle.weights)
    verify_manifest(manifest, trusted)
    summary = _summary_of(listing, manifest.sha256)
    return summary, prepare_model(network, manifest, version=str(summary.version))


def score_versions(
    listing: RegistryReply,
    bundles: Sequence[WeightsBundle],
    *,
    trusted: Sequence[Ed25519PublicKey],
    held_out: HeldOut,
    workers: int,
) -> list[VersionScore]:
    """Every version's AP (SPEC 7) on the held-out simulation, one (version, place) pair
    per task so that ``workers`` threads stay busy to the end."""
    models = [verified_model(listing, b, trusted) for b in bundles]
    streams = heldout_frames(held_out)
    tasks = [(m, s) for m in range(len(models)) for s in range(len(streams))]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        found = list(pool.map(lambda t: detect_frames(models[t[0]][1], streams[t[1]]), tasks))
    # (detections as (xy, scores) per frame, truths) of each version, in the models' order
    per_version: list[tuple[list[tuple[np.ndarray, np.ndarray]], list[GroundTruth]]] = [
        ([], []) for _ in models
    ]
    for (m, _), (d, t) in zip(tasks, found, strict=True):
        per_version[m][0].extend(d)
        per_version[m][1].extend(t)
    scores = []
    for (summary, _), (detections, truths) in zip(models, per_version, strict=True):
        report = ap_report(detections, truths)
        frames = summary.data_window.get("frames")
        scores.append(
            VersionScore(
                version=summary.version,
                parent=summary.parent,
                frames_trained=frames if isinstance(frames, int) else None,
                val_ap05=summary.metrics.get("AP0.5"),
                ap03=100.0 * report["AP0.3"],
                ap05=100.0 * report["AP0.5"],
            )
        )
    return scores


def _summary_of(listing: RegistryReply, sha256: str) -> VersionSummary:
    for summary in listing.versions:
        if summary.sha256 == sha256:
            return summary
    raise ValueError(f"weights {sha256[:12]} are not a version of channel {listing.channel}")


def version_table(listing: RegistryReply, scores: Sequence[VersionScore]) -> str:
    """Markdown: one row per version, the active one marked."""
    rows = [
        "| version | parent | keyframes trained on | trainer's val AP0.5 | held-out AP0.3 | "
        "held-out AP0.5 | active |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in scores:
        val = "—" if s.val_ap05 is None else f"{_percent(s.val_ap05):.1f}"
        rows.append(
            f"| {s.version} | {s.parent or '—'} | {s.frames_trained or '—'} | {val} | "
            f"{s.ap03:.1f} | {s.ap05:.1f} | {'yes' if s.version == listing.active else ''} |"
        )
    return "\n".join(rows)


def round_table(rounds: Sequence[RoundRecord]) -> str:
    """Markdown: one row per round the demo waited for, with the gate's verdict."""
    rows = [
        "| round | from version | updates | seconds | outcome | gate (trainer's validation) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rounds:
        seconds = "—" if r.seconds is None else f"{r.seconds:.0f}"
        outcome = f"version {r.version}" if r.outcome == "published" else str(r.outcome)
        rows.append(f"| {r.round} | {r.parent} | {r.steps} | {seconds} | {outcome} | {r.reason} |")
    return "\n".join(rows)


def _percent(metric: float) -> float:
    # Training metrics are fractions (ap_report), held-out ones are shown in percent.
    return 100.0 * metric if metric <= 1.0 else metric


def plot_versions(scores: Sequence[VersionScore], path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 3.5))
    versions = [s.version for s in scores]
    ax.plot(versions, [s.ap05 for s in scores], "o-", label="AP0.5")
    ax.plot(versions, [s.ap03 for s in scores], "s--", label="AP0.3")
    ax.set_xticks(versions)
    ax.set_xlabel("model version (1 = shipped drow-like checkpoint)")
    ax.set_ylabel("held-out jrdb-like AP (%)")
    ax.grid(alpha=0.3)
    ax.legend()
    save_figure(fig, path)
