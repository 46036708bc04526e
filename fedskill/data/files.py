"""Each site's own trajectories, read from Parquet or CSV files in a long format.

One row per step of a trajectory (docs/data_files.md)::

    trajectory_id, step, action, <feature columns...>[, outcome][, site]

``step`` runs 0..T-1 within each trajectory, every step once. The features are the other
numeric columns, or those ``features`` names, in that order. ``action`` holds labels,
integers or strings; the action ids are their positions in the sorted labels (or in a
vocabulary given as ``actions``). ``outcome``, where present, is 1 (survived) or 0 (died) on
every row of a trajectory. Several files are one site each; one file with a ``site`` column
is one site per label; one file without it is one pool, partitioned like any other source.

Reading is columnar (pyarrow, then numpy): rows are put in trajectory order by one sort and
cut into trajectories with ``np.split``, so no Python code runs per row. Every malformed
input raises ``DataFileError`` with one line naming the file, the row or trajectory, and
the column.

No scaling is computed from the data: statistics of a site's rows would leave the site with
the model, and a scaling computed from the training data makes every trajectory's input
depend on the others, which DP-SGD's per-trajectory sensitivity does not allow. Features are
used as they are, or scaled by constants the configuration gives (``scaling``).

This module is the source (``FilesSource``); the formats are in ``fedskill.data.file_formats``,
the checks of one file's columns and steps in ``fedskill.data.data_file``, and the writer
behind ``data export`` in ``fedskill.data.file_export``. Their public names are importable
from here too.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fedskill.data.data_file import (
    DataFile,
    Steps,
    codes,
    is_text,
    outcomes,
    per_trajectory,
    sorted_unique,
    trajectory_steps,
)
from fedskill.data.file_export import new_file_format, random_sites, trajectory_table, write_table
from fedskill.data.file_formats import (
    ACTION,
    FORMATS,
    OUTCOME,
    REQUIRED_COLUMNS,
    RESERVED_COLUMNS,
    SITE,
    STEP,
    TRAJECTORY_ID,
    DataFileError,
    FileFormat,
    file_format,
    read_header,
)
from fedskill.data.types import SourceData, SourceMetadata, SourceOffer, Trajectory

__all__ = [
    "ACTION",
    "FORMATS",
    "OUTCOME",
    "REQUIRED_COLUMNS",
    "RESERVED_COLUMNS",
    "SEGMENT_LENGTH",
    "SITE",
    "STEP",
    "TRAJECTORY_ID",
    "DataFileError",
    "FileFormat",
    "FilesData",
    "FilesSource",
    "file_format",
    "new_file_format",
    "random_sites",
    "trajectory_table",
    "write_table",
]

# The files say nothing about which m suits them; data.segment_length decides (its default).
SEGMENT_LENGTH = 8


@dataclass(frozen=True, eq=False)
class _Part:
    """One file's trajectories, in trajectory_id order, before the action labels are coded."""

    file: DataFile
    steps: Steps
    states: np.ndarray  # (rows, d) float32, in sorted order
    outcomes: list[int | None]
    site_labels: np.ndarray | None  # one per trajectory, from the site column


