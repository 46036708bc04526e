"""The report's figure: cumulative epsilon per round for every client, as a PNG."""

from __future__ import annotations

import io

from .model import PrivacyReport


def plot_epsilon(report: PrivacyReport) -> bytes:
    """PNG of cumulative epsilon per round for every client, drawn without pyplot's global state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure as MplFigure
    from matplotlib.ticker import MaxNLocator

    figure = MplFigure(figsize=(8, 4), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for client in report.clients:
        if not client.history:
            continue
        rounds = [point.round for point in client.history]
        (line,) = axes.plot(
            rounds, [p.reported for p in client.history], marker="o", label=f"client {client.client} (reported)"
        )
        axes.plot(rounds, [p.recomputed_pld for p in client.history], linestyle="--", color=line.get_color())
    axes.plot([], [], color="gray", linestyle="--", label="recomputed (PLD)")  # legend entry for the dashes
    if report.target_epsilon is not None:
        axes.axhline(report.target_epsilon, color="black", linewidth=1, linestyle=":", label="target")
    axes.xaxis.set_major_locator(MaxNLocator(integer=True))
    axes.set_ylim(bottom=0)
    axes.set_xlabel("round")
    axes.set_ylabel("cumulative epsilon" + (f" at delta {report.delta:g}" if report.delta else ""))
    axes.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize="small")  # outside: never over a line
    axes.grid(alpha=0.3)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()
