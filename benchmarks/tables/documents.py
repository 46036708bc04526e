"""A table's JSON document, built from its runs' records: per run and per cell the metrics,
wall and CPU seconds, the git commits that trained them and the resolved configuration;
and writing it, with the Markdown generated from it, as tableN.json and tableN.md."""

from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fedskill.model import MODEL_KINDS
from fedskill.provenance import git_commit

from .cells import METRICS, REFERENCES, TABLES, TITLES, Cell, Row, resolve, unavailable_reason
from .records import Recorded, cell_config, read_run, recorded_run
from .render import render
from .runs import run_dir
from .stats import spread


@dataclass(frozen=True)
class RunSources:
    """Which runs a table's document holds, and where each run's record is read from."""

    seeds: list[int]
    quick: bool
    out_root: Path  # the run directories, read first
    recorded: Recorded  # the runs the committed JSON files record, for the directories out_root lacks
    errors: dict[tuple[str, int], str]  # (cell id, seed) -> why it failed in this invocation; filled as runs fail


def cell_document(cell: Cell, sources: RunSources) -> dict[str, Any]:
    """The cell's runs (a run that failed in this invocation with its error) and their summary
    over the finished ones."""
    seeds, quick = sources.seeds, sources.quick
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
        found = recorded_run(cell, seed, quick, sources.recorded)
        run = read_run(run_dir(sources.out_root, cell, seed), seed, resolve(cell, seed, quick), found)
        if run["status"] in ("missing", "stale") and (cell.id, seed) in sources.errors:
            run = {"seed": seed, "status": "failed", "error": sources.errors[cell.id, seed]}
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


def table_document(table: str, sources: RunSources) -> dict[str, Any]:
    """Table ``table``'s document: its rows, every cell's runs and summary, the references."""
    rows = TABLES[table](sources.quick)
    cells = {row.cell.id: row.cell for row in rows}
    cell_documents = {cid: cell_document(cell, sources) for cid, cell in cells.items()}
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
        "quick": sources.quick,
        "seeds": sources.seeds,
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
        "references": references_document(rows, cell_documents, sources.seeds),
    }


def write_table(document: dict[str, Any], results: Path) -> dict[str, Any]:
    """Writes tableN.json and tableN.md; returns the document as its JSON file holds it."""
    results.mkdir(parents=True, exist_ok=True)
    text = json.dumps(document, indent=1, ensure_ascii=False) + "\n"
    (results / f"table{document['table']}.json").write_text(text, encoding="utf-8")
    stored = json.loads(text)
    (results / f"table{document['table']}.md").write_text(render(stored), encoding="utf-8")
    return stored