@dataclass(frozen=True)
class FilesSource:
    """Trajectories from data files, one per site or one for all (module docstring).

    ``paths``: the files. ``features``: the feature columns, in order (None: every numeric
    column but the reserved ones, in the first file's order). ``scaling``: {feature: (mean,
    std)} constants; a feature becomes (x - mean) / std, the others stay as they are (None:
    no scaling). ``actions``: the action labels in id order, e.g. the training run's (None:
    the files' labels, sorted); a label outside them is an error.
    """

    offers: ClassVar[frozenset[SourceOffer]] = frozenset()  # recorded data: no world to play a policy in

    paths: Sequence[str | Path] | None = None
    features: Sequence[str] | None = None
    scaling: Mapping[str, Sequence[float]] | None = None
    actions: Sequence[str] | None = None

    def __post_init__(self) -> None:
        """What the configuration's checks of each key alone cannot see (they check the rest)."""
        if not self.paths:
            raise DataFileError("data.paths: no data files given; name one per site, or one for all")
        if self.features is not None and (clash := RESERVED_COLUMNS.intersection(self.features)):
            raise DataFileError(f"data.features: {sorted(clash)[0]!r} is a reserved column, not a feature")
        if self.features is not None and (unknown := sorted(set(self.scaling or {}) - set(self.features))):
            raise DataFileError(f"data.scaling: {unknown[0]!r} is not one of data.features")

    def check_available(self) -> None:
        """Refuse, before anything is written, what a file's name and header already show:
        a missing or unsupported file, or a missing required or listed column. Reads no rows."""
        for path in map(Path, self.paths or ()):
            _, names = read_header(path)
            for column in (*REQUIRED_COLUMNS, *(self.features or ())):
                if column not in names:
                    raise DataFileError(f"{path}: column {column!r}: missing")

    def dynamics(self) -> None:
        """Recorded data: no world to play a policy in."""
        return None

    def load(self, seed: int) -> SourceData:
        """The files' trajectories, ids 0..n-1 in file order, then trajectory_id order. The
        seed is unused: the files are the data."""
        return self.read().data

    def read(self) -> FilesData:
        assert self.paths  # __post_init__
        paths = [Path(path) for path in self.paths]
        columns = None if self.features is None else [*REQUIRED_COLUMNS, *self.features, OUTCOME, SITE]
        files = [DataFile.read(path, columns) for path in paths]
        for file in files:
            if file.table.num_rows == 0:
                whose = "its site" if len(files) > 1 else "the data"
                raise DataFileError(f"{file.path}: no rows, so {whose} would have no trajectory")
        features, notes = self._feature_names(files)
        if self.scaling is not None and (unknown := sorted(set(self.scaling) - set(features))):
            raise DataFileError(f"data.scaling: {unknown[0]!r} is not a feature column of {files[0].path}")
        if len(files) > 1 and (with_site := [f for f in files if f.has(SITE)]):
            raise DataFileError(
                f"{with_site[0].path}: a {SITE!r} column in one of several files; give one file per site "
                f"without it, or one file with it"
            )
        parts = [self._part(file, features) for file in files]
        action_names, actions = self._actions(parts)
        sites, site_names = _sites(parts)
        trajectories: list[Trajectory] = []
        for part, part_actions in zip(parts, actions):
            cut = part.steps.starts[1:]
            for states, acts, outcome in zip(
                np.split(part.states, cut), np.split(part_actions, cut), part.outcomes, strict=True
            ):
                site = None if sites is None else int(sites[len(trajectories)])
                trajectories.append(Trajectory(len(trajectories), states, acts, outcome=outcome, site=site))
        has_outcomes = any(t.outcome is not None for t in trajectories)
        if site_names:
            notes.append("sites: " + ", ".join(f"{i} = {name}" for i, name in enumerate(site_names)))
        metadata = SourceMetadata(
            feature_names=tuple(features),
            action_names=action_names,
            ordinal_actions=False,  # the files say nothing about an order
            segment_length=SEGMENT_LENGTH,
            # The paper's convention where outcomes are known: evaluate on the positive trajectories.
            evaluation_subset="survivors" if has_outcomes else "all",
        )
        data = SourceData(tuple(trajectories), metadata, references=(), notes=tuple(notes))
        return FilesData(data, sites, site_names)

    def _feature_names(self, files: Sequence[DataFile]) -> tuple[list[str], list[str]]:
        """The feature columns every file must have, and notes on columns left out."""
        if self.features is not None:
            for file in files:
                for name in self.features:
                    file.column(name)  # raises if missing
            return list(self.features), []
        first, ignored = files[0].numeric_columns()
        if not first:
            raise DataFileError(f"{files[0].path}: no feature columns (numeric columns besides {REQUIRED_COLUMNS})")
        for file in files[1:]:
            theirs, _ = file.numeric_columns()
            if set(theirs) != set(first):
                missing, extra = sorted(set(first) - set(theirs)), sorted(set(theirs) - set(first))
                differences = [f"missing {missing}" if missing else "", f"extra {extra}" if extra else ""]
                raise DataFileError(
                    f"{file.path}: its feature columns differ from {files[0].path}'s: "
                    f"{', '.join(d for d in differences if d)}"
                )
        notes = [f"{files[0].path}: non-numeric columns left out of the features: {ignored}"] if ignored else []
        return first, notes

    def _part(self, file: DataFile, features: Sequence[str]) -> _Part:
        steps = trajectory_steps(file)
        states = np.empty((file.table.num_rows, len(features)), dtype=np.float32)
        for j, name in enumerate(features):  # one column at a time: one float64 copy at most
            raw = values = file.numbers(name)
            if self.scaling is not None and name in self.scaling:
                mean, std = self.scaling[name]
                values = (values - mean) / std
            states[:, j] = _training_type(file, name, raw, values)[steps.order]
        site_labels = None
        if file.has(SITE):
            labels = file.labels(SITE)
            vocabulary = sorted_unique(labels)
            site_codes = per_trajectory(file, steps, SITE, codes(labels, vocabulary))
            site_labels = vocabulary.to_numpy(zero_copy_only=False)[site_codes]
        return _Part(file, steps, states, outcomes(file, steps), site_labels)

    def _actions(self, parts: Sequence[_Part]) -> tuple[tuple[str, ...], list[np.ndarray]]:
        """The action names in id order, and each part's action ids (in sorted row order)."""
        labels = [part.file.labels(ACTION) for part in parts]
        if self.actions is not None:
            vocabulary = pa.array([str(name) for name in self.actions], pa.string())
            labels = [pc.cast(column, pa.string()) for column in labels]
        else:
            text = [part.file.path for part, column in zip(parts, labels) if is_text(column.type)]
            numbers = [part.file.path for part, column in zip(parts, labels) if not is_text(column.type)]
            if text and numbers:
                raise DataFileError(f"{text[0]}: column {ACTION!r} holds text, but integers in {numbers[0]}")
            # Integers sort as numbers, text as text.
            vocabulary = sorted_unique(pa.chunked_array([pc.unique(column) for column in labels]))
        ids = []
        for part, column in zip(parts, labels):
            ids_of = codes(column, vocabulary)
            if (unseen := np.flatnonzero(ids_of < 0)).size:  # only with given actions
                row = int(unseen[0])
                raise part.file.error(
                    row, ACTION, f"{column[row].as_py()!r} is not an action of the run (data.actions)"
                )
            ids.append(ids_of[part.steps.order])
        return tuple(str(name) for name in vocabulary.to_pylist()), ids


