"""The experiment's report: markdown tables in the paper's layout, PNG plots, results.json.

Our numbers stand beside the paper's (JRDB, Faster R-CNN boxes, 40 epochs on a GPU); the
"Figures" section checks the issue's targets and says why a missed one was missed. Written
after every finished row, so a long run can be read while it goes on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from common.atomicfile import replace_file
from common.perception.models.checkpoints import ArchName
from experiments.datasets import DatasetSpec
from experiments.paper import FIGURE_DISTANCES, ExperimentPlan, Row, RowResult, Table

REPORT_FILE = "report.md"
RESULTS_FILE = "results.json"
FIGURE_ONLINE = "online_finetuning.png"
ARCH_TITLES: dict[ArchName, str] = {"drow3": "DROW3", "dr_spaam": "DR-SPAAM"}

# The paper's numbers (Jia et al. 2021, JRDB custom split): Table I as (TPR, TNR), Tables
# II-IV as (AP0.3, AP0.5), keyed by (table line, architecture).
PAPER: dict[tuple[str, ArchName], tuple[float, float]] = {
    ("I.detector", "drow3"): (91.6, 99.4),
    ("I.true_boxes", "drow3"): (90.6, 99.1),
    ("II.pretrained", "drow3"): (65.5, 70.8),
    ("II.pretrained", "dr_spaam"): (62.5, 68.3),
    ("II.pseudo", "drow3"): (68.5, 77.3),
    ("II.pseudo", "dr_spaam"): (66.9, 75.5),
    ("II.pseudo_ft", "drow3"): (69.0, 77.8),
    ("II.pseudo_ft", "dr_spaam"): (69.2, 76.7),
    ("II.gt", "drow3"): (76.2, 82.9),
    ("II.gt", "dr_spaam"): (78.5, 84.9),
    ("II.gt_ft", "drow3"): (76.4, 82.5),
    ("II.gt_ft", "dr_spaam"): (78.6, 83.8),
    ("III.pseudo", "drow3"): (68.5, 77.3),
    ("III.pseudo", "dr_spaam"): (66.9, 75.5),
    ("III.no_fp", "drow3"): (71.6, 79.0),
    ("III.no_fp", "dr_spaam"): (71.1, 77.8),
    ("III.no_fn", "drow3"): (68.4, 77.8),
    ("III.no_fn", "dr_spaam"): (70.3, 78.6),
    ("III.no_fp_fn", "drow3"): (73.1, 80.8),
    ("III.no_fp_fn", "dr_spaam"): (72.2, 78.8),
    ("III.all", "drow3"): (74.6, 80.5),
    ("III.all", "dr_spaam"): (76.5, 81.5),
    ("III.all_ft", "drow3"): (74.7, 81.2),
    ("III.all_ft", "dr_spaam"): (76.2, 81.5),
    ("IV.bce", "drow3"): (68.5, 77.3),
    ("IV.bce", "dr_spaam"): (66.9, 75.5),
    ("IV.bce_mixup", "drow3"): (69.5, 78.0),
    ("IV.bce_mixup", "dr_spaam"): (65.8, 74.0),
    ("IV.huber", "drow3"): (71.4, 79.0),
    ("IV.huber", "dr_spaam"): (69.4, 76.4),
    ("IV.huber_mixup", "drow3"): (71.1, 78.5),
    ("IV.huber_mixup", "dr_spaam"): (70.0, 78.3),
}
PAPER_ONLINE = (
    "pre-trained 70.8 AP0.5, more than 74 within 100 updates when shuffled over the whole "
    "split; fluctuating when shuffled within each sequence"
)
PAPER_GT_GAP = 3.9  # AP0.5 points: 3D annotations 82.9 vs partially Huberised 79.0 (DROW3)
# Rows trained on pseudo-labels as they come (no correction from the truth).
PSEUDO_LINES = ("II.pseudo", "II.pseudo_ft", "IV.bce", "IV.bce_mixup", "IV.huber", "IV.huber_mixup")
GT_LINES = ("II.gt", "II.gt_ft")
# Table IV's two factors, each compared at both levels of the other: (label, a, b) for a - b.
TABLE_IV_CONTRASTS = (
    ("Huberised - BCE, without mixup", "IV.huber", "IV.bce"),
    ("Huberised - BCE, with mixup", "IV.huber_mixup", "IV.bce_mixup"),
    ("mixup - none, BCE", "IV.bce_mixup", "IV.bce"),
    ("mixup - none, Huberised", "IV.huber_mixup", "IV.huber"),
)


@dataclass(frozen=True)
class ExperimentRecord:
    """Everything the report shows: the plan, each row's results (one per training seed;
    one for a row that does not train; none yet), and how it was made."""

    plan: ExperimentPlan
    command: str
    seeds: tuple[int, ...]
    machine: Mapping[str, str]
    pretrained: Mapping[str, Any]
    data: Sequence[Mapping[str, Any]]
    rows: Sequence[tuple[Row, Sequence[RowResult]]]
    stages_s: Mapping[str, float]
    estimate_s: Mapping[str, float]
    wall_s: float
    deviations: Sequence[str] = field(default_factory=tuple)

    def results(self, line: str, arch: ArchName = "drow3") -> Sequence[RowResult]:
        for row, results in self.rows:
            if row.line == line and row.arch == arch and results:
                return results
        return ()

    def metrics(self, line: str, arch: ArchName = "drow3") -> Mapping[str, Any] | None:
        """The line's metrics, each number the mean over its seeds."""
        return mean_metrics(self.results(line, arch))

    def ap05(self, line: str) -> float | None:
        found = self.metrics(line)
        return None if found is None else _number(found.get("AP0.5"))


