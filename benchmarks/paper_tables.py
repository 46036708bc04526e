"""The paper's Table 3 (FedSkill against federated baselines) and Table 4 (the base-model study), over 5 seeds.

    python benchmarks/paper_tables.py --out-root runs/paper-tables [--table 3|4|all]
        [--dataset gridworld|sepsis|all] [--seeds 0 1 2 3 4] [--methods bc convbc fedskill ...]
        [--jobs N] [--retrain-recorded] [--quick]
    python benchmarks/paper_tables.py --render-only

Every cell of a table is one configuration: a dataset's configuration file
(configs/gridworld.yaml, configs/sepsis.yaml, whose values were chosen on the validation
split) with the cell's own keys set over it (the model kind, FedAvg or FedProx, how
prototypes are aggregated, an ablation, epsilon 8). Each seed S of a cell is one run,
``fedskill-secure train --config <cell>/seedS.yaml --seed S`` into ``<out-root>/<cell>/seedS``,
where the configuration also sets ``data.seed`` to S: each seed draws its own data, split,
partition and initial model. Runs go through the command line in a subprocess with one torch
thread (``--jobs`` of them at a time).

Resuming: a run whose metrics exist is read, never trained again; so is a run the committed
docs/results JSON files already record as done, with the configuration its cell has now (run
directories stay on the machine that trained them; the JSON files travel with the repository,
so another machine continues the tables where they stand; --retrain-recorded trains them
again instead, to reproduce them). An unfinished run (its
directory holds the run's configuration, no metrics) is continued with ``train --resume``
from its last complete round; a directory without a configuration (a run stopped before it
wrote anything) is removed and the run starts afresh. A run directory made with a different
configuration than the cell's is reported, never read or overwritten. Each run's wall-clock
and CPU seconds are kept beside it (``<cell>/seedS.time.json``) when it finishes.

Which cells are trained is chosen by --table, --dataset and --methods; the tables always list
every cell, with whatever finished runs --out-root holds. A method whose model kind
fedskill.model.MODEL_KINDS lacks is listed as unavailable, not trained.

Writes docs/results/table3.json and table4.json (per run and per cell: the metrics, wall and
CPU seconds, the git commit that trained it, the resolved configuration) after every run,
and docs/results/table3.md and table4.md generated from them (--render-only regenerates the
Markdown from the JSON alone). Progress goes to standard error, one line per run; the JSON
goes to standard output at the end.

--quick is a smoke test of the whole pipeline: 1 seed, 1 round, 2 clients, 120 trajectories,
at most 3 prototypes, a single epsilon-8 cell, every run in this process (no interpreter start per run), the results in
``<out-root>/results`` (never docs/results).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from cli_train import RunTimes, resume_arguments, run_cli_in_process, run_cli_in_subprocess, train_arguments
from scipy import stats

from audit.ledger import read_entries
from audit.schema import CONFIG_FILE, LEDGER_FILE, METRICS_FILE, LedgerKind
from fedskill.config import Config, ConfigError, config_to_dict, load_config, override, save_config
from fedskill.model import MODEL_KINDS
from fedskill.recording import git_commit

REPO = Path(__file__).resolve().parents[1]
RESULTS_DIR = REPO / "docs" / "results"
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

# --- the paper's numbers, copied from its Tables 3 and 4 (Jaccard, MI-AUC, MA-AUC) ----------

PaperCell = tuple[str, str, str]
# Row label -> dataset -> the paper's figures. ACIL has no grid-world figures ("—" in the paper).
PAPER_TABLE3: dict[str, dict[str, PaperCell]] = {
    "BC_Avg": {
        "sepsis": ("0.5263±0.0011", "0.7862±0.0004", "0.7640±0.0002"),
        "gridworld": ("0.9170±0.0021", "0.9648±0.0002", "0.9643±0.0002"),
    },
    "BC_Prox": {
        "sepsis": ("0.5275±0.0012", "0.7870±0.0009", "0.7643±0.0012"),
        "gridworld": ("0.9188±0.0040", "0.9645±0.0005", "0.9641±0.0004"),
    },
    "GAIL_Avg": {
        "sepsis": ("0.5303±0.0012", "0.7887±0.0008", "0.7660±0.0005"),
        "gridworld": ("0.9233±0.0011", "0.9650±0.0003", "0.9647±0.0003"),
    },
    "GAIL_Prox": {
        "sepsis": ("0.5305±0.0015", "0.7879±0.0007", "0.7651±0.0006"),
        "gridworld": ("0.9245±0.0028", "0.9651±0.0003", "0.9647±0.0003"),
    },
    "ACIL_Avg": {"sepsis": ("0.5310±0.0018", "0.7883±0.0007", "0.7656±0.0005")},
    "ACIL_Prox": {"sepsis": ("0.5312±0.0008", "0.7889±0.0008", "0.7660±0.0005")},
    "ConvBC_Avg": {
        "sepsis": ("0.5517±0.0014", "0.8106±0.0014", "0.7856±0.0006"),
        "gridworld": ("0.9255±0.0031", "0.9659±0.0007", "0.9655±0.0009"),
    },
    "ConvBC_Prox": {
        "sepsis": ("0.5514±0.0022", "0.8125±0.0014", "0.7875±0.0019"),
        "gridworld": ("0.9287±0.0019", "0.9664±0.0015", "0.9661±0.0017"),
    },
    "FedSkill_Avg (Global)": {
        "sepsis": ("0.5513±0.0013", "0.8068±0.0014", "0.7855±0.0016"),
        "gridworld": ("0.9218±0.0053", "0.9652±0.0015", "0.9651±0.0016"),
    },
    "FedSkill_Avg (Local)": {
        "sepsis": ("0.5508±0.0011", "0.8060±0.0021", "0.7849±0.0012"),
        "gridworld": ("0.9198±0.0026", "0.9648±0.0012", "0.9641±0.0015"),
    },
    "FedSkill_Prox (Global)": {
        "sepsis": ("0.5515±0.0016", "0.8071±0.0024", "0.7846±0.0011"),
        "gridworld": ("0.9216±0.0040", "0.9651±0.0010", "0.9648±0.0014"),
    },
    "FedSkill_Prox (Local)": {
        "sepsis": ("0.5491±0.0005", "0.8052±0.0042", "0.7828±0.0038"),
        "gridworld": ("0.9203±0.0021", "0.9649±0.0012", "0.9641±0.0009"),
    },
    "FedSkill": {
        "sepsis": ("0.5511±0.0013", "0.8083±0.0015", "0.7858±0.0014"),
        "gridworld": ("0.9201±0.0066", "0.9650±0.0017", "0.9644±0.0018"),
    },
}
PAPER_TABLE4: dict[str, PaperCell] = {
    "Based Model": ("0.5520±0.0019", "0.8077±0.0013", "0.7854±0.0005"),
    "(a) lambda_1 = 0": ("0.5424±0.0023", "0.8028±0.0012", "0.7800±0.0028"),
    "(b) lambda_2 = 0": ("0.5065±0.0316", "0.7729±0.0271", "0.7624±0.0126"),
    "(c) lambda_3 = 0": ("0.5427±0.0015", "0.8007±0.0014", "0.7782±0.0014"),
    "(d) k = 1": ("0.5298±0.0018", "0.7891±0.0015", "0.7656±0.0013"),
    "(d) k = 10": ("0.5438±0.0024", "0.8022±0.0009", "0.7789±0.0005"),
    "(d) k = 20": ("0.5460±0.0026", "0.8038±0.0016", "0.7824±0.0011"),
    "(d) k = 40": ("0.5498±0.0016", "0.8067±0.0013", "0.7851±0.0007"),
    "(e) Hard-Skill": ("0.5390±0.0014", "0.7975±0.0006", "0.7737±0.0014"),
}

# --- the cells ---------------------------------------------------------------------------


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

# --- configurations and run directories ----------------------------------------------------


@functools.cache  # the tables are rebuilt after every run: each configuration is read and checked once
def resolve(cell: Cell, seed: int, quick: bool) -> Config:
    """The cell's configuration for ``seed`` (the seed of the model, the data and the split);
    ConfigError if the configuration refuses the cell's keys."""
    changes = {**dict(cell.overrides), "seed": seed, "data.seed": seed}
    config = override(load_config(CONFIGS[cell.dataset]), changes)
    if not quick:
        return config
    prototypes = min(config.model.prototypes, QUICK_PROTOTYPES)
    quick_changes = {"model.prototypes": prototypes, "federation.clusters": prototypes}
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


