"""What the tables hold: their rows, the cell (one configuration) each row reads, the
configuration of each of a cell's runs, and the paper's figures beside each row."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import yaml

from fedskill.config import Config, ConfigError, load_config, override
from fedskill.model import MODEL_KINDS

REPO = Path(__file__).resolve().parents[2]
CONFIGS = {"sepsis": REPO / "configs" / "sepsis.yaml", "gridworld": REPO / "configs" / "gridworld.yaml"}
DATASETS = ("sepsis", "gridworld")  # the paper's column order
DATASET_NAMES = {"sepsis": "Sepsis", "gridworld": "Grid-world"}
METRICS = ("jaccard", "mi_auc", "ma_auc")
METRIC_NAMES = {"jaccard": "Jaccard", "mi_auc": "MI-AUC", "ma_auc": "MA-AUC"}
SEEDS = (0, 1, 2, 3, 4)  # the paper's "5 rounds of experiments"
DP_EPSILON = 8.0
TABLE_IDS = ("3", "4")

# The model kinds the tables compare; a kind fedskill.model.MODEL_KINDS lacks is unavailable.
METHOD_KINDS = ("bc", "gail", "acil", "convbc", "fedskill")

# The rows of metrics.json each source computes exactly, on the same test steps as the models.
REFERENCES: dict[str, tuple[tuple[str, str], ...]] = {
    "sepsis": (("window_bayes", "survivor-policy reference (exact; equals the oracle)"),),
    "gridworld": (
        ("oracle", "oracle (knows the expert's style; exact)"),
        ("window_bayes", "window-Bayes (best predictor from the window; exact)"),
    ),
}

# --quick: the keys set over every cell's configuration, per dataset; and at most this many
# prototypes (each client draws every prototype after its projection, the most of a tiny run's time).
QUICK_PROTOTYPES = 3
QUICK_RUN = {"federation.clients": 2, "federation.rounds": 1, "federation.local_epochs": 1}
QUICK_SETTINGS: dict[str, dict[str, Any]] = {
    "sepsis": {"data.sepsis.n_trajectories": 120, **QUICK_RUN},
    "gridworld": {"data.n_trajectories": 120, **QUICK_RUN},
}
QUICK_DP_CELLS = ("gridworld-fedskill-eps8",)  # the one epsilon-8 cell --quick trains
# A DP cell's expected batch with --quick: a tiny site's units must hold the self-test's batches.
QUICK_DP_BATCH_UNITS = 8.0

# --- the paper's figures (Jaccard, MI-AUC, MA-AUC), read from the file they are copied into ---

PAPER_FIGURES_FILE = Path(__file__).with_name("paper_figures.yaml")
PaperCell = tuple[str, ...]  # a row's printed "mean±std", one per metric in METRICS order


def _paper_cell(figures: dict[str, str]) -> PaperCell:
    # By name in the file, in METRICS order here: a figure cannot land in another metric's column.
    if set(figures) != set(METRICS):
        raise ValueError(f"{PAPER_FIGURES_FILE}: a row has the metrics {sorted(figures)}, not {list(METRICS)}")
    return tuple(figures[metric] for metric in METRICS)


def load_paper_figures(path: Path = PAPER_FIGURES_FILE) -> tuple[dict[str, dict[str, PaperCell]], dict[str, PaperCell]]:
    """The paper's Table 3 (row label -> dataset -> figures) and Table 4 (row label -> figures)."""
    tables = yaml.safe_load(path.read_text(encoding="utf-8"))
    table3 = {
        label: {dataset: _paper_cell(figures) for dataset, figures in by_dataset.items()}
        for label, by_dataset in tables["table3"].items()
    }
    table4 = {label: _paper_cell(figures) for label, figures in tables["table4"].items()}
    return table3, table4


PAPER_TABLE3, PAPER_TABLE4 = load_paper_figures()

# --- the cells and the rows that show them ---------------------------------------------------


@dataclass(frozen=True)
class Cell:
    """One configuration, trained once per seed: a dataset's file with ``overrides`` over it."""

    id: str  # its directory under --out-root
    dataset: str
    kind: str  # model.kind
    overrides: tuple[tuple[str, Any], ...]  # dotted keys, as fedskill.config.override takes them

    @property
    def epsilon(self) -> float | None:
        return dict(self.overrides).get("dp.epsilon")


@dataclass(frozen=True)
class Row:
    """A table row: a cell's Global or Local average (metrics.json ``average``), beside the paper's."""

    label: str
    aggregation: str  # the table's Aggregation column
    cell: Cell
    average: str  # "global" or "local"
    group: str  # "methods", "dp" (epsilon 8) or "ablation"
    paper: PaperCell | None


@dataclass(frozen=True)
class Method:
    """A Table 3 method: a model kind under FedAvg or FedProx (and, for FedSkill, a prototype aggregation)."""

    name: str  # the paper's row name, e.g. BC_Avg
    slug: str  # in cell ids
    kind: str
    algorithm: str  # federation.algorithm
    aggregation: str  # the table's Aggregation column
    averages: tuple[str, ...]  # the rows shown: a baseline's local row is its global one
    datasets: tuple[str, ...] = DATASETS
    prototype_aggregation: str | None = None  # federation.prototype_aggregation, for FedSkill

    def cell(self, dataset: str, extra: dict[str, Any] | None = None, suffix: str = "") -> Cell:
        overrides: dict[str, Any] = {"model.kind": self.kind, "federation.algorithm": self.algorithm}
        if self.prototype_aggregation is not None:
            overrides["federation.prototype_aggregation"] = self.prototype_aggregation
        overrides.update(extra or {})
        return Cell(f"{dataset}-{self.slug}{suffix}", dataset, self.kind, tuple(overrides.items()))

    def label(self, average: str) -> str:
        return self.name if len(self.averages) == 1 else f"{self.name} ({average.title()})"