def mean_metrics(results: Sequence[RowResult]) -> dict[str, Any] | None:
    """The seeds' metrics: the mean of each number, the first seed's other values."""
    if not results:
        return None
    merged = dict(results[0].metrics)
    for key in merged:
        values = [_number(r.metrics.get(key)) for r in results]
        if all(v is not None for v in values) and not isinstance(merged[key], bool):
            merged[key] = sum(v for v in values if v is not None) / len(values)
    return merged


def spread(values: Sequence[float | None]) -> float | None:
    """The sample standard deviation of the seeds' values (None for fewer than 2)."""
    found = [v for v in values if v is not None]
    if len(found) < 2 or len(found) < len(values):
        return None
    mean = sum(found) / len(found)
    return math.sqrt(sum((v - mean) ** 2 for v in found) / (len(found) - 1))


def mean_and_sd(values: Sequence[float | None]) -> str:
    """ "35.3", or "35.3 ± 1.2" over several seeds."""
    found = [v for v in values if v is not None]
    if not found or len(found) < len(values):
        return "—"
    sd = spread(found)
    mean = sum(found) / len(found)
    return f"{mean:.1f}" if sd is None else f"{mean:.1f} ± {sd:.1f}"


class Difference(NamedTuple):
    """The mean of a - b over paired seeds, its standard error (None for one seed)."""

    mean: float
    se: float | None
    seeds: int


def paired_difference(
    a: Sequence[RowResult], b: Sequence[RowResult], key: str
) -> Difference | None:
    """``key`` of a minus b over the seeds both ran: pairing by seed takes out the share of
    the noise that the seed's draws (order, batches) put in both."""
    by_seed = {r.seed: _number(r.metrics.get(key)) for r in b}
    differences = []
    for r in a:
        x, y = _number(r.metrics.get(key)), by_seed.get(r.seed)
        if x is not None and y is not None:
            differences.append(x - y)
    if not differences:
        return None
    sd = spread(differences)
    se = None if sd is None else sd / math.sqrt(len(differences))
    return Difference(sum(differences) / len(differences), se, len(differences))