def run_dir(out_root: Path, cell: Cell, seed: int) -> Path:
    return out_root / cell.id / f"seed{seed}"


def timing_file(run: Path) -> Path:
    return run.with_name(f"{run.name}.time.json")


def config_difference(run: Path, expected: Config) -> str | None:
    """The first key whose value in the run's configuration is not the cell's, or None."""
    difference = first_difference(config_to_dict(load_config(run / CONFIG_FILE)), config_to_dict(expected))
    if difference is None:
        return None
    key, found, wanted = difference
    return f"{key} is {found!r} there, {wanted!r} in the cell"


def first_difference(found: dict[str, Any], wanted: dict[str, Any]) -> tuple[str, Any, Any] | None:
    """The first dotted key, in sorted order, whose value differs between two configuration
    trees, with its two values; None if they are equal."""
    found, wanted = _flat(found), _flat(wanted)
    for key in sorted(set(found) | set(wanted)):
        if found.get(key) != wanted.get(key):
            return key, found.get(key), wanted.get(key)
    return None


def _flat(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flat(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


class StaleRun(Exception):
    """A run directory made with another configuration than its cell's."""


def train_one(run: Path, seed: int, config: Config, runner: Callable[[list[str]], RunTimes]) -> str:
    """Trains, resumes or restarts the unfinished run ``run``; how (trained, resumed, restarted)."""
    if (run / CONFIG_FILE).is_file():
        if (difference := config_difference(run, config)) is not None:
            raise StaleRun(f"{run} was made with another configuration ({difference}); remove it")
        how, times = "resumed", runner(resume_arguments(run))
    else:
        how = "restarted" if run.exists() else "trained"
        if run.exists():  # stopped before its configuration was written: nothing of a run is in it
            shutil.rmtree(run)
        config_path = run.with_name(f"{run.name}.yaml")
        config_path.parent.mkdir(parents=True, exist_ok=True)
        save_config(config, config_path)
        times = runner(train_arguments(run, seed=seed, config=config_path))
    timing = {"wall_s": round(times.wall_s, 1), "cpu_s": round(times.cpu_s, 1), "how": how}
    timing["load_average"] = round(os.getloadavg()[0], 2)
    timing_file(run).write_text(json.dumps(timing) + "\n")
    return how


def cell_config(cell: Cell, quick: bool) -> dict[str, Any]:
    """The cell's resolved configuration as its JSON file holds it: every seed's, with the
    seeds (each run's own) left out."""
    config = config_to_dict(resolve(cell, 0, quick))
    config["seed"] = config["data"]["seed"] = None
    return json.loads(json.dumps(config))  # as read back from the file: lists, not tuples


# (cell id, seed) -> (the configuration of the cell the run was recorded under, the run's record)
Recorded = dict[tuple[str, int], tuple[dict[str, Any], dict[str, Any]]]


def recorded_runs(results: Path) -> Recorded:
    """The finished runs the tables' JSON files in ``results`` record, as found there."""
    recorded: Recorded = {}
    for table in TABLE_IDS:
        path = results / f"table{table}.json"
        if not path.is_file():
            continue
        for cell_id, cell in json.loads(path.read_text(encoding="utf-8"))["cells"].items():
            for run in cell["runs"]:
                if run["status"] == "done" and cell["config"] is not None:
                    recorded[cell_id, run["seed"]] = (cell["config"], run)
    return recorded


def recorded_run(cell: Cell, seed: int, quick: bool, recorded: Recorded) -> dict[str, Any] | None:
    """The record of the cell's run for ``seed`` in the JSON files (status done), a stale one if
    it was recorded under another configuration than the cell's, or None if none is recorded."""
    if (cell.id, seed) not in recorded:
        return None
    config, run = recorded[cell.id, seed]
    difference = first_difference(config, cell_config(cell, quick))
    if difference is None:
        return run
    key, found, wanted = difference
    error = f"recorded with another configuration ({key} was {found!r}, {wanted!r} in the cell)"
    return {"seed": seed, "status": "stale", "error": error}


def read_run(run: Path, seed: int, config: Config, recorded: dict[str, Any] | None = None) -> dict[str, Any]:
    """A finished run's record: its metrics rows, times and commits (status done), else its
    status; ``recorded`` (from recorded_run) stands for a run directory that does not exist."""
    if not (run / METRICS_FILE).is_file():
        return recorded if recorded is not None else {"seed": seed, "status": "missing"}
    if (difference := config_difference(run, config)) is not None:
        return {"seed": seed, "status": "stale", "error": f"made with another configuration ({difference})"}
    metrics = json.loads((run / METRICS_FILE).read_text())
    rows = {"global": metrics["average"]["global"], "local": metrics["average"]["local"]}
    for name, _ in REFERENCES[config.data.source]:
        rows[name] = metrics[name]
    starts = [entry for entry in read_entries(run / LEDGER_FILE) if entry["kind"] == LedgerKind.RUN_START]
    commits = sorted({entry["git_commit"] or "unknown (not trained from a git checkout)" for entry in starts})
    timing = json.loads(timing_file(run).read_text()) if timing_file(run).is_file() else {}
    return {
        "seed": seed,
        "status": "done",
        "metrics": {row: {m: values[m] for m in METRICS} for row, values in rows.items()},
        "wall_s": timing.get("wall_s"),
        "cpu_s": timing.get("cpu_s"),
        "how": timing.get("how"),
        "git_commits": commits,
    }


# --- the documents -----------------------------------------------------------------------


def spread(values: list[float]) -> dict[str, Any]:
    """Mean and sample standard deviation (None below two values) of ``values``."""
    return {
        "mean": statistics.fmean(values) if values else None,
        "std": statistics.stdev(values) if len(values) > 1 else None,
        "n": len(values),
    }


def cell_document(
    cell: Cell,
    seeds: list[int],
    quick: bool,
    out_root: Path,
    errors: dict[tuple[str, int], str],
    recorded: Recorded,
) -> dict[str, Any]:
    reason = unavailable_reason(cell, seeds[0], quick)
    document: dict[str, Any] = {
        "dataset": cell.dataset,
        "kind": cell.kind,
        "epsilon": cell.epsilon,
        "overrides": dict(cell.overrides),
        "unavailable": reason,
    }
    if reason is not None:
        return {**document, "config": None, "runs": [], "summary": {}, "seeds_done": 0}
    runs = []
    for seed in seeds:
        found = recorded_run(cell, seed, quick, recorded)
        run = read_run(run_dir(out_root, cell, seed), seed, resolve(cell, seed, quick), found)
        if run["status"] in ("missing", "stale") and (cell.id, seed) in errors:
            run = {"seed": seed, "status": "failed", "error": errors[cell.id, seed]}
        runs.append(run)
    done = [run for run in runs if run["status"] == "done"]
    rows = {row for run in done for row in run["metrics"]}
    return {
        **document,
        "config": cell_config(cell, quick),
        "runs": runs,
        "seeds_done": len(done),
        "summary": {
            row: {m: spread([run["metrics"][row][m] for run in done]) for m in METRICS} for row in sorted(rows)
        },
        "wall_s": spread([run["wall_s"] for run in timed_whole(done)]),
        "cpu_s": spread([run["cpu_s"] for run in timed_whole(done)]),
        "git_commits": sorted({commit for run in done for commit in run["git_commits"]}),
    }


def timed_whole(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The finished runs whose times are a whole run's: a resumed run's are those of its last
    part only (an interrupted part leaves no times)."""
    return [run for run in runs if run.get("wall_s") is not None and run.get("how") != "resumed"]


def references_document(rows: list[Row], cells: dict[str, dict], seeds: list[int]) -> dict[str, Any]:
    """Each dataset's reference rows over the seeds: they depend on the seed's data alone, so
    each seed's come from the first non-DP cell of the dataset that finished it."""
    references: dict[str, Any] = {}
    for dataset in dict.fromkeys(row.cell.dataset for row in rows):
        by_seed: dict[int, dict] = {}
        for row in rows:
            if row.cell.dataset != dataset or row.cell.epsilon is not None:
                continue
            for run in cells[row.cell.id]["runs"]:
                if run["status"] == "done":
                    by_seed.setdefault(run["seed"], run["metrics"])
        references[dataset] = {
            name: {
                "label": label,
                "summary": {m: spread([by_seed[s][name][m] for s in seeds if s in by_seed]) for m in METRICS},
            }
            for name, label in REFERENCES[dataset]
        }
    return references


def table_document(
    table: str,
    seeds: list[int],
    quick: bool,
    out_root: Path,
    errors: dict[tuple[str, int], str],
    recorded: Recorded,
) -> dict[str, Any]:
    rows = TABLES[table](quick)
    cells = {row.cell.id: row.cell for row in rows}
    cell_documents = {cid: cell_document(cell, seeds, quick, out_root, errors, recorded) for cid, cell in cells.items()}
    unavailable = {
        cell.kind: document["unavailable"]
        for cell, document in zip(cells.values(), cell_documents.values())
        if document["unavailable"] is not None and cell.kind not in MODEL_KINDS
    }
    return {
        "table": table,
        "title": TITLES[table],
        "generated_by": "benchmarks/paper_tables.py",
        "generated_with_commit": git_commit(),
        "quick": quick,
        "seeds": seeds,
        "machine": {"cpu_count": os.cpu_count(), "architecture": platform.machine()},
        "unavailable_methods": unavailable,
        "rows": [
            {
                "label": row.label,
                "aggregation": row.aggregation,
                "cell": row.cell.id,
                "average": row.average,
                "group": row.group,
                "paper": None if row.paper is None else dict(zip(METRICS, row.paper)),
            }
            for row in rows
        ],
        "cells": cell_documents,
        "references": references_document(rows, cell_documents, seeds),
    }


# --- Markdown, generated from a document alone -----------------------------------------------


def _figure(summary: dict[str, Any] | None, expected: int) -> str:
    if summary is None or summary["n"] == 0:
        return f"missing (0/{expected})"
    text = f"{summary['mean']:.4f}"
    if summary["std"] is not None:
        text += f" ± {summary['std']:.4f}"
    return text if summary["n"] == expected else f"{text} ({summary['n']}/{expected})"


def _paper(row: dict[str, Any], metric: str) -> str:
    return "—" if row["paper"] is None else row["paper"][metric].replace("±", " ± ")


def _wall(cell: dict[str, Any]) -> str:
    """Mean wall and CPU seconds of the cell's runs timed whole (its ``wall_s`` and ``cpu_s``),
    and how many they are when fewer than the finished ones (the others were resumed)."""
    wall = cell.get("wall_s")
    if not wall or wall["n"] == 0:
        return "— (resumed)" if cell["seeds_done"] else "—"
    text = f"{wall['mean']:.0f} s (CPU {cell['cpu_s']['mean']:.0f} s)"
    return text if wall["n"] == cell["seeds_done"] else f"{text}, {wall['n']} of {cell['seeds_done']} timed whole"


def _row_line(row: dict[str, Any], document: dict[str, Any]) -> str:
    cell, expected = document["cells"][row["cell"]], len(document["seeds"])
    if cell["unavailable"] is not None:
        ours = ["unavailable"] * len(METRICS)
    else:
        ours = [_figure(cell["summary"].get(row["average"], {}).get(m), expected) for m in METRICS]
    figures = " | ".join(f"{o} | {_paper(row, m)}" for o, m in zip(ours, METRICS))
    return f"| {row['label']} | {row['aggregation']} | {figures} | {cell['seeds_done']}/{expected} | {_wall(cell)} |"


def _header(first: str) -> list[str]:
    columns = " | ".join(f"{METRIC_NAMES[m]} | paper" for m in METRICS)
    return [f"| {first} | Aggregation | {columns} | seeds | wall per run |", "|" + "---|" * 10]


def _reference_lines(document: dict[str, Any], dataset: str) -> list[str]:
    expected = len(document["seeds"])
    lines = []
    for reference in document["references"][dataset].values():
        ours = " | ".join(f"{_figure(reference['summary'][m], expected)} | —" for m in METRICS)
        lines.append(f"| {reference['label']} | — | {ours} | {reference['summary']['jaccard']['n']}/{expected} | — |")
    return lines


def _intro(document: dict[str, Any]) -> list[str]:
    seeds = document["seeds"]
    lines = [
        f"# {document['title']}",
        "",
        f"Generated by `{document['generated_by']}` from the JSON file of the same name; do not edit by hand "
        "(`python benchmarks/paper_tables.py --render-only` regenerates it).",
        "",
        '**The paper\'s data differ from ours.** Its numbers (columns "paper") are its own: a sepsis cohort '
        "from MIMIC-III and its own grid-world (and a Comorbidity dataset we do not have). Ours come from a "
        "sepsis cohort simulated from the icu-sepsis MDP (`docs/sepsis.md`) and the embedded four-rooms "
        "grid-world (`docs/gridworld.md`): compare the orderings of the methods, not the values.",
        "",
        f"Each of our figures is the mean ± sample standard deviation over {len(seeds)} "
        f"seed{'s' if len(seeds) != 1 else ''} "
        f"({', '.join(map(str, seeds))}); each seed draws its own data, split, partition and initial model. "
        "A figure over fewer seeds says how many (n/"
        f"{len(seeds)}). Every model is scored on the same test steps as the exact reference rows. "
        "Wall per run: mean wall-clock (and CPU) seconds of one run with one torch thread, on a "
        f"{document['machine']['cpu_count']}-core {document['machine']['architecture']} machine, no GPU, "
        "shared with other jobs.",
    ]
    if document["quick"]:
        lines += ["", "**Smoke test (--quick): 1 round, 2 clients, 120 trajectories; these numbers mean nothing.**"]
    return lines


def _missing_lines(document: dict[str, Any]) -> list[str]:
    expected = len(document["seeds"])
    lines = []
    for cid, cell in document["cells"].items():
        if cell["unavailable"] is not None:
            lines.append(f"- `{cid}`: unavailable: {cell['unavailable']}")
        elif cell["seeds_done"] < expected:
            notes = [
                f"seed {run['seed']} {run['status']}" + (f" ({run['error']})" if "error" in run else "")
                for run in cell["runs"]
                if run["status"] != "done" and "error" in run
            ]
            if missing := [
                str(run["seed"]) for run in cell["runs"] if run["status"] == "missing" and "error" not in run
            ]:
                notes.append(f"seed{'s' if len(missing) > 1 else ''} {', '.join(missing)} not trained yet")
            lines.append(f"- `{cid}`: {cell['seeds_done']}/{expected} seeds; {'; '.join(notes)}")
    return ["", "## Missing cells", "", *(lines or ["None: every cell has every seed."])]


def _provenance_lines(document: dict[str, Any]) -> list[str]:
    runs_by_commit: dict[str, int] = {}
    for cell in document["cells"].values():
        for run in cell["runs"]:
            for commit in run.get("git_commits", []):
                runs_by_commit[commit] = runs_by_commit.get(commit, 0) + 1
    commits = ", ".join(f"`{c}` ({n} runs)" for c, n in sorted(runs_by_commit.items())) or "none yet"
    return [
        "",
        "## Provenance",
        "",
        f"The code that trained the runs (the git commit in each run's ledger): {commits}. Each cell's "
        "resolved configuration, per-run metrics and times are in the JSON file.",
    ]


def _paper_mean(row: dict[str, Any], *, metric: str) -> float | None:
    return None if row["paper"] is None else float(row["paper"][metric].split("±")[0])


def _standing_lines(document: dict[str, Any], methods: dict[str, list[dict[str, Any]]]) -> list[str]:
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
        common = _common_seeds(document, rows)
        for metric in METRICS:
            ours = functools.partial(_common_mean, document=document, metric=metric, seeds=common)
            value, best, best_value, rank = _standing(fedskill, baselines, rows, ours)
            difference = "—"
            if best is not None and value is not None:
                per_seed = (_seed_values(document, r, metric) for r in (best, fedskill))
                difference = _paired_change(*per_seed, seeds=common)
            paper = functools.partial(_paper_mean, metric=metric)
            paper_value, _, paper_best, paper_rank = _standing(fedskill, baselines, rows, paper)
            paper_difference = "—" if paper_value is None or paper_best is None else f"{paper_value - paper_best:+.4f}"
            best_text = "missing" if best is None else f"{best['label']} {best_value:.4f}"
            lines.append(
                f"| {dataset} | {METRIC_NAMES[metric]} | {_value_text(value)} | {best_text} "
                f"| {difference} | {rank} | {', '.join(map(str, common)) or 'none in common'} "
                f"| {paper_difference} | {paper_rank} |"
            )
    return lines


def _common_seeds(document: dict[str, Any], rows: list[dict[str, Any]]) -> list[int]:
    """The seeds that every row with a result has finished."""
    finished = [set(seeds) for r in rows if (seeds := _seed_values(document, r, METRICS[0]))]
    return sorted(set.intersection(*finished)) if finished else []


def _ordering_lines(document: dict[str, Any], groups: dict[str, list[dict[str, Any]]]) -> list[str]:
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
        seeds = _common_seeds(document, rows)
        for metric in METRICS:
            pairs = [
                (ours, paper, r["label"])
                for r in rows
                if (ours := _common_mean(r, document=document, metric=metric, seeds=seeds)) is not None
                and (paper := _paper_mean(r, metric=metric)) is not None
            ]
            if len(pairs) < 2:
                lines.append(f"| {name} | {METRIC_NAMES[metric]} | {len(pairs)} | — | — | — | — |")
                continue
            tau = stats.kendalltau([pair[0] for pair in pairs], [pair[1] for pair in pairs])
            first_ours, first_paper = (max(pairs, key=lambda pair: pair[i])[2] for i in (0, 1))
            lines.append(
                f"| {name} | {METRIC_NAMES[metric]} | {len(pairs)} | {tau.statistic:+.2f} | {tau.pvalue:.2g} "
                f"| {first_ours} | {first_paper} |"
            )
    return lines


def _common_mean(row: dict[str, Any], *, document: dict[str, Any], metric: str, seeds: list[int]) -> float | None:
    """The row's mean over ``seeds`` (None without seeds, or for a row without a result)."""
    values = _seed_values(document, row, metric)
    if not seeds or not values:
        return None
    return statistics.fmean(values[seed] for seed in seeds)


def _standing(
    fedskill: dict[str, Any],
    baselines: list[dict[str, Any]],
    rows: list[dict[str, Any]],
    value: Callable[[dict[str, Any]], float | None],
) -> tuple[float | None, dict[str, Any] | None, float | None, str]:
    """FedSkill's value, the best baseline row and its value, and FedSkill's rank as text."""
    mine = value(fedskill)
    measured = [(v, i) for i, r in enumerate(baselines) if (v := value(r)) is not None]
    if not measured:
        return mine, None, None, "—"
    best_value, best = max(measured)
    if mine is None:
        return mine, baselines[best], best_value, "—"
    rank = 1 + sum(1 for r in rows if (v := value(r)) is not None and v > mine)
    ranked = sum(1 for r in rows if value(r) is not None)
    return mine, baselines[best], best_value, f"{rank} of {ranked}"


def _value_text(value: float | None) -> str:
    return "missing" if value is None else f"{value:.4f}"


def _paired_change(before: dict[int, float], after: dict[int, float], *, seeds: list[int]) -> str:
    """after − before over ``seeds``: the mean and, over two seeds or more, the sample standard
    deviation of the per-seed changes (a seed is the same data in both, so the pairs share its noise)."""
    changes = [after[seed] - before[seed] for seed in seeds]
    mean = statistics.fmean(changes)
    return f"{mean:+.4f}" if len(changes) < 2 else f"{mean:+.4f} ± {statistics.stdev(changes):.4f}"


def _seed_values(document: dict[str, Any], row: dict[str, Any], metric: str) -> dict[int, float]:
    """The row's figure for ``metric`` of every finished seed."""
    runs = document["cells"][row["cell"]]["runs"]
    return {run["seed"]: run["metrics"][row["average"]][metric] for run in runs if run["status"] == "done"}


def _dp_cost_lines(document: dict[str, Any]) -> list[str]:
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


def _paired_figure(document: dict[str, Any], before: dict[str, Any], after: dict[str, Any], metric: str) -> str:
    """ "mean before → mean after (change ± spread, n)" over the seeds both rows have."""
    first, second = (_seed_values(document, r, metric) for r in (before, after))
    seeds = sorted(set(first) & set(second))
    if not seeds:
        return "missing"
    mean_before, mean_after = (statistics.fmean(values[s] for s in seeds) for values in (first, second))
    count = "" if len(seeds) == len(document["seeds"]) else f", n = {len(seeds)}"
    return f"{mean_before:.4f} → {mean_after:.4f} ({_paired_change(first, second, seeds=seeds)}{count})"


def _ablation_lines(document: dict[str, Any]) -> list[str]:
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
            paper_base, paper_row = (_paper_mean(r, metric=metric) for r in (base, row))
            paper_change = "—" if paper_base is None or paper_row is None else f"{paper_row - paper_base:+.4f}"
            figures += [_paired_figure(document, base, row, metric), paper_change]
        lines.append(f"| {row['label']} | {' | '.join(figures)} |")
    return lines


def render_table3(document: dict[str, Any]) -> str:
    lines = _intro(document)
    lines += [
        "",
        "Rows: FedSkill_Avg and FedSkill_Prox average the clients' prototypes; FedSkill clusters them "
        "(knowledge alignment), so it has no global model and shows the clients' local models. "
        "The rows after the methods are the exact references of the data source (the limit any model "
        "can reach on these test steps), then every method at epsilon "
        f"{DP_EPSILON:g} (DP-SGD per client, FedAvg, secure aggregation on; every method with the "
        "configuration's DP policy width and activation, the same for all), which the paper does not have.",
    ]
    datasets = dict.fromkeys(document["cells"][r["cell"]]["dataset"] for r in document["rows"])
    methods = {}  # per dataset: the rows the paper has too
    for dataset in datasets:
        rows = [r for r in document["rows"] if document["cells"][r["cell"]]["dataset"] == dataset]
        methods[DATASET_NAMES[dataset]] = [r for r in rows if r["group"] == "methods"]
        lines += ["", f"## {DATASET_NAMES[dataset]}", "", *_header("Method")]
        lines += [_row_line(r, document) for r in methods[DATASET_NAMES[dataset]]]
        if dataset == "gridworld":
            lines.append("| ACIL_Avg, ACIL_Prox | — | — | — | — | — | — | — | — | — |")
        lines += _reference_lines(document, dataset)
        lines += [_row_line(r, document) for r in rows if r["group"] == "dp"]
    if "gridworld" in datasets:
        lines += ["", "ACIL needs negative trajectories, which the grid-world does not have (as in the paper)."]
    lines += _standing_lines(document, methods) + _ordering_lines(document, methods) + _dp_cost_lines(document)
    lines += _missing_lines(document) + _provenance_lines(document)
    return "\n".join(lines) + "\n"


def render_table4(document: dict[str, Any]) -> str:
    lines = _intro(document)
    lines += [
        "",
        "The base model is FedSkill on sepsis (Table 3's FedSkill cell, the same runs); each other row "
        "changes one setting of it: a loss weight set to 0, the number of prototypes k (with as many "
        "clusters), or hard skill selection (Gumbel-Softmax), which DP-SGD does not allow, so the table is "
        "non-DP. Each figure is the clients' local models' average.",
        "",
        *_header("Row"),
    ]
    lines += [_row_line(row, document) for row in document["rows"]]
    lines += _reference_lines(document, "sepsis")
    lines += _ablation_lines(document) + _ordering_lines(document, {"Table 4's rows": document["rows"]})
    lines += _missing_lines(document) + _provenance_lines(document)
    return "\n".join(lines) + "\n"


RENDERERS: dict[str, Callable[[dict[str, Any]], str]] = {"3": render_table3, "4": render_table4}


def render(document: dict[str, Any]) -> str:
    """The Markdown of a table's document (as read back from its JSON file)."""
    return RENDERERS[document["table"]](document)


def write_table(document: dict[str, Any], results: Path) -> dict[str, Any]:
    """Writes tableN.json and tableN.md; returns the document as its JSON file holds it."""
    results.mkdir(parents=True, exist_ok=True)
    text = json.dumps(document, indent=1, ensure_ascii=False) + "\n"
    (results / f"table{document['table']}.json").write_text(text, encoding="utf-8")
    stored = json.loads(text)
    (results / f"table{document['table']}.md").write_text(render(stored), encoding="utf-8")
    return stored


# --- the command line --------------------------------------------------------------------


@dataclass(frozen=True)
class Task:
    cell: Cell
    seed: int
    config: Config


FAILURES = (subprocess.CalledProcessError, StaleRun)  # a run that failed; the others go on


def outcomes(tasks: list[Task], train_task: Callable[[Task], str], jobs: int) -> Iterator[tuple[Task, str | Exception]]:
    """Each task with how it was trained, or the failure that stopped it, as they finish;
    ``jobs`` at a time (in this thread when 1, so that standard error stays this one's)."""
    if jobs == 1:
        for task in tasks:
            try:
                yield task, train_task(task)
            except FAILURES as err:
                yield task, err
        return
    with ThreadPoolExecutor(max_workers=jobs) as pool:
        futures: dict[Future[str], Task] = {pool.submit(train_task, task): task for task in tasks}
        for future in as_completed(futures):
            try:
                yield futures[future], future.result()
            except FAILURES as err:
                yield futures[future], err


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out-root", type=Path, help="where the run directories go (not read by --render-only)")
    parser.add_argument("--table", choices=(*TABLE_IDS, "all"), default="all")
    parser.add_argument("--dataset", choices=(*DATASETS, "all"), default="all", help="the datasets to train")
    parser.add_argument("--seeds", nargs="+", type=int, default=list(SEEDS))
    parser.add_argument("--methods", nargs="+", choices=METHOD_KINDS, default=list(METHOD_KINDS), help="model kinds")
    parser.add_argument("--jobs", type=int, default=1, help="runs at a time (default 1; --quick runs one at a time)")
    parser.add_argument("--quick", action="store_true", help="smoke test: 1 seed, 1 round, tiny data")
    parser.add_argument(
        "--retrain-recorded",
        action="store_true",
        help="train again the runs the JSON files record (reproduce them) unless --out-root holds them",
    )
    parser.add_argument("--render-only", action="store_true", help="regenerate the Markdown from the JSON files")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.out_root is None and (args.quick or not args.render_only):
        parser.error("--out-root is required (--render-only alone reads docs/results)")
    if args.jobs < 1:
        parser.error(f"--jobs must be at least 1, got {args.jobs}")
    if any(seed < 0 for seed in args.seeds) or len(set(args.seeds)) != len(args.seeds):
        parser.error(f"--seeds must be distinct non-negative integers, got {args.seeds}")
    seeds = args.seeds[:1] if args.quick else args.seeds
    tables = TABLE_IDS if args.table == "all" else (args.table,)
    results = args.out_root / "results" if args.quick else RESULTS_DIR

    if args.render_only:
        documents = {}
        for table in tables:
            path = results / f"table{table}.json"
            if not path.is_file():
                print(f"error: {path} not found; run without --render-only first", file=sys.stderr)
                return 2
            documents[table] = json.loads(path.read_text(encoding="utf-8"))
            (results / f"table{table}.md").write_text(render(documents[table]), encoding="utf-8")
        print(json.dumps({"results": str(results), "tables": documents}, indent=1, ensure_ascii=False))
        return 0

    datasets = DATASETS if args.dataset == "all" else (args.dataset,)
    cells = {row.cell.id: row.cell for table in tables for row in TABLES[table](args.quick)}
    selected = [
        Task(cell, seed, resolve(cell, seed, args.quick))
        for seed in seeds  # seed by seed: an interrupted table has every cell at the same count
        for cell in cells.values()
        if cell.dataset in datasets and cell.kind in args.methods and unavailable_reason(cell, seed, args.quick) is None
    ]
    # Read once: the files are rewritten after every run.
    recorded = {} if args.retrain_recorded else recorded_runs(results)

    def finished(task: Task) -> bool:
        found = recorded_run(task.cell, task.seed, args.quick, recorded)
        return read_run(run_dir(args.out_root, task.cell, task.seed), task.seed, task.config, found)["status"] == "done"

    tasks = [task for task in selected if not finished(task)]
    runner = run_cli_in_process if args.quick else run_cli_in_subprocess
    errors: dict[tuple[str, int], str] = {}
    launched = {"trained": 0, "resumed": 0, "restarted": 0, "failed": 0}

    def write_all() -> dict[str, Any]:
        documents = (table_document(table, seeds, args.quick, args.out_root, errors, recorded) for table in tables)
        return {document["table"]: write_table(document, results) for document in documents}

    def train_task(task: Task) -> str:
        return train_one(run_dir(args.out_root, task.cell, task.seed), task.seed, task.config, runner)

    print(
        f"{len(selected)} runs selected: {len(selected) - len(tasks)} finished (read), {len(tasks)} to train "
        f"into {args.out_root}",
        file=sys.stderr,
        flush=True,
    )
    jobs = 1 if args.quick else args.jobs  # in this process, runs share torch's global generator
    for number, (task, outcome) in enumerate(outcomes(tasks, train_task, jobs), start=1):
        prefix = f"[{number}/{len(tasks)}] {task.cell.id} seed {task.seed}"
        if isinstance(outcome, Exception):
            message = (getattr(outcome, "stderr", None) or str(outcome)).strip().splitlines()
            errors[task.cell.id, task.seed] = message[-1] if message else repr(outcome)
            launched["failed"] += 1
            print(f"{prefix}: failed: {errors[task.cell.id, task.seed]}", file=sys.stderr, flush=True)
            continue
        launched[outcome] += 1
        record = read_run(run_dir(args.out_root, task.cell, task.seed), task.seed, task.config)
        local = record["metrics"]["local"]
        figures = ", ".join(f"{METRIC_NAMES[m]} {local[m]:.4f}" for m in METRICS)
        print(
            f"{prefix}: {outcome} in {record['wall_s']} s (CPU {record['cpu_s']} s); local {figures}",
            file=sys.stderr,
            flush=True,
        )
        write_all()  # an interrupted table keeps every run finished so far
    documents = write_all()
    summary = {
        "results": str(results),
        "out_root": str(args.out_root),
        "launched": launched,
        "read": len(selected) - len(tasks),  # finished before this invocation (a run directory or a record)
        "tables": documents,
    }
    print(json.dumps(summary, indent=1, ensure_ascii=False))
    return 0


if __name__ == "__main__":
    sys.exit(main())
