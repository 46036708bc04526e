"""The Markdown sections after the tables, which compare rows: where FedSkill stands against
the best baseline, whether our orderings agree with the paper's, what epsilon 8 costs, and
each Table 4 change against the base model. The numbers come from stats.py."""

from __future__ import annotations

import functools
from typing import Any

from .cells import DATASET_NAMES, DP_EPSILON, FEDSKILL, METRIC_NAMES, METRICS
from .stats import (
    PairedChange,
    Standing,
    common_mean,
    common_seeds,
    ordering_agreement,
    paired_change,
    paired_means,
    paper_mean,
    seed_values,
    standing,
)


def _change_text(change: PairedChange) -> str:
    return f"{change.mean:+.4f}" if change.std is None else f"{change.mean:+.4f} ± {change.std:.4f}"


def _rank_text(place: Standing) -> str:
    return "—" if place.rank is None else f"{place.rank} of {place.ranked}"


def _value_text(value: float | None) -> str:
    return "missing" if value is None else f"{value:.4f}"


def _paired_figure(document: dict[str, Any], before: dict[str, Any], after: dict[str, Any], metric: str) -> str:
    """ "mean before → mean after (change ± spread, n)" over the seeds both rows have."""
    means = paired_means(document, before, after, metric)
    if means is None:
        return "missing"
    count = "" if means.seeds == len(document["seeds"]) else f", n = {means.seeds}"
    return f"{means.before:.4f} → {means.after:.4f} ({_change_text(means.change)}{count})"


def standing_lines(document: dict[str, Any], methods: dict[str, list[dict[str, Any]]]) -> list[str]:
    """FedSkill (clustered, local) against the best baseline, per dataset (``methods``: its name -> its
    non-DP rows) and metric, ours and the paper's."""
    lines = [
        "",
        "## Where FedSkill stands",
        "",
        "FedSkill (clustered prototypes, the clients' local models) against the best baseline (BC, GAIL, "
        "ACIL, ConvBC under FedAvg or FedProx) of the same dataset; rank among all non-DP rows (1 = best). "
        "Ours are means over the seeds that every non-DP row with a result has finished (column seeds), "
        "so that every row is compared on the same data. FedSkill − best is the mean of the per-seed "
        "differences ± their sample standard deviation (each seed is the same data for both rows): a "
        "difference within its spread is within the noise of the seeds.",
        "",
        "| Dataset | Metric | FedSkill | best baseline | FedSkill − best | rank | seeds "
        "| paper: FedSkill − best | paper: rank |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for dataset, rows in methods.items():
        fedskill = next(r for r in rows if r["label"] == FEDSKILL.name)
        baselines = [r for r in rows if document["cells"][r["cell"]]["kind"] != "fedskill"]
        common = common_seeds(document, rows)
        for metric in METRICS:
            ours_mean = functools.partial(common_mean, document=document, metric=metric, seeds=common)
            ours = standing(fedskill, baselines, rows, ours_mean)
            difference = "—"
            if ours.best is not None and ours.value is not None:
                best_seeds, fedskill_seeds = (seed_values(document, r, metric) for r in (ours.best, fedskill))
                difference = _change_text(paired_change(best_seeds, fedskill_seeds, seeds=common))
            paper = standing(fedskill, baselines, rows, functools.partial(paper_mean, metric=metric))
            paper_difference = "—"
            if paper.value is not None and paper.best_value is not None:
                paper_difference = f"{paper.value - paper.best_value:+.4f}"
            best_text = "missing" if ours.best is None else f"{ours.best['label']} {ours.best_value:.4f}"
            lines.append(
                f"| {dataset} | {METRIC_NAMES[metric]} | {_value_text(ours.value)} | {best_text} "
                f"| {difference} | {_rank_text(ours)} | {', '.join(map(str, common)) or 'none in common'} "
                f"| {paper_difference} | {_rank_text(paper)} |"
            )
    return lines


def ordering_lines(document: dict[str, Any], groups: dict[str, list[dict[str, Any]]]) -> list[str]:
    """How well our ordering of the rows agrees with the paper's: Kendall's tau-b between our means
    (over the seeds every row has) and the paper's, per group of rows and metric."""
    lines = [
        "",
        "## Do the orderings agree with the paper's?",
        "",
        "Kendall's tau-b between our means (over the seeds every row with a result has) and "
        "the paper's, over the rows that have both: 1 is the same ordering, 0 none in common, -1 the "
        "reverse; p is scipy's two-sided p-value for no association.",
        "",
        "| Rows | Metric | rows compared | Kendall's tau | p | first, ours | first, paper |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, rows in groups.items():
        seeds = common_seeds(document, rows)
        for metric in METRICS:
            agreement = ordering_agreement(document, rows, metric, seeds)
            if agreement.tau is None:
                lines.append(f"| {name} | {METRIC_NAMES[metric]} | {agreement.compared} | — | — | — | — |")
                continue
            lines.append(
                f"| {name} | {METRIC_NAMES[metric]} | {agreement.compared} | {agreement.tau:+.2f} "
                f"| {agreement.p:.2g} | {agreement.first_ours} | {agreement.first_paper} |"
            )
    return lines


def dp_cost_lines(document: dict[str, Any]) -> list[str]:
    """Each epsilon-8 row against the same method without DP: what the privacy costs."""
    lines = [
        "",
        f"## What epsilon {DP_EPSILON:g} costs",
        "",
        f"Each method at epsilon {DP_EPSILON:g} against itself without DP (the same FedAvg cell, "
        f"secure aggregation in both), means over the seeds both have (n, when fewer than "
        f"{len(document['seeds'])}); the change is the mean of the per-seed changes ± their sample "
        f"standard deviation; a negative change: DP costs that much.",
        "",
        "| Dataset | Method | " + " | ".join(f"{METRIC_NAMES[m]} no DP → DP (change)" for m in METRICS) + " |",
        "|---|---|" + "---|" * len(METRICS),
    ]
    by_label = {
        (document["cells"][r["cell"]]["dataset"], r["label"]): r for r in document["rows"] if r["group"] == "methods"
    }
    for row in (r for r in document["rows"] if r["group"] == "dp"):
        dataset = document["cells"][row["cell"]]["dataset"]
        plain = by_label[dataset, row["label"].removesuffix(f", epsilon {DP_EPSILON:g}")]
        figures = [_paired_figure(document, plain, row, metric) for metric in METRICS]
        lines.append(f"| {DATASET_NAMES[dataset]} | {plain['label']} | {' | '.join(figures)} |")
    return lines


def ablation_lines(document: dict[str, Any]) -> list[str]:
    """Each Table 4 row against the base model, paired by seed, beside the paper's change."""
    base, *changed = document["rows"]
    lines = [
        "",
        "## Each change against the base model",
        "",
        "Each row against the base model, means over the seeds both have (n, when fewer than "
        f"{len(document['seeds'])}); the change is the mean of the per-seed changes ± their sample "
        "standard deviation (a seed is the same data for both); the paper's change is its row's "
        "mean minus its base model's.",
        "",
        "| Row | " + " | ".join(f"{METRIC_NAMES[m]} base → row (change) | paper" for m in METRICS) + " |",
        "|---|" + "---|---|" * len(METRICS),
    ]
    for row in changed:
        figures = []
        for metric in METRICS:
            paper_base, paper_row = (paper_mean(r, metric=metric) for r in (base, row))
            paper_change = "—" if paper_base is None or paper_row is None else f"{paper_row - paper_base:+.4f}"
            figures += [_paired_figure(document, base, row, metric), paper_change]
        lines.append(f"| {row['label']} | {' | '.join(figures)} |")
    return lines
