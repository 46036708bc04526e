"""The tables' statistics over seeds: a mean and spread (documents.py stores them per cell);
and, from a table's document as read back from its JSON file, a row's figure seed by seed,
changes paired by seed, FedSkill's standing against the best baseline, and Kendall's tau
against the paper's ordering (render_comparisons.py writes them as text)."""

from __future__ import annotations

import statistics
from dataclasses import dataclass
from typing import Any, Callable

from scipy.stats import kendalltau

from .cells import METRICS


def spread(values: list[float]) -> dict[str, Any]:
    """Mean and sample standard deviation (None below two values) of ``values``."""
    return {
        "mean": statistics.fmean(values) if values else None,
        "std": statistics.stdev(values) if len(values) > 1 else None,
        "n": len(values),
    }


def seed_values(document: dict[str, Any], row: dict[str, Any], metric: str) -> dict[int, float]:
    """The row's figure for ``metric`` of every finished seed."""
    runs = document["cells"][row["cell"]]["runs"]
    return {run["seed"]: run["metrics"][row["average"]][metric] for run in runs if run["status"] == "done"}


def common_seeds(document: dict[str, Any], rows: list[dict[str, Any]]) -> list[int]:
    """The seeds that every row with a result has finished."""
    finished = [set(seeds) for r in rows if (seeds := seed_values(document, r, METRICS[0]))]
    return sorted(set.intersection(*finished)) if finished else []


def common_mean(row: dict[str, Any], *, document: dict[str, Any], metric: str, seeds: list[int]) -> float | None:
    """The row's mean over ``seeds`` (None without seeds, or for a row without a result)."""
    values = seed_values(document, row, metric)
    if not seeds or not values:
        return None
    return statistics.fmean(values[seed] for seed in seeds)


def paper_mean(row: dict[str, Any], *, metric: str) -> float | None:
    """The mean of the paper's printed "mean±std" for the row (None: the paper has no figure)."""
    return None if row["paper"] is None else float(row["paper"][metric].split("±")[0])


@dataclass(frozen=True)
class PairedChange:
    """after − before, seed by seed: the mean of the per-seed changes and, over two seeds or
    more, their sample standard deviation (a seed is the same data in both, so the pairs share
    its noise)."""

    mean: float
    std: float | None


def paired_change(before: dict[int, float], after: dict[int, float], *, seeds: list[int]) -> PairedChange:
    changes = [after[seed] - before[seed] for seed in seeds]
    return PairedChange(statistics.fmean(changes), statistics.stdev(changes) if len(changes) > 1 else None)


@dataclass(frozen=True)
class PairedMeans:
    """Two rows over the seeds both have finished: each one's mean, and the change between them."""

    seeds: int  # how many seeds both have
    before: float
    after: float
    change: PairedChange


def paired_means(
    document: dict[str, Any], before: dict[str, Any], after: dict[str, Any], metric: str
) -> PairedMeans | None:
    """``before`` and ``after`` over the seeds both have (None: they have none in common)."""
    first, second = (seed_values(document, row, metric) for row in (before, after))
    seeds = sorted(set(first) & set(second))
    if not seeds:
        return None
    mean_before, mean_after = (statistics.fmean(values[s] for s in seeds) for values in (first, second))
    return PairedMeans(len(seeds), mean_before, mean_after, paired_change(first, second, seeds=seeds))


@dataclass(frozen=True)
class Standing:
    """FedSkill against the best baseline by one measure (ours over common seeds, or the paper's)."""

    value: float | None  # FedSkill's
    best: dict[str, Any] | None  # the best baseline's row
    best_value: float | None
    rank: int | None  # FedSkill's among the rows with a value, 1 = best; None without its value or a baseline's
    ranked: int | None  # how many rows have a value, when there is a rank


def standing(
    fedskill: dict[str, Any],
    baselines: list[dict[str, Any]],
    rows: list[dict[str, Any]],
    value: Callable[[dict[str, Any]], float | None],
) -> Standing:
    """FedSkill's ``value``, the best baseline by it, and FedSkill's rank among ``rows``."""
    mine = value(fedskill)
    measured = [(v, i) for i, r in enumerate(baselines) if (v := value(r)) is not None]
    if not measured:
        return Standing(mine, None, None, None, None)
    best_value, best = max(measured)
    if mine is None:
        return Standing(mine, baselines[best], best_value, None, None)
    rank = 1 + sum(1 for r in rows if (v := value(r)) is not None and v > mine)
    ranked = sum(1 for r in rows if value(r) is not None)
    return Standing(mine, baselines[best], best_value, rank, ranked)


@dataclass(frozen=True)
class Agreement:
    """How our ordering of some rows agrees with the paper's, by one metric."""

    compared: int  # the rows that have both our mean and the paper's figure
    tau: float | None  # Kendall's tau-b; None below two rows compared
    p: float | None  # scipy's two-sided p-value for no association
    first_ours: str | None  # the label of our best row
    first_paper: str | None  # the label of the paper's best row


def ordering_agreement(
    document: dict[str, Any], rows: list[dict[str, Any]], metric: str, seeds: list[int]
) -> Agreement:
    """Kendall's tau-b between our means over ``seeds`` and the paper's figures, over the rows
    that have both."""
    pairs = [
        (ours, paper, r["label"])
        for r in rows
        if (ours := common_mean(r, document=document, metric=metric, seeds=seeds)) is not None
        and (paper := paper_mean(r, metric=metric)) is not None
    ]
    if len(pairs) < 2:
        return Agreement(len(pairs), None, None, None, None)
    tau = kendalltau([pair[0] for pair in pairs], [pair[1] for pair in pairs])
    first_ours, first_paper = (max(pairs, key=lambda pair: pair[i])[2] for i in (0, 1))
    return Agreement(len(pairs), tau.statistic, tau.pvalue, first_ours, first_paper)