def _cell(results: Sequence[RowResult], key: str) -> str:
    return mean_and_sd([_number(r.metrics.get(key)) for r in results])


class Figure(NamedTuple):
    """One of the issue's targets on the simulator: what was measured and whether it held."""

    name: str
    target: str
    ours: str
    paper: str
    passed: bool | None  # None: not measured (rows missing)
    note: str


def write_report(out: Path, record: ExperimentRecord) -> None:
    """report.md, results.json and the online fine-tuning curve in ``out``."""
    figures = [*check_figures(record), *budget_figures(record)]
    if any(r.table == "V-D" and results for r, results in record.rows):
        plot_online(record, out / FIGURE_ONLINE)
    replace_file(out / REPORT_FILE, render_markdown(record, figures).encode())
    replace_file(out / RESULTS_FILE, json.dumps(results_json(record, figures), indent=2).encode())


def results_json(record: ExperimentRecord, figures: Sequence[Figure]) -> dict[str, Any]:
    return {
        "scale": record.plan.scale,
        "command": record.command,
        "seeds": list(record.seeds),
        "machine": dict(record.machine),
        "plan": record.plan.model_dump(mode="json"),
        "pretrained": dict(record.pretrained),
        "data": [dict(d) for d in record.data],
        "rows": [
            {
                "id": row.id,
                "table": row.table,
                "line": row.line,
                "label": row.label,
                "arch": row.arch,
                "run": row.run.model_dump(mode="json"),
                "paper": PAPER.get((row.line, row.arch)),
                "mean": mean_metrics(results),
                "results": [
                    {
                        "seed": result.seed,
                        "metrics": result.metrics,
                        "wall_s": result.wall_s,
                        "cached": result.cached,
                        "directory": str(result.directory),
                    }
                    for result in results
                ],
            }
            for row, results in record.rows
        ],
        "figures": [f._asdict() for f in figures],
        "table_iv_contrasts": [
            {
                "contrast": c.label,
                "AP0.5": None if c.difference is None else c.difference._asdict(),
                "verdict": c.verdict(),
            }
            for c in table_four_contrasts(record)
        ],
        "stages_s": dict(record.stages_s),
        "estimate_s": dict(record.estimate_s),
        "wall_s": record.wall_s,
        "deviations": list(record.deviations),
    }


# ---------------------------------------------------------------- figures