def _training_type(file: DataFile, name: str, raw: np.ndarray, values: np.ndarray) -> np.ndarray:
    """A feature column (``values``: ``raw`` as scaled, both float64 in file row order) as
    float32, the type the model trains in: a value beyond its range is refused, not inf."""
    with np.errstate(over="ignore"):
        single = values.astype(np.float32)
    if not np.isfinite(single).all():
        row = int(np.flatnonzero(~np.isfinite(single))[0])
        scaled = f" is {values[row]:.3g} once scaled by data.scaling, not" if values is not raw else " is not"
        raise file.error(
            row,
            name,
            f"{raw[row]}{scaled} a finite float32 (the type the model trains in, at most "
            f"{float(np.finfo(np.float32).max):.2g} in size); fix the value or scale the column (data.scaling)",
        )
    return single


def _sites(parts: Sequence[_Part]) -> tuple[np.ndarray | None, tuple[str, ...]]:
    """Each trajectory's site index and the sites' names: one per file if there are several,
    one per label of the site column, or none (the trajectories are partitioned as usual)."""
    if len(parts) > 1:
        names = tuple(str(part.file.path) for part in parts)
        return np.repeat(np.arange(len(parts)), [len(part.outcomes) for part in parts]), names
    (part,) = parts
    labels = part.site_labels
    if labels is None:
        return None, ()
    if labels.dtype.kind in "iu":  # integer labels are the clients' numbers, 0..S-1
        present = np.unique(labels)
        missing = np.setdiff1d(np.arange(present[-1] + 1), present)
        if present[0] < 0 or missing.size:
            problem = f"site {present[0]} is no client number" if present[0] < 0 else f"site {missing[0]} is empty"
            raise part.file.error(
                None,
                SITE,
                f"{problem}: integer sites are the clients 0, 1, 2, ..., each with trajectories "
                "(text labels name sites freely)",
            )
        return labels.astype(np.int64), tuple(str(site) for site in present)
    names_in_order, index = np.unique(labels, return_inverse=True)
    return index.astype(np.int64), tuple(str(name) for name in names_in_order)


@dataclass(frozen=True, eq=False)
class FilesData:
    """What ``FilesSource.read`` gives: the source's data and, where the files say it, the
    site of each trajectory (index into ``site_names``, in trajectory order)."""

    data: SourceData
    sites: np.ndarray | None  # (n,) int64, or None: one pool
    site_names: tuple[str, ...]  # a file's path, or a label of the site column
