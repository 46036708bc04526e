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
import json
import sys
from pathlib import Path
from typing import Any

from cli_train import run_cli_in_process, run_cli_in_subprocess

from .cells import (
    DATASETS,
    METHOD_KINDS,
    METRIC_NAMES,
    METRICS,
    REPO,
    SEEDS,
    TABLE_IDS,
    TABLES,
    resolve,
    unavailable_reason,
)
from .documents import RunSources, table_document, write_table
from .records import read_run, recorded_run, recorded_runs
from .render import render
from .runs import Task, outcomes, run_dir, train_one

RESULTS_DIR = REPO / "docs" / "results"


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


def render_only(tables: tuple[str, ...], results: Path) -> int:
    """Regenerates each table's Markdown from its JSON file in ``results``; prints the documents."""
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


def main(argv: list[str] | None = None) -> int:
    """Trains the selected runs not yet finished, rewriting the tables after each; 0 when done."""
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
        return render_only(tables, results)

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

    sources = RunSources(seeds, args.quick, args.out_root, recorded, errors)

    def write_all() -> dict[str, Any]:
        documents = (table_document(table, sources) for table in tables)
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