def check_figures(record: ExperimentRecord) -> list[Figure]:
    """The issue's targets (jrdb-like, DROW3, AP0.5)."""
    steps = _steps(record)
    budget = f"{steps} updates per run" if steps else "the plan's budget"
    labels = record.metrics("I.detector")
    tpr = None if labels is None else _number(labels.get("TPR"))
    tnr = None if labels is None else _number(labels.get("TNR"))
    pretrained = record.ap05("II.pretrained")
    best_pseudo = _best(record, PSEUDO_LINES)
    best_gt = _best(record, GT_LINES)
    bce, huber = record.ap05("IV.bce"), record.ap05("IV.huber")
    loss = paired_difference(record.results("IV.huber"), record.results("IV.bce"), "AP0.5")
    gain = None if pretrained is None or best_pseudo is None else best_pseudo[1] - pretrained
    gap = None if best_pseudo is None or best_gt is None else best_gt[1] - best_pseudo[1]
    kind_detector = (
        "The simulated image detector may be kinder than Faster R-CNN on JRDB (fewer "
        "confident false positives, boxes that fit), so a TPR above the paper's says more "
        "about the simulator than about the method."
    )
    return [
        Figure(
            "Pseudo-label TPR",
            ">= 90 %",
            _fmt(tpr),
            "91.6",
            None if tpr is None else tpr >= 90.0,
            kind_detector
            if tpr is None or tpr >= 90.0
            else "Missed: most wrong positives come from boxes that hold background (a "
            "person half hidden, a confuser scoring above 0.75) or from people whose legs "
            f"merge with what stands behind them. {kind_detector}",
        ),
        Figure(
            "Pseudo-label TNR",
            ">= 99 %",
            _fmt(tnr),
            "99.4",
            None if tnr is None else tnr >= 99.0,
            ""
            if tnr is None or tnr >= 99.0
            else "Missed: negatives are every point outside all boxes, so each person the "
            "detector misses (recall falls below ~50 px box height and under occlusion) "
            "puts their leg points among the negatives.",
        ),
        Figure(
            "Pseudo-label training >= pre-trained + 5",
            ">= +5.0 AP0.5",
            "—"
            if gain is None or best_pseudo is None
            else f"{gain:+.1f} ({best_pseudo[0]} {best_pseudo[1]:.1f} vs {pretrained:.1f})",
            "+7.0 (77.8 vs 70.8)",
            None if gain is None else gain >= 5.0,
            ""
            if gain is None or gain >= 5.0
            else f"Missed at this scale: {budget} (the paper: 40 epochs over 17 sequences); "
            "a short schedule leaves the network far from converged.",
        ),
        Figure(
            "Huberised >= BCE",
            "Huber AP0.5 >= BCE AP0.5 (Table IV)",
            "—" if bce is None or huber is None else f"{huber:.1f} vs {bce:.1f}{_uncertain(loss)}",
            "79.0 vs 77.3",
            None if bce is None or huber is None else huber >= bce,
            ""
            if bce is None or huber is None or huber >= bce
            else f"Missed{_by_how_much(loss)}; the partially Huberised loss caps the gradient "
            "of confidently wrong labels, which matters once training has run long enough "
            f"to fit them ({budget} here).",
        ),
        Figure(
            "Gap to ground-truth training",
            "<= 3.0 AP0.5 (aim)",
            "—"
            if gap is None or best_gt is None or best_pseudo is None
            else f"{gap:.1f} ({best_gt[0]} {best_gt[1]:.1f} vs {best_pseudo[0]} "
            f"{best_pseudo[1]:.1f})",
            f"{PAPER_GT_GAP} (82.9 vs 79.0)",
            None if gap is None else gap <= 3.0,
            ""
            if gap is None or gap <= 3.0
            else "Missed: Table III shows how much of the gap is label noise (the corrected "
            "rows) and how much is fewer labelled points (pseudo-labels cover only people "
            "the camera sees well).",
        ),
    ]


def budget_figures(record: ExperimentRecord) -> list[Figure]:
    """The budget robot's: pseudo-label fine-tuning must gain, and the unseen-points rule
    must beat the release's (one forward camera: most of the scan is never seen)."""
    pretrained, ours = record.ap05("budget.pretrained"), record.ap05("budget.pseudo_ft")
    release = record.ap05("budget.pseudo_ft_release")
    gain = None if pretrained is None or ours is None else ours - pretrained
    rule = paired_difference(
        record.results("budget.pseudo_ft"), record.results("budget.pseudo_ft_release"), "AP0.5"
    )
    return [
        Figure(
            "budget-robot: pseudo-label fine-tuning >= pre-trained + 3",
            ">= +3.0 AP0.5",
            "—" if gain is None else f"{gain:+.1f} ({ours:.1f} vs {pretrained:.1f})",
            "—",
            None if gain is None else gain >= 3.0,
            "" if gain is None or gain >= 3.0 else _missed_gain(record, 3.0 - gain),
        ),
        Figure(
            "budget-robot: unseen points ignored >= negative (release)",
            "ours AP0.5 >= release AP0.5",
            "—"
            if ours is None or release is None
            else f"{ours:.1f} vs {release:.1f}" + _uncertain(rule),
            "—",
            None if ours is None or release is None else ours >= release,
            "",
        ),
    ]


