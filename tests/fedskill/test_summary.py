"""The table printed at the end of ``train``: every client for a few, a summary for many."""

import numpy as np

from audit.schema import METRICS_TABLE_FILE
from fedskill.metrics import METRIC_NAMES
from fedskill.summary import MAX_LISTED_CLIENTS, format_table

K = 20
N_ACTIONS = 4


def _action_share(c: int) -> list[float]:
    """Client c's share of training steps by action: action c % 4 takes 0.4 + c / 1000."""
    high = 0.4 + c / 1000
    return [high if action == c % N_ACTIONS else (1 - high) / (N_ACTIONS - 1) for action in range(N_ACTIONS)]


def _metrics(n_clients: int) -> dict:
    """A metrics.json dict as ``evaluate`` writes it, with client 137 the worst locally."""
    rng = np.random.default_rng(0)

    def scores(low: float) -> dict[str, float]:
        return {name: float(rng.uniform(low, 0.9)) for name in METRIC_NAMES}

    clients = {
        str(c): {
            "global": scores(0.6),
            "local": scores(0.6),
            "prototypes": {"k": K, "distinct": 15 + c % 6, "used": 3 + c % 5},
            "data": {"train_trajectories": 100 + c, "test_trajectories": 30 + c % 7, "action_share": _action_share(c)},
        }
        for c in range(n_clients)
    }
    if n_clients > 137:
        clients["137"]["local"]["jaccard"] = 0.1
    average = {
        kind: {n: float(np.mean([r[kind][n] for r in clients.values()])) for n in METRIC_NAMES}
        for kind in ("global", "local")
    }
    return {"average": average, "clients": clients, "oracle": scores(0.9), "window_bayes": scores(0.85)}


def test_a_few_clients_are_listed_with_their_prototype_counts(tmp_path):
    text = format_table(_metrics(3), tmp_path, "fedskill")
    lines = text.splitlines()
    assert [line.split("(")[0].strip() for line in lines if line.startswith("client ") and "(" in line] == [
        "client 0",
        "client 0",
        "client 1",
        "client 1",
        "client 2",
        "client 2",
    ]
    assert "prototypes (of k = 20): distinct before projection, used after" in text
    # client 1: 16 distinct, 4 used
    assert any(line.split() == ["client", "1", "16", "4"] for line in lines)
    assert not (tmp_path / METRICS_TABLE_FILE).exists()


def test_a_few_clients_are_listed_with_their_trajectory_counts_and_action_shares(tmp_path):
    lines = format_table(_metrics(3), tmp_path, "fedskill").splitlines()
    title = lines.index("data (each client's own, not uploaded): trajectories, share of training steps by action")
    assert lines[title + 1].split() == ["train", "test", "0", "1", "2", "3"]
    # client 2: 102 training and 32 test trajectories; action 2 takes 0.402 of its steps
    assert lines[title + 3 : title + 6] == [
        f"{'client 0':<26}{100:>10}{30:>10}  0.400  0.200  0.200  0.200",
        f"{'client 1':<26}{101:>10}{31:>10}  0.200  0.401  0.200  0.200",
        f"{'client 2':<26}{102:>10}{32:>10}  0.199  0.199  0.402  0.199",
    ]


