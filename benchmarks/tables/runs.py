"""Training a cell's runs: where each run's directory is, whether a directory was made with
its cell's configuration, training, continuing or restarting an unfinished run, and
running many of them ``--jobs`` at a time."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from concurrent.futures import Future, ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from cli_train import RunTimes, resume_arguments, train_arguments

from audit.schema import CONFIG_FILE
from fedskill.config import Config, config_to_dict, load_config, save_config

from .cells import Cell


def run_dir(out_root: Path, cell: Cell, seed: int) -> Path:
    return out_root / cell.id / f"seed{seed}"


def timing_file(run: Path) -> Path:
    """Where a finished run's wall and CPU seconds are kept: beside its directory, not in it."""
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


@dataclass(frozen=True)
class Task:
    """One run to train: a cell's seed, with its resolved configuration."""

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