def _missed_gain(record: ExperimentRecord, short: float) -> str:
    results = record.results("budget.pseudo_ft")
    sd = spread([_number(r.metrics.get("AP0.5")) for r in results])
    if sd is None:
        return f"Missed by {short:.1f}, on one seed."
    return (
        f"Missed by {short:.1f} on the mean of {len(results)} seeds whose AP0.5 spreads by "
        f"{sd:.1f} (sd)."
    )


class Contrast(NamedTuple):
    """Two rows' AP0.5 paired by seed, and what the difference resolves."""

    label: str
    difference: Difference | None

    def verdict(self) -> str:
        if self.difference is None:
            return "not measured"
        if self.difference.se is None:
            return "one seed: not resolved"
        return resolution(self.difference)


def table_four_contrasts(record: ExperimentRecord) -> list[Contrast]:
    """Table IV's loss and mixup, each at both levels of the other (``TABLE_IV_CONTRASTS``)."""
    return [
        Contrast(label, paired_difference(record.results(a), record.results(b), "AP0.5"))
        for label, a, b in TABLE_IV_CONTRASTS
    ]


def signed(difference: Difference) -> str:
    """ "+1.2 ± 0.8" (the standard error), or "+1.2" for one seed."""
    if difference.se is None:
        return f"{difference.mean:+.1f}"
    return f"{difference.mean:+.1f} ± {difference.se:.1f}"


def _uncertain(difference: Difference | None) -> str:
    """ "; difference +1.2 ± 0.8 (standard error ...)", empty for one seed."""
    if difference is None or difference.se is None:
        return ""
    return (
        f"; difference {signed(difference)} (standard error over {difference.seeds} paired seeds)"
    )


def resolution(difference: Difference) -> str:
    """Whether a seeded difference stands out of its noise (two standard errors)."""
    assert difference.se is not None, "one seed resolves nothing"
    if abs(difference.mean) <= 2 * difference.se:
        return "within two standard errors: not resolved"
    return "more than two standard errors"


def _by_how_much(difference: Difference | None) -> str:
    if difference is None or difference.se is None:
        return ": one seed per row, so the two differ by an unknown share of run-to-run noise"
    return f" by {-difference.mean:.1f} points over {difference.seeds} seeds, " + resolution(
        difference
    )


def _best(record: ExperimentRecord, lines: Sequence[str]) -> tuple[str, float] | None:
    found = [(line, ap) for line in lines if (ap := record.ap05(line)) is not None]
    return max(found, key=lambda item: item[1]) if found else None


def _steps(record: ExperimentRecord) -> int | None:
    found = record.metrics("II.pseudo")
    return None if found is None else found.get("steps")


# ---------------------------------------------------------------- markdown


def _title_and_intro(plan: ExperimentPlan) -> list[str]:
    if isinstance(plan.jrdb.train, DatasetSpec):
        return [
            f"# The paper's experiments on JRDB (scale `{plan.scale}`)",
            "Jia et al., *Self-Supervised Person Detection in 2D Range Data using a Calibrated "
            "Camera* (ICRA 2021), Tables I-IV and section V-D, on JRDB. Our numbers are "
            "percent on the held-out JRDB sequences; the budget-robot rows are simulated.",
        ]
    return [
        f"# The paper's experiments on the simulator (scale `{plan.scale}`)",
        "Jia et al., *Self-Supervised Person Detection in 2D Range Data using a Calibrated "
        "Camera* (ICRA 2021), Tables I-IV and section V-D, on simulated data. Our numbers "
        "are percent on held-out jrdb-like sequences (other seeds than the training ones); "
        "the paper's are on JRDB.",
    ]


