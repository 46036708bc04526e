"""The metrics table printed at the end of ``train``, from ``metrics.json``'s dict.

Up to :data:`MAX_LISTED_CLIENTS` clients it lists every client; above, a table of 2 rows per
client would scroll the rest of the output away, so it prints the spread over clients and
the worst client instead, and writes the full table to the run directory. Either starts
with the model kind (``model.kind``); a kind without prototypes has no prototype counts.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from audit.schema import METRICS_TABLE_FILE
from fedskill.metrics import METRIC_NAMES

MAX_LISTED_CLIENTS = 10
LABEL_WIDTH, COLUMN_WIDTH = 26, 10
KINDS = ("global", "local")  # before and after projection
PROTOTYPE_COUNTS = ("distinct", "used")  # fedskill.explain.PrototypeCounts, out of k
# A client's data (train.evaluate's clients.<id>.data): its counts, and its share of
# training steps per action id in columns of SHARE_WIDTH.
TRAJECTORY_COUNTS = {"train_trajectories": "train", "test_trajectories": "test"}  # key: column label
SHARE_WIDTH = 7
DATA_TITLE = "data (each client's own, not uploaded)"
REFERENCE_LABELS = {"window_bayes": "window-Bayes"}  # a reference's label where it is not its name


def _rule(header: str) -> list[str]:
    return [header, "-" * len(header)]


def _header(columns: tuple[str, ...]) -> list[str]:
    return _rule(f"{'':<{LABEL_WIDTH}}" + "".join(f"{name:>{COLUMN_WIDTH}}" for name in columns))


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


def _model_line(metrics: dict, model_kind: str) -> str:
    if _has_prototypes(metrics):
        return f"model: {model_kind}"
    return f"model: {model_kind} (no prototypes, no projection: each client's local model is the global one)"


def _has_prototypes(metrics: dict) -> bool:
    """Whether the clients' rows have prototype counts (``train.evaluate``: a model with prototypes)."""
    return "prototypes" in next(iter(metrics["clients"].values()))


def _k(metrics: dict) -> int:
    return next(iter(metrics["clients"].values()))["prototypes"]["k"]


def _counts_row(label: str, counts: dict[str, int], names: Iterable[str]) -> str:
    return f"{label:<{LABEL_WIDTH}}" + "".join(f"{counts[name]:>{COLUMN_WIDTH}d}" for name in names)


def _share_columns(metrics: dict) -> str:
    """The action ids as column labels, one per entry of a client's ``action_share``."""
    n_actions = len(next(iter(metrics["clients"].values()))["data"]["action_share"])
    return "".join(f"{action:>{SHARE_WIDTH}}" for action in range(n_actions))


def _shares(shares: list[float]) -> str:
    return "".join(f"{share:>{SHARE_WIDTH}.3f}" for share in shares)


def metrics_table(metrics: dict, model_kind: str) -> str:
    """The model kind; every client's Global and Local rows, the averages and references,
    then each client's prototype counts (if the model has prototypes) and its data
    (trajectory counts and action share)."""
    lines = [_model_line(metrics, model_kind), *_header(METRIC_NAMES)]
    for client, rows in metrics["clients"].items():
        lines += [_row(f"client {client} ({kind})", rows[kind]) for kind in KINDS]
    lines += [*(_average(metrics, kind) for kind in KINDS), *_references(metrics)]
    if _has_prototypes(metrics):
        lines += ["", f"prototypes (of k = {_k(metrics)}): distinct before projection, used after"]
        lines += _header(PROTOTYPE_COUNTS)
        for client, rows in metrics["clients"].items():
            lines.append(_counts_row(f"client {client}", rows["prototypes"], PROTOTYPE_COUNTS))
    lines += ["", f"{DATA_TITLE}: trajectories, share of training steps by action"]
    lines += _rule(
        f"{'':<{LABEL_WIDTH}}"
        + "".join(f"{label:>{COLUMN_WIDTH}}" for label in TRAJECTORY_COUNTS.values())
        + _share_columns(metrics)
    )
    for client, rows in metrics["clients"].items():
        data = rows["data"]
        lines.append(_counts_row(f"client {client}", data, TRAJECTORY_COUNTS) + _shares(data["action_share"]))
    return "\n".join(lines)


def _spread(what: str, counts: dict[str, int]) -> str:
    """One line: the range and mean of a count over clients, and the client with the fewest."""
    fewest = min(counts, key=lambda client: counts[client])
    return (
        f"{what}: {min(counts.values())}-{max(counts.values())}, "
        f"mean {np.mean(list(counts.values())):.1f}, fewest: client {fewest}"
    )


def metrics_summary(metrics: dict, model_kind: str) -> str:
    """The model kind; the average and spread over clients of every metric, the client with
    the lowest local Jaccard, the references, the spread of the prototype counts (if the
    model has prototypes) and trajectory counts, and the lowest and highest share of each action."""
    clients = metrics["clients"]
    lines = [_model_line(metrics, model_kind), "", f"{len(clients)} clients: average and spread over clients"]
    lines += _header(METRIC_NAMES)
    for kind in KINDS:
        values = {name: np.array([rows[kind][name] for rows in clients.values()]) for name in METRIC_NAMES}
        lines.append(_average(metrics, kind))
        for statistic in ("min", "max", "std"):
            lines.append(_row(f"{statistic} ({kind})", {name: getattr(v, statistic)() for name, v in values.items()}))
    worst = min(clients, key=lambda client: clients[client]["local"]["jaccard"])
    lines += [_row(f"worst: client {worst} (local)", clients[worst]["local"]), *_references(metrics), ""]
    if _has_prototypes(metrics):
        for name in PROTOTYPE_COUNTS:
            counts = {client: rows["prototypes"][name] for client, rows in clients.items()}
            lines.append(_spread(f"{name} prototypes of k = {_k(metrics)}", counts))
        lines.append("")
    lines += [f"{DATA_TITLE}:"]
    for name, label in TRAJECTORY_COUNTS.items():
        counts = {client: rows["data"][name] for client, rows in clients.items()}
        lines.append(_spread(f"{label} trajectories per client", counts))
    shares = np.array([rows["data"]["action_share"] for rows in clients.values()])
    lines += _rule(f"{'share of training steps':<{LABEL_WIDTH}}" + _share_columns(metrics))
    lines += [
        f"{f'{bound} over clients':<{LABEL_WIDTH}}" + _shares(getattr(shares, statistic)(0).tolist())
        for bound, statistic in (("lowest", "min"), ("highest", "max"))
    ]
    return "\n".join(lines)


def format_table(metrics: dict, run_dir: Path, model_kind: str) -> str:
    """What ``train`` prints for a run of ``model_kind``: the full table for a few clients;
    for more, the summary, with the full table written to ``run_dir`` and its path."""
    if len(metrics["clients"]) <= MAX_LISTED_CLIENTS:
        return metrics_table(metrics, model_kind)
    path = run_dir / METRICS_TABLE_FILE
    path.write_text(metrics_table(metrics, model_kind) + "\n")
    return f"{metrics_summary(metrics, model_kind)}\n\nevery client's rows: {path}"
