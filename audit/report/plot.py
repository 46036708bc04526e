"""The report's figure: cumulative epsilon per round, one panel per client, as a PNG.

One panel per client, because clients with the same settings have the same curve: drawn on
one axes they would hide each other. In each panel the recomputed curve is dashed with
markers over the solid reported one, so that each stays visible where the two agree.
"""

from __future__ import annotations

import io
from typing import TYPE_CHECKING

from .model import PrivacyReport

if TYPE_CHECKING:
    from matplotlib.figure import Figure

COLUMNS = 3  # panels per row
REPORTED, RECOMPUTED, TARGET = "reported by the trainer", "recomputed by the audit (PLD)", "target"


def epsilon_figure(report: PrivacyReport) -> "Figure":
    """The figure, drawn without pyplot's global state: one axes per client with a history."""
    # Imported here: only a report with a plot needs matplotlib, not the audit.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator

    clients = [client for client in report.clients if client.history]
    columns = min(COLUMNS, max(len(clients), 1))
    rows = -(-len(clients) // columns)
    figure = Figure(figsize=(3.6 * columns, 2.4 * rows + 0.9), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axes_grid = figure.subplots(rows, columns, squeeze=False, sharex=True, sharey=True)
    for axes, client in zip(axes_grid.flat, clients):
        rounds = [point.round for point in client.history]
        # Wide and pale under the dashes: where the two agree, both stay visible.
        axes.plot(
            rounds, [p.reported for p in client.history], color="tab:blue", linewidth=5, alpha=0.45, label=REPORTED
        )
        axes.plot(
            rounds,
            [p.recomputed_pld for p in client.history],
            color="tab:orange",
            linestyle="--",
            marker="x",
            markersize=5,
            label=RECOMPUTED,
        )
        if report.target_epsilon is not None:
            axes.axhline(report.target_epsilon, color="black", linewidth=1, linestyle=":", label=TARGET)
        axes.set_title(f"client {client.client}", fontsize=10)
        axes.xaxis.set_major_locator(MaxNLocator(integer=True))
        axes.set_xlim(left=0.5)  # rounds are numbered from 1: no tick at a round 0
        axes.set_ylim(bottom=0)
        axes.grid(alpha=0.3)
    for axes in axes_grid.flat[len(clients) :]:
        axes.set_visible(False)
    figure.supxlabel("round")
    figure.supylabel("cumulative epsilon" + (f" at delta {report.delta:g}" if report.delta else ""))
    handles, labels = axes_grid.flat[0].get_legend_handles_labels()
    figure.legend(handles, labels, loc="outside upper center", ncol=len(labels), fontsize="small")
    return figure


def plot_epsilon(report: PrivacyReport) -> bytes:
    """The figure as PNG bytes."""
    buffer = io.BytesIO()
    epsilon_figure(report).savefig(buffer, format="png")
    return buffer.getvalue()