def _baselines(paper_name: str, kind: str, datasets: tuple[str, ...] = DATASETS) -> tuple[Method, ...]:
    return tuple(
        Method(f"{paper_name}_{short}", f"{kind}-{algorithm}", kind, algorithm, column, ("global",), datasets)
        for algorithm, short, column in (("fedavg", "Avg", "FedAvg"), ("fedprox", "Prox", "FedProx"))
    )


FEDSKILL = Method(
    "FedSkill", "fedskill", "fedskill", "fedavg", "FedAvg, clustered prototypes", ("local",), DATASETS, "cluster"
)
TABLE3_METHODS: tuple[Method, ...] = (
    *_baselines("BC", "bc"),
    *_baselines("GAIL", "gail"),
    *_baselines("ACIL", "acil", ("sepsis",)),  # needs negative trajectories: the grid-world has none
    *_baselines("ConvBC", "convbc"),
    Method(
        "FedSkill_Avg",
        "fedskill-avg",
        "fedskill",
        "fedavg",
        "FedAvg, averaged prototypes",
        ("global", "local"),
        DATASETS,
        "average",
    ),
    Method(
        "FedSkill_Prox",
        "fedskill-prox",
        "fedskill",
        "fedprox",
        "FedProx, averaged prototypes",
        ("global", "local"),
        DATASETS,
        "average",
    ),
    FEDSKILL,
)

# Table 4's rows: its label, the cell id's suffix and the keys over the base model (FedSkill on sepsis).
ABLATIONS: tuple[tuple[str, str, dict[str, Any]], ...] = (
    ("Based Model", "", {}),
    ("(a) lambda_1 = 0", "-l1-0", {"loss.l1": 0.0}),
    ("(b) lambda_2 = 0", "-l2-0", {"loss.l2": 0.0}),
    ("(c) lambda_3 = 0", "-l3-0", {"loss.l3": 0.0}),
    *((f"(d) k = {k}", f"-k{k}", {"model.prototypes": k, "federation.clusters": k}) for k in (1, 10, 20, 40)),
    ("(e) Hard-Skill", "-hard", {"model.hard_selection": True}),
)


def table3_rows(quick: bool) -> list[Row]:
    """Table 3's rows, dataset by dataset: every method, then every FedAvg method at epsilon 8
    (with --quick, only the epsilon-8 cells of QUICK_DP_CELLS)."""
    rows = []
    for dataset in DATASETS:
        for method in TABLE3_METHODS:
            if dataset not in method.datasets:
                continue
            for average in method.averages:
                label = method.label(average)
                paper = PAPER_TABLE3[label].get(dataset)
                rows.append(Row(label, method.aggregation, method.cell(dataset), average, "methods", paper))
        for method in (m for m in TABLE3_METHODS if m.algorithm == "fedavg" and dataset in m.datasets):
            cell = method.cell(dataset, {"dp.epsilon": DP_EPSILON}, f"-eps{DP_EPSILON:g}")
            if quick and cell.id not in QUICK_DP_CELLS:
                continue
            for average in method.averages:
                label = f"{method.label(average)}, epsilon {DP_EPSILON:g}"
                rows.append(Row(label, method.aggregation, cell, average, "dp", None))
    return rows


def table4_rows(quick: bool) -> list[Row]:
    """Table 4's rows (the same with --quick: it has no epsilon-8 cells to leave out)."""
    rows = []
    for label, suffix, extra in ABLATIONS:
        cell = FEDSKILL.cell("sepsis", extra, suffix)
        rows.append(Row(label, FEDSKILL.aggregation, cell, "local", "ablation", PAPER_TABLE4[label]))
    return rows


TABLES: dict[str, Callable[[bool], list[Row]]] = {"3": table3_rows, "4": table4_rows}
TITLES = {
    "3": "Table 3: FedSkill against the federated imitation-learning baselines",
    "4": "Table 4: the base-model study on sepsis (FedSkill, non-DP)",
}

# --- the configuration of each run ----------------------------------------------------------


@functools.cache  # the tables are rebuilt after every run: each configuration is read and checked once
def resolve(cell: Cell, seed: int, quick: bool) -> Config:
    """The cell's configuration for ``seed`` (the seed of the model, the data and the split);
    ConfigError if the configuration refuses the cell's keys."""
    changes = {**dict(cell.overrides), "seed": seed, "data.seed": seed}
    config = override(load_config(CONFIGS[cell.dataset]), changes)
    if not quick:
        return config
    prototypes = min(config.model.prototypes, QUICK_PROTOTYPES)
    quick_changes: dict[str, Any] = {"model.prototypes": prototypes, "federation.clusters": prototypes}
    if config.dp.epsilon is not None:
        quick_changes["dp.expected_batch_units"] = QUICK_DP_BATCH_UNITS
    return override(config, {**QUICK_SETTINGS[cell.dataset], **quick_changes})


def unavailable_reason(cell: Cell, seed: int, quick: bool) -> str | None:
    """Why the cell cannot be trained here (None: it can)."""
    if cell.kind not in MODEL_KINDS:
        return f"model kind {cell.kind} is not in fedskill.model.MODEL_KINDS of this checkout"
    try:
        resolve(cell, seed, quick)
    except ConfigError as err:
        return str(err)
    return None
