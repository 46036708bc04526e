"""The metrics table printed at the end of ``train``, from ``metrics.json``'s dict.

Up to :data:`MAX_LISTED_CLIENTS` clients it lists every client; above, a table of 2 rows per
client would scroll the rest of the output away, so it prints the spread over clients and
the worst client instead, and writes the full table to the run directory.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from audit.schema import METRICS_TABLE_FILE
from fedskill.metrics import METRIC_NAMES

MAX_LISTED_CLIENTS = 10
LABEL_WIDTH, COLUMN_WIDTH = 26, 10
KINDS = ("global", "local")  # before and after projection
PROTOTYPE_COUNTS = ("distinct", "used")  # fedskill.explain.PrototypeCounts, out of k
REFERENCE_LABELS = {"window_bayes": "window-Bayes"}  # a reference's label where it is not its name


def _header(columns: tuple[str, ...]) -> list[str]:
    header = f"{'':<{LABEL_WIDTH}}" + "".join(f"{name:>{COLUMN_WIDTH}}" for name in columns)
    return [header, "-" * len(header)]


def _row(label: str, values: dict[str, float]) -> str:
    return f"{label:<{LABEL_WIDTH}}" + "".join(f"{values[name]:>{COLUMN_WIDTH}.4f}" for name in METRIC_NAMES)


def _references(metrics: dict) -> list[str]:
    """The data source's reference rows: the top-level entries of ``metrics.json`` that are
    rows of metrics (``train.evaluate`` names each by its reference), in their order."""
    return [
        _row(REFERENCE_LABELS.get(name, name), row)
        for name, row in metrics.items()
        if isinstance(row, dict) and set(row) == set(METRIC_NAMES)
    ]


def _average(metrics: dict, kind: str) -> str:
    return _row(f"average ({kind})", metrics["average"][kind])


def _k(metrics: dict) -> int:
    return next(iter(metrics["clients"].values()))["prototypes"]["k"]


def metrics_table(metrics: dict) -> str:
    """Every client's Global and Local rows, the averages and references, then each client's
    prototype counts."""
    lines = _header(METRIC_NAMES)
    for client, rows in metrics["clients"].items():
        lines += [_row(f"client {client} ({kind})", rows[kind]) for kind in KINDS]
    lines += [*(_average(metrics, kind) for kind in KINDS), *_references(metrics)]
    lines += ["", f"prototypes (of k = {_k(metrics)}): distinct before projection, used after"]
    lines += _header(PROTOTYPE_COUNTS)
    for client, rows in metrics["clients"].items():
        counts = rows["prototypes"]
        lines.append(
            f"{f'client {client}':<{LABEL_WIDTH}}"
            + "".join(f"{counts[name]:>{COLUMN_WIDTH}d}" for name in PROTOTYPE_COUNTS)
        )
    return "\n".join(lines)


def metrics_summary(metrics: dict) -> str:
    """The average and spread over clients of every metric, the client with the lowest local
    Jaccard, the references, and the spread of the prototype counts."""
    clients = metrics["clients"]
    lines = [f"{len(clients)} clients: average and spread over clients"] + _header(METRIC_NAMES)
    for kind in KINDS:
        values = {name: np.array([rows[kind][name] for rows in clients.values()]) for name in METRIC_NAMES}
        lines.append(_average(metrics, kind))
        for statistic in ("min", "max", "std"):
            lines.append(_row(f"{statistic} ({kind})", {name: getattr(v, statistic)() for name, v in values.items()}))
    worst = min(clients, key=lambda client: clients[client]["local"]["jaccard"])
    lines += [_row(f"worst: client {worst} (local)", clients[worst]["local"]), *_references(metrics), ""]
    for name in PROTOTYPE_COUNTS:
        counts = {client: rows["prototypes"][name] for client, rows in clients.items()}
        fewest = min(counts, key=lambda client: counts[client])
        lines.append(
            f"{name} prototypes of k = {_k(metrics)}: {min(counts.values())}-{max(counts.values())}, "
            f"mean {np.mean(list(counts.values())):.1f}, fewest: client {fewest}"
        )
    return "\n".join(lines)


def format_table(metrics: dict, run_dir: Path) -> str:
    """What ``train`` prints: the full table for a few clients; for more, the summary, with
    the full table written to ``run_dir`` and its path."""
    if len(metrics["clients"]) <= MAX_LISTED_CLIENTS:
        return metrics_table(metrics)
    path = run_dir / METRICS_TABLE_FILE
    path.write_text(metrics_table(metrics) + "\n")
    return f"{metrics_summary(metrics)}\n\nevery client's rows: {path}"