def render_markdown(record: ExperimentRecord, figures: Sequence[Figure]) -> str:
    plan = record.plan
    real = isinstance(plan.jrdb.train, DatasetSpec)
    truth = "annotations" if real else "simulator's truth"
    parts = [
        *_title_and_intro(plan),
        f"```\n{record.command}\n```",
        _setup(record),
        _table_one(record),
        _ap_table(
            record,
            "II",
            "Table II: trained with different supervision",
            "Supervision",
            "Every row but the pre-trained one trains on the "
            f"{'JRDB' if real else 'jrdb-like'} training split.",
        ),
        _ap_table(
            record,
            "III",
            f"Table III: pseudo-labels corrected with the {truth}",
            "Supervision",
            "From scratch like the paper's, bar the last row. FP: pseudo positive or "
            "regression-only points whose true class differs; FN: pseudo negatives that are "
            "not true negatives; both become ignored (the release's pl_correction_level).",
        ),
        _ap_table(
            record,
            "IV",
            "Table IV: robust training on pseudo-labels",
            "Training scheme",
            "From the pre-trained model (the paper: from scratch)."
            if plan.robust_init == "pretrained"
            else "From scratch, as the paper.",
        ),
        _contrasts(table_four_contrasts(record)),
        _online(record),
        _budget(record),
        _figures(figures),
        _timings(record),
    ]
    return "\n\n".join(parts) + "\n"


def _setup(record: ExperimentRecord) -> str:
    plan = record.plan
    machine = ", ".join(f"{k}: {v}" for k, v in record.machine.items())
    data = _markdown_table(
        ["split", "sequences x seconds", "frames", "people per scan", "visible to the LiDAR"],
        [
            [
                str(d["role"]),
                (
                    f"{d['sequences']} x {d['seconds']:g} s ({d['name']})"
                    if "seconds" in d
                    else f"{d['sequences']} sequences of {d['dataset']} ({d['name']})"
                ),
                str(d["frames"]),
                _fmt((d.get("stats") or {}).get("people_per_scan"), 1, scale=1.0),
                _fmt((d.get("stats") or {}).get("lidar_visible"), scale=100.0),
            ]
            for d in record.data
        ],
    )
    pre = record.pretrained
    pretrained = f"`{pre.get('path')}` (sha256 {str(pre.get('sha256', ''))[:12]}, {pre.get('how')})"
    budget = (
        f"DROW3 {plan.epochs} epoch(s) per run"
        + (f" (at most {plan.max_steps} steps)" if plan.max_steps else "")
        + ", batch 8, "
        + (
            f"{plan.cutouts_per_scan} cutouts per scan"
            if plan.cutouts_per_scan
            else "every cutout of a scan"
        )
        + (f"; DR-SPAAM {plan.dr_spaam_epochs} epochs" if plan.dr_spaam_epochs else "")
    )
    lines = [
        "## Setup",
        f"Machine: {machine}.",
        f"Pre-trained model: {pretrained}.",
        f"Training: {budget}; {_seeds_text(record.seeds)}.",
        data,
    ]
    if record.deviations:
        lines += ["Deviations from the paper:", "\n".join(f"- {d}" for d in record.deviations)]
    return "\n\n".join(lines)


def _seeds_text(seeds: Sequence[int]) -> str:
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    return (
        f"seeds {', '.join(map(str, seeds))}: each training row is the mean ± sample sd over "
        "them (the data are the same; the seed draws the initial order, batches and mixup)"
    )


def _table_one(record: ExperimentRecord) -> str:
    rows = []
    for row, results in record.rows:
        if row.table != "I":
            continue
        m = mean_metrics(results) or {}
        paper = PAPER.get((row.line, row.arch))
        rows.append(
            [
                row.label,
                _fmt(_number(m.get("TPR"))),
                _fmt(_number(m.get("TNR"))),
                str(m.get("pseudo_labels", "—")),
                "—" if paper is None else f"{paper[0]:.1f}",
                "—" if paper is None else f"{paper[1]:.1f}",
            ]
        )
    table = _markdown_table(
        ["Bounding boxes", "TPR", "TNR", "pseudo-labels", "paper TPR", "paper TNR"], rows
    )
    figure = f"![distance distribution of pseudo-labels and annotations]({FIGURE_DISTANCES})"
    return (
        "## Table I: accuracy of pseudo-labels on the training split\n\n"
        f"{table}\n\nFig. 3, distances of pseudo-labels and annotations:\n\n{figure}"
    )


