"""Part 4, prototype usage: how often each prototype is the top one over the site's test steps.

At every step of the site's test trajectories the metrics are computed on, the top
prototype is the one with the largest skill weight (the nearest to the step's
representation; ties: the lower index). A prototype that is never the top one at any test
step takes little part in the site's decisions, and one no training segment is nearest to
("unused" in the heat maps) explains none of its data: dead prototypes are a known failure of
the paper's summed losses (docs/fedskill.md). Two prototypes projected onto the same
training segment are the same vector; the lower one takes every tie, so the other is never
the top one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fedskill.data.windows import stacked_windows
from fedskill.explain.site import Site


@dataclass(frozen=True, eq=False)
class Usage:
    test_counts: np.ndarray  # (k,) test steps at which each prototype is the top one
    training_share: np.ndarray  # (k,) share of training segments nearest to each prototype

    @property
    def test_steps(self) -> int:
        return int(self.test_counts.sum())

    @property
    def never_top(self) -> list[int]:
        """Prototypes that are the top one at no test step."""
        return np.flatnonzero(self.test_counts == 0).tolist()

    @property
    def unused(self) -> list[int]:
        """Prototypes no training segment is nearest to."""
        return np.flatnonzero(self.training_share == 0).tolist()


def top_prototype_per_test_step(site: Site) -> np.ndarray:
    """(steps,): the top prototype at every step of the evaluated test trajectories."""
    trajectories = site.evaluated_test_trajectories
    if not trajectories:
        return np.zeros(0, dtype=np.int64)
    with torch.no_grad():
        similarity = site.model(torch.from_numpy(stacked_windows(trajectories, site.m))).similarity
    return similarity.argmax(-1).numpy()


def prototype_usage(site: Site) -> Usage:
    top = top_prototype_per_test_step(site)
    return Usage(np.bincount(top, minlength=site.k), site.training_share)


def usage_figure(usage: Usage, labels: list[str]) -> Figure:
    k = len(usage.test_counts)
    fig = Figure(figsize=(max(6.0, 0.45 * k + 2), 4.2), layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    positions = np.arange(k)
    share = usage.test_counts / max(usage.test_steps, 1)
    ax.bar(positions - 0.2, share, width=0.4, color="tab:blue", label="test steps where it is the top prototype")
    ax.bar(
        positions + 0.2, usage.training_share, width=0.4, color="tab:orange", label="training segments nearest to it"
    )
    for i in usage.never_top:
        ax.text(i, 0.005, "never top", rotation=90, ha="center", va="bottom", fontsize=7, color="tab:red")
    ax.set_xticks(positions, [f"p{i}\n{label}" for i, label in enumerate(labels)], fontsize=6)
    ax.set_ylabel("share")
    ax.legend(fontsize=8)
    never = ", ".join(f"p{i}" for i in usage.never_top) or "none"
    ax.set_title(f"Prototype usage over {usage.test_steps} test steps; never the top one: {never}", fontsize=10)
    return fig
