"""Precision-recall curves as a PNG, kept apart so that computing metrics needs no matplotlib."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: robots and CI have no display

import matplotlib.pyplot as plt
import numpy as np

from common.figures import save_figure
from common.perception.evaluation import EvalResult


def plot_pr(results: Mapping[str, EvalResult], path: Path, *, title: str = "") -> None:
    """Write one curve per labelled result, with its AP, peak F1 and EER in the legend."""
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot([0, 1], [0, 1], ls="--", c="0.6", lw=1)  # precision = recall: where the EER lies
    for label, result in results.items():
        shown = np.isfinite(result.recalls)  # no ground truth leaves recall undefined
        ax.plot(
            result.recalls[shown],
            result.precisions[shown],
            label=f"{label} (AP {result.ap:.1%}, F1 {result.peak_f1:.1%}, EER {result.eer:.1%})",
        )
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    ax.grid(alpha=0.3)
    if results:
        ax.legend(loc="lower left")
    if title:
        ax.set_title(title)
    save_figure(fig, path, dpi=100)