def _archs(record: ExperimentRecord, table: Table) -> list[ArchName]:
    present = {row.arch for row, _ in record.rows if row.table == table}
    return [a for a in ("drow3", "dr_spaam") if a in present]


def _ap_table(
    record: ExperimentRecord, table: Table, title: str, first_column: str, note: str
) -> str:
    archs = _archs(record, table)
    lines: dict[str, str] = {}
    for row, _ in record.rows:
        if row.table == table:
            lines.setdefault(row.line, row.label)
    header = [first_column]
    for arch in archs:
        name = ARCH_TITLES[arch]
        header += [f"{name} AP0.3", "AP0.5", "peak F1", "EER", "paper AP0.3", "paper AP0.5"]
    body = []
    for line, label in lines.items():
        cells = [label]
        for arch in archs:
            results = record.results(line, arch)
            paper = PAPER.get((line, arch))
            cells += [
                *(_cell(results, key) for key in ("AP0.3", "AP0.5", "peak_F1", "EER")),
                "—" if paper is None else f"{paper[0]:.1f}",
                "—" if paper is None else f"{paper[1]:.1f}",
            ]
        body.append(cells)
    return f"## {title}\n\n{note}\n\n{_markdown_table(header, body)}"


def _contrasts(contrasts: Sequence[Contrast]) -> str:
    def cell(d: Difference | None) -> str:
        return "—" if d is None else signed(d)

    table = _markdown_table(
        ["contrast (AP0.5)", "difference", "seeds", "resolved"],
        [
            [
                c.label,
                cell(c.difference),
                str(c.difference.seeds if c.difference else 0),
                c.verdict(),
            ]
            for c in contrasts
        ],
    )
    return (
        "Table IV's contrasts, paired by seed: the mean difference ± its standard error over "
        f"the seeds both rows ran (rounds take their loss and mixup from these).\n\n{table}"
    )


def online_curves(record: ExperimentRecord) -> dict[str, dict[int, list[float | None]]]:
    """Per V-D line, each evaluated update's AP0.5 of every seed."""
    curves: dict[str, dict[int, list[float | None]]] = {}
    for row, results in record.rows:
        if row.table != "V-D":
            continue
        for result in results:
            for point in result.metrics["curve"]:
                at = curves.setdefault(row.line, {}).setdefault(point["updates"], [])
                at.append(_number(point.get("AP0.5")))
    return curves


def _online(record: ExperimentRecord) -> str:
    curves = online_curves(record)
    labels = {row.line: row.label for row, _ in record.rows if row.table == "V-D"}
    updates = sorted({u for curve in curves.values() for u in curve})
    table = _markdown_table(
        ["updates", *(f"AP0.5, {labels[line]}" for line in labels)],
        [
            [str(u), *(mean_and_sd(curves.get(line, {}).get(u, [])) for line in labels)]
            for u in updates
        ],
    )
    plan = record.plan
    return (
        "## V-D: online fine-tuning with pseudo-labels\n\n"
        "DROW3 from the pre-trained model, lr 5e-5, batch 8, partially Huberised loss, one "
        f"pass (at most {plan.online_updates} updates); AP0.5 on the first "
        f"{plan.online_test_sequences} test sequence(s). Paper: {PAPER_ONLINE}.\n\n"
        f"{table}\n\n![AP0.5 against updates]({FIGURE_ONLINE})"
    )


def _budget(record: ExperimentRecord) -> str:
    rows = []
    for row, results in record.rows:
        if row.table != "budget":
            continue
        rows.append([row.label, *(_cell(results, k) for k in ("AP0.3", "AP0.5", "peak_F1", "EER"))])
    table = _markdown_table(["DROW3 on budget-robot", "AP0.3", "AP0.5", "peak F1", "EER"], rows)
    return (
        "## budget-robot: a forward pinhole camera (not in the paper)\n\n"
        "400-beam triangulation scanner over 360 degrees, one 90-degree camera: most scan "
        "points are never seen by the camera. Ours ignores them; the release's rule makes "
        "them negatives, so people behind the robot are taught as background.\n\n"
        f"{table}"
    )