def test_200_clients_print_a_summary_and_write_the_full_table(tmp_path):
    metrics = _metrics(200)
    text = format_table(metrics, tmp_path, "fedskill")
    lines = text.splitlines()
    assert len(lines) < 30, "the summary must not list the clients"
    assert not any(line.startswith("client ") for line in lines)
    assert lines[:3] == ["model: fedskill", "", "200 clients: average and spread over clients"]
    local_jaccard = [rows["local"]["jaccard"] for rows in metrics["clients"].values()]
    (minimum,) = [line for line in lines if line.startswith("min (local)")]
    assert float(minimum.split()[2]) == round(min(local_jaccard), 4) == 0.1
    assert any(line.startswith("max (local)") for line in lines) and any(
        line.startswith("std (global)") for line in lines
    )
    (worst,) = [line for line in lines if line.startswith("worst:")]
    assert worst.startswith("worst: client 137 (local)")
    assert "used prototypes of k = 20: 3-7, mean 5.0, fewest: client 0" in lines
    assert "distinct prototypes of k = 20: 15-20" in text
    assert "train trajectories per client: 100-299, mean 199.5, fewest: client 0" in lines
    assert "test trajectories per client: 30-36, mean 33.0, fewest: client 0" in lines
    # Action a's share is highest at the last client c with c % 4 = a, 0.4 + c / 1000, and
    # lowest at the client of 0.4 + c / 1000 highest elsewhere: (1 - 0.599) / 3 or (1 - 0.598) / 3.
    (lowest,) = [line for line in lines if line.startswith("lowest over clients")]
    (highest,) = [line for line in lines if line.startswith("highest over clients")]
    assert lowest.split()[3:] == ["0.134", "0.134", "0.134", "0.134"]
    assert highest.split()[3:] == ["0.596", "0.597", "0.598", "0.599"]
    full = tmp_path / METRICS_TABLE_FILE
    assert lines[-1] == f"every client's rows: {full}"
    table = full.read_text()
    assert table.count("(local)") == 200 + 1 and "client 199 (global)" in table  # + the average row


def test_the_threshold_is_more_than_ten_clients(tmp_path):
    assert MAX_LISTED_CLIENTS == 10
    assert "client 9 (local)" in format_table(_metrics(10), tmp_path, "fedskill")
    assert "client 10 (local)" not in format_table(_metrics(11), tmp_path, "fedskill")


def _reference_rows(text: str) -> list[str]:
    """The labels of the rows after the averages, up to the prototype counts."""
    lines = text.split("\n\n")[0].splitlines()
    after = next(i for i, line in enumerate(lines) if line.startswith("average (local)")) + 1
    return [line[:26].strip() for line in lines[after:]]


def test_the_reference_rows_are_those_of_the_source_in_metrics_order(tmp_path):
    """The grid-world's two rows keep their labels; any other source's rows are named after
    its references; the privacy block of a DP run is no reference row."""
    metrics = _metrics(3)
    assert _reference_rows(format_table(metrics, tmp_path, "fedskill")) == ["oracle", "window-Bayes"]
    del metrics["oracle"], metrics["window_bayes"]
    metrics["clinician_rule"] = {name: 0.5 for name in METRIC_NAMES}
    metrics["privacy"] = {"0": {"epsilon": 8.0, "delta": 1e-5}}
    assert _reference_rows(format_table(metrics, tmp_path, "fedskill")) == ["clinician_rule"]
    del metrics["clinician_rule"]
    assert _reference_rows(format_table(metrics, tmp_path, "fedskill")) == []
    summary = format_table(_metrics(11), tmp_path, "fedskill")
    assert [line.split()[0] for line in summary.splitlines() if line.startswith(("oracle", "window-"))] == [
        "oracle",
        "window-Bayes",
    ]


def _without_prototypes(metrics: dict) -> dict:
    """``metrics`` as ``evaluate`` writes it for a model kind without prototypes: no counts."""
    for rows in metrics["clients"].values():
        del rows["prototypes"]
    return metrics


def test_the_table_names_the_model_kind_and_a_kind_without_prototypes_has_no_counts(tmp_path):
    lines = format_table(_metrics(3), tmp_path, "fedskill").splitlines()
    assert lines[0] == "model: fedskill"
    text = format_table(_without_prototypes(_metrics(3)), tmp_path, "bc")
    assert text.splitlines()[0] == (
        "model: bc (no prototypes, no projection: each client's local model is the global one)"
    )
    assert "prototypes (of k" not in text and "client 2 (local)" in text
    assert "data (each client's own, not uploaded)" in text
    summary = format_table(_without_prototypes(_metrics(11)), tmp_path, "convbc")
    assert summary.startswith("model: convbc (no prototypes") and "prototypes of k" not in summary
    assert "train trajectories per client: 100-110, mean 105.0, fewest: client 0" in summary
