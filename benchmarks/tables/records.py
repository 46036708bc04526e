"""What a finished run left: its record read from its run directory, or, for a run trained
on another machine, the record the committed tables' JSON files hold. A record made with
another configuration than its cell's has now is stale, never read as the cell's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from audit.ledger import read_entries
from audit.schema import LEDGER_FILE, METRICS_FILE, LedgerKind
from fedskill.config import Config, config_to_dict

from .cells import METRICS, REFERENCES, TABLE_IDS, Cell, resolve
from .runs import config_difference, first_difference, timing_file

# (cell id, seed) -> (the configuration of the cell the run was recorded under, the run's record)
Recorded = dict[tuple[str, int], tuple[dict[str, Any], dict[str, Any]]]


def cell_config(cell: Cell, quick: bool) -> dict[str, Any]:
    """The cell's resolved configuration as its JSON file holds it: every seed's, with the
    seeds (each run's own) left out."""
    config = config_to_dict(resolve(cell, 0, quick))
    config["seed"] = config["data"]["seed"] = None
    return json.loads(json.dumps(config))  # as read back from the file: lists, not tuples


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