def _figures(figures: Sequence[Figure]) -> str:
    def verdict(passed: bool | None) -> str:
        return "not measured" if passed is None else ("pass" if passed else "**miss**")

    table = _markdown_table(
        ["figure", "target", "ours", "paper", "result"],
        [[f.name, f.target, f.ours, f.paper, verdict(f.passed)] for f in figures],
    )
    notes = [f"- {f.name}: {f.note}" for f in figures if f.note]
    title = "## Figures (DROW3, AP0.5; jrdb-like unless named)"
    return "\n\n".join([title, table, "\n".join(notes)])


def _timings(record: ExperimentRecord) -> str:
    rows = [[stage, f"{seconds:.0f}"] for stage, seconds in record.stages_s.items()]
    for row, results in record.rows:
        if not results:
            rows.append([row.id, "not run"])
        for result in results:
            spent = " + ".join(f"{k} {v:.0f}" for k, v in result.wall_s.items())
            seed = f" (seed {result.seed})" if len(results) > 1 else ""
            rows.append([row.id + seed, spent + (" (cached)" if result.cached else "")])
    estimate = sum(record.estimate_s.values())
    return (
        "## Wall time per stage (s)\n\n"
        f"This invocation: {record.wall_s:.0f} s; the estimate of every row and seed on this "
        f"CPU (`experiments.cost`, measured as it started): {estimate:.0f} s. Cached rows show "
        "the time of the run that made them; rows "
        "that are the same run show it once per row.\n\n"
        + _markdown_table(["stage or row", "seconds"], rows)
    )


def _markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def _number(value: Any) -> float | None:
    if isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    return None


def _fmt(value: Any, digits: int = 1, *, scale: float = 1.0) -> str:
    number = _number(value)
    return "—" if number is None else f"{scale * number:.{digits}f}"


# ---------------------------------------------------------------- plots


def plot_online(record: ExperimentRecord, path: Path) -> None:
    """AP0.5 against the number of updates, one line per sample order (the paper's V-D
    figure), and the pre-trained model's AP0.5 as a dashed line."""
    # Imported here: only the report draws, so the experiment's other modules start faster.
    import matplotlib.pyplot as plt

    from common.figures import save_figure

    fig, ax = plt.subplots(figsize=(7, 4))
    start: float | None = None
    labels = {row.line: row.label for row, _ in record.rows if row.table == "V-D"}
    for line, curve in online_curves(record).items():
        points = [
            (u, sum(aps) / len(aps), spread(aps))
            for u, values in sorted(curve.items())
            if (aps := [v for v in values if v is not None])
        ]
        xs, ys = [u for u, _, _ in points], [m for _, m, _ in points]
        (drawn,) = ax.plot(xs, ys, marker="o", label=labels[line])
        sds = [sd for _, _, sd in points]
        if all(sd is not None for sd in sds):
            low = [m - (sd or 0.0) for m, sd in zip(ys, sds, strict=True)]
            high = [m + (sd or 0.0) for m, sd in zip(ys, sds, strict=True)]
            ax.fill_between(xs, low, high, color=drawn.get_color(), alpha=0.2, lw=0)
        start = ys[0] if xs and xs[0] == 0 else start
    if start is not None:
        ax.axhline(start, color="gray", ls="--", lw=0.75, label="pre-trained")
    ax.set_xlabel("updates (batch 8)")
    ax.set_ylabel("AP0.5 (%)")
    ax.set_title("online fine-tuning of the pre-trained DROW3 on pseudo-labels")
    ax.legend()
    save_figure(fig, path, dpi=100)
