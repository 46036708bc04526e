"""Part 5, the training curves: the site's loss terms and validation metrics after every round,
and, in a DP run, the epsilon it had spent after each round.

The loss terms and the metrics are what the site recorded during training
(``fedskill.training_curves``: the model it started each next round from, on its own
training segments and validation trajectories); the epsilon is the cumulative one of the
site's ``dp_round`` ledger entries, not recorded twice. Falling terms show what the rounds
optimised; a clustering or evidence term that stalls while imitation falls is the sign of
prototypes drifting away from the data; a validation metric that peaks and falls, of
overfitting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from audit.ledger import read_entries
from audit.schema import LEDGER_FILE, TRAINING_CURVES_FILE, LedgerKind, client_file
from fedskill.explain.site import Site
from fedskill.metrics import METRIC_NAMES
from fedskill.training_curves import LOSS_TERMS, CurvePoint, read_training_curves

TERM_TITLES = {
    "imitation": "L_im (imitation)",
    "clustering": "L_c (clustering)",
    "evidence": "L_e (evidence)",
    "diversity": "L_d (diversity)",
    "total": "L (weighted total)",
}


@dataclass(frozen=True)
class Curves:
    points: list[CurvePoint]  # by round
    epsilon: list[tuple[int, float]]  # (round, cumulative epsilon after it), by round; empty without DP
    target_epsilon: float | None

    @property
    def empty(self) -> bool:
        return not self.points and not self.epsilon


def epsilon_per_round(site: Site) -> list[tuple[int, float]]:
    """The site's cumulative epsilon after each round, from its dp_round ledger entries (a
    round re-run after a resume: its last entry)."""
    spent = {
        entry["round"]: float(entry["epsilon"])
        for entry in read_entries(site.run_dir / LEDGER_FILE)
        if entry["kind"] == LedgerKind.DP_ROUND and entry["client"] == site.client.id
    }
    return sorted(spent.items())


def training_curves(site: Site) -> Curves:
    return Curves(
        points=read_training_curves(site.run_dir / client_file(site.client.id, TRAINING_CURVES_FILE)),
        epsilon=epsilon_per_round(site),
        target_epsilon=site.config.dp.epsilon,
    )


def curves_figure(curves: Curves) -> Figure:
    panels = (len(LOSS_TERMS) + 1 if curves.points else 0) + (1 if curves.epsilon else 0)
    columns = min(panels, 4)
    rows = -(-panels // columns)
    fig = Figure(figsize=(3.2 * columns, 2.6 * rows + 0.5), layout="constrained")
    FigureCanvasAgg(fig)
    axes = list(fig.subplots(rows, columns, squeeze=False).flat)
    for ax in axes[panels:]:
        ax.set_visible(False)
    rounds = [point.round for point in curves.points]
    if curves.points:
        for ax, term in zip(axes, LOSS_TERMS):
            ax.plot(rounds, [point.loss[term] for point in curves.points], marker=".", color="tab:blue")
            ax.set_title(TERM_TITLES[term], fontsize=9)
        metrics_ax = axes[len(LOSS_TERMS)]
        validated = [point for point in curves.points if point.validation is not None]
        for name in METRIC_NAMES:
            metrics_ax.plot(
                [point.round for point in validated],
                [point.validation[name] for point in validated if point.validation is not None],
                marker=".",
                label=name,
            )
        metrics_ax.set_title("validation metrics (global model)", fontsize=9)
        metrics_ax.legend(fontsize=7)
    if curves.epsilon:
        ax = axes[panels - 1]
        ax.plot(*np.array(curves.epsilon).T, marker=".", color="tab:purple", label="spent")
        if curves.target_epsilon is not None:
            ax.axhline(curves.target_epsilon, color="black", ls=":", lw=1, label="target")
        highest = max([value for _, value in curves.epsilon] + [curves.target_epsilon or 0.0])
        ax.set_ylim(0, highest * 1.1)  # room above the target line
        ax.set_title("epsilon spent (cumulative, from the ledger)", fontsize=9)
        ax.legend(fontsize=7)
    for ax in axes[:panels]:
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_xlabel("round", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle("Training curves of this site, after each round", fontsize=10)
    return fig
