"""Writing trajectories in the long format ``FilesSource`` reads: the writer behind
``fedskill-secure data export``.

``trajectory_table`` lays the trajectories out as one row per step, ``random_sites`` gives
them sites to write in a ``site`` column, and ``write_table`` writes the table to a new
file that appears complete or not at all.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa

from fedskill.data.file_formats import (
    ACTION,
    OUTCOME,
    RESERVED_COLUMNS,
    SITE,
    STEP,
    TRAJECTORY_ID,
    DataFileError,
    FileFormat,
    file_format,
)
from fedskill.data.splits import partition
from fedskill.data.types import SourceMetadata, Trajectory


def trajectory_table(
    trajectories: Sequence[Trajectory], metadata: SourceMetadata, sites: np.ndarray | None
) -> pa.Table:
    """The trajectories in the long format: integer action ids as labels, the metadata's
    feature names as columns, ``outcome`` if any trajectory has one, ``site`` if given."""
    if clash := RESERVED_COLUMNS.intersection(metadata.feature_names):
        raise ValueError(f"a feature is named like a reserved column: {sorted(clash)}")
    lengths = np.array([len(t) for t in trajectories], dtype=np.int64)
    starts = np.cumsum(lengths) - lengths
    states = np.concatenate([t.states for t in trajectories])
    columns: dict[str, np.ndarray | pa.Array] = {
        TRAJECTORY_ID: np.repeat([t.id for t in trajectories], lengths),
        STEP: np.arange(lengths.sum()) - np.repeat(starts, lengths),
        ACTION: np.concatenate([t.actions for t in trajectories]),
    }
    columns.update({name: states[:, j] for j, name in enumerate(metadata.feature_names)})
    if any(t.outcome is not None for t in trajectories):
        outcomes = pa.array([t.outcome for t in trajectories], pa.int8())
        columns[OUTCOME] = outcomes.take(pa.array(np.repeat(np.arange(len(trajectories)), lengths)))
    if sites is not None:
        columns[SITE] = np.repeat(np.asarray(sites, dtype=np.int64), lengths)
    return pa.table(columns)


def random_sites(trajectories: Sequence[Trajectory], n_sites: int, seed: int) -> np.ndarray:
    """A site for each trajectory (in order), at random: ``n_sites`` shares that differ by at
    most one (``fedskill.data.splits.partition``)."""
    parts = partition(trajectories, n_sites, seed=seed)
    site_of = {t.id: site for site, part in enumerate(parts) for t in part}
    return np.array([site_of[t.id] for t in trajectories], dtype=np.int64)


def new_file_format(path: Path) -> FileFormat:
    """The format of a file to be written at ``path``, which must not exist yet."""
    form = file_format(path)
    if path.exists():
        raise DataFileError(f"{path} already exists; choose another --out or remove it")
    return form


def write_table(table: pa.Table, path: Path) -> None:
    """Write ``table`` to a new file at ``path`` in the format its suffix names; the file
    appears complete or not at all (written beside it, then renamed)."""
    form = new_file_format(path)
    partial = path.with_name(path.name + ".partial")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        form.write(table, partial)
        os.replace(partial, path)
    except OSError as err:
        partial.unlink(missing_ok=True)
        raise DataFileError(f"cannot write {path}: {err.strerror or err}") from None
