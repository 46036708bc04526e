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
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

from fedskill.data.splits import partition
from fedskill.data.types import DIED, SURVIVED, SourceData, SourceMetadata, SourceOffer, Trajectory

TRAJECTORY_ID, STEP, ACTION, OUTCOME, SITE = "trajectory_id", "step", "action", "outcome", "site"
REQUIRED_COLUMNS = (TRAJECTORY_ID, STEP, ACTION)
RESERVED_COLUMNS = frozenset({TRAJECTORY_ID, STEP, ACTION, OUTCOME, SITE})  # never features
# The files say nothing about which m suits them; data.segment_length decides (its default).
SEGMENT_LENGTH = 8

# A text value that reads as a number, as arrow's string-to-float cast accepts it.
_NUMBER = r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$"


class DataFileError(ValueError):
    """A data file (or a data.* setting) the user can fix: the CLI prints the one line and
    exits with code 2, as for a ``ConfigError``. Not a subclass of it: the sources must not
    import ``fedskill.config``, which reads their settings."""


# --- file formats --------------------------------------------------------------------------


def _read_parquet(path: Path, columns: Sequence[str] | None) -> pa.Table:
    return pq.read_table(path, columns=None if columns is None else list(columns))


def _read_csv(path: Path, columns: Sequence[str] | None) -> pa.Table:
    """Arrow infers each column's type from the file's first block; a later value of another
    kind (a word in a numeric column) makes the read fail. Then the file is read again as
    text, and each column's type is decided over all its values, so that the row is named."""
    include = None if columns is None else list(columns)
    convert = pa_csv.ConvertOptions(strings_can_be_null=True, include_columns=include)
    try:
        return pa_csv.read_csv(path, convert_options=convert)
    except pa.ArrowInvalid as err:
        if "conversion error" not in str(err):
            raise
    names = include if include is not None else pa_csv.open_csv(path).schema.names
    as_text = pa_csv.ConvertOptions(
        strings_can_be_null=True, include_columns=include, column_types={name: pa.string() for name in names}
    )
    table = pa_csv.read_csv(path, convert_options=as_text)
    return pa.table({name: _typed(table.column(name)) for name in table.column_names})


def _typed(text: pa.ChunkedArray) -> pa.ChunkedArray:
    """A text column as integers if all of its values are, else as floats, else as text."""
    for kind in (pa.int64(), pa.float64()):
        try:
            return pc.cast(text, kind)
        except pa.ArrowInvalid:
            continue
    return text


def _write_parquet(table: pa.Table, path: Path) -> None:
    pq.write_table(table, path)


def _write_csv(table: pa.Table, path: Path) -> None:
    pa_csv.write_csv(table, path)


@dataclass(frozen=True)
class FileFormat:
    read: Callable[[Path, Sequence[str] | None], pa.Table]  # the named columns only, or all of them
    write: Callable[[pa.Table, Path], None]
    row_name: Callable[[int], str]  # how an error names the data row with 0-based index i


FORMATS: dict[str, FileFormat] = {
    ".parquet": FileFormat(_read_parquet, _write_parquet, lambda i: f"row {i}"),
    # Line 1 is the header: data row i is on line i + 2.
    ".csv": FileFormat(_read_csv, _write_csv, lambda i: f"line {i + 2}"),
}


def file_format(path: Path) -> FileFormat:
    try:
        return FORMATS[path.suffix.lower()]
    except KeyError:
        raise DataFileError(
            f"{path}: unsupported file type {path.suffix or '(no suffix)'!r}; use {' or '.join(FORMATS)}"
        ) from None


# --- one file --------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _File:
    """One data file, read, with the names errors give its rows."""

    path: Path
    table: pa.Table
    format: FileFormat

    @classmethod
    def read(cls, path: Path, columns: Sequence[str] | None) -> _File:
        """``columns``: those to read (the rest of the file is not loaded), or None for all.
        Reading checks only that the file can be read and names each column once: the
        columns' contents are checked after."""
        form, names = _header(path)
        try:
            table = form.read(path, None if columns is None else [c for c in columns if c in names])
        except (pa.ArrowException, OSError) as err:
            raise _unreadable(path, err) from None
        return cls(path, table, form)

    def error(self, row: int | None, column: str, problem: str) -> DataFileError:
        where = "" if row is None else f"{self.format.row_name(row)}, "
        return DataFileError(f"{self.path}: {where}column {column!r}: {problem}")

    def trajectory_error(self, trajectory: object, row: int, column: str, problem: str) -> DataFileError:
        return DataFileError(
            f"{self.path}: trajectory {trajectory!r} ({self.format.row_name(row)}), column {column!r}: {problem}"
        )

    def has(self, column: str) -> bool:
        return column in self.table.column_names

    def column(self, name: str) -> pa.ChunkedArray:
        """The column, with dictionary encoding (pandas' categoricals) undone."""
        if not self.has(name):
            raise self.error(None, name, "missing")
        values = self.table.column(name)
        return pc.cast(values, values.type.value_type) if pa.types.is_dictionary(values.type) else values

    def complete(self, name: str) -> pa.ChunkedArray:
        """The column, which must have a value on every row."""
        values = self.column(name)
        if values.null_count:
            raise self.error(_first(pc.is_null(values)), name, "empty")
        return values

    def labels(self, name: str) -> pa.ChunkedArray:
        """A column of labels: integers or text, none of them empty."""
        values = self.complete(name)
        if not (pa.types.is_integer(values.type) or _is_text(values.type)):
            raise self.error(None, name, f"must hold integers or text, not {values.type}")
        if _is_text(values.type) and (blank := pc.equal(pc.utf8_trim_whitespace(values), "")).to_numpy().any():
            raise self.error(_first(blank), name, "empty")
        return values

    def numbers(self, name: str) -> np.ndarray:
        """A feature column as float64: numbers (or booleans), none missing or infinite."""
        values = self.column(name)
        if _is_text(values.type):
            numeric = pc.match_substring_regex(values, _NUMBER)
            if not pc.all(numeric).as_py():
                row = _first(pc.invert(pc.fill_null(numeric, True)))
                raise self.error(row, name, f"{values[row].as_py()!r} is not a number")
        elif not _is_numeric(values.type) and values.null_count < len(values):
            raise self.error(None, name, f"must hold numbers, not {values.type}")
        if values.null_count:
            raise self.error(_first(pc.is_null(values)), name, "missing (empty or NaN)")
        array = pc.cast(values, pa.float64()).to_numpy()
        if not np.isfinite(array).all():
            row = int(np.flatnonzero(~np.isfinite(array))[0])
            if np.isnan(array[row]):  # Parquet keeps NaN as a value; CSV reads it as empty
                raise self.error(row, name, "missing (empty or NaN)")
            raise self.error(row, name, f"{array[row]} is not a finite number")
        return array

    def numeric_columns(self) -> tuple[list[str], list[str]]:
        """(feature columns, ignored columns) when the features are not listed: every numeric
        column but the reserved ones. A text column in which some values read as numbers is
        a numeric column with a typing mistake, and is refused (``numbers``), not ignored."""
        features, ignored = [], []
        for name in self.table.column_names:
            if name in RESERVED_COLUMNS:
                continue
            values = self.column(name)
            looks_numeric = _is_text(values.type) and pc.any(pc.match_substring_regex(values, _NUMBER)).as_py()
            if _is_numeric(values.type) or looks_numeric:
                features.append(name)
            else:
                ignored.append(name)
        return features, ignored


def _header(path: Path) -> tuple[FileFormat, list[str]]:
    """The file's format and column names, read from its header (CSV) or footer (Parquet)."""
    form = file_format(path)
    if not path.is_file():
        raise DataFileError(f"{path}: no such file")
    try:
        names = list(pq.read_schema(path).names if form is FORMATS[".parquet"] else pa_csv.open_csv(path).schema.names)
    except (pa.ArrowException, OSError) as err:
        raise _unreadable(path, err) from None
    if repeated := sorted({name for name in names if names.count(name) > 1}):
        raise DataFileError(f"{path}: column {repeated[0]!r}: appears twice; column names must be unique")
    return form, names


def _unreadable(path: Path, err: Exception) -> DataFileError:
    first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return DataFileError(f"{path}: cannot be read as {path.suffix.lower()[1:]}: {first_line}")


def _is_text(kind: pa.DataType) -> bool:
    return bool(pa.types.is_string(kind) or pa.types.is_large_string(kind))


def _is_numeric(kind: pa.DataType) -> bool:
    return bool(
        pa.types.is_integer(kind)
        or pa.types.is_floating(kind)
        or pa.types.is_boolean(kind)
        or pa.types.is_decimal(kind)
    )


def _first(mask: pa.ChunkedArray | pa.Array) -> int:
    """The index of the first true value of a boolean column that has one."""
    return int(np.flatnonzero(mask.to_numpy(zero_copy_only=False))[0])


def _sorted_unique(values: pa.ChunkedArray) -> pa.Array:
    unique = pc.unique(values)
    return unique.take(pc.sort_indices(unique))


def _codes(values: pa.ChunkedArray, vocabulary: pa.Array) -> np.ndarray:
    """Each value's position in ``vocabulary`` (int64); -1 where it is not in it."""
    return pc.fill_null(pc.index_in(values, value_set=vocabulary), -1).to_numpy().astype(np.int64)


@dataclass(frozen=True, eq=False)
class _Steps:
    """One file's rows in trajectory order: trajectory i is rows ``order[starts[i]:ends[i]]``."""

    order: np.ndarray  # (rows,) file row of each sorted position
    starts: np.ndarray  # (trajectories,) sorted position of each trajectory's step 0
    ids: pa.Array  # (trajectories,) each trajectory's trajectory_id, sorted

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(np.append(self.starts, len(self.order)))

    def per_row(self, values: np.ndarray) -> np.ndarray:
        """A value per trajectory, repeated on each of its rows (in sorted order)."""
        return np.repeat(values, self.lengths)


def _steps(file: _File) -> _Steps:
    """Sort the rows by (trajectory_id, step) and check that each trajectory's steps are
    0..T-1, each once."""
    ids = file.labels(TRAJECTORY_ID)
    steps = file.complete(STEP)
    if not pa.types.is_integer(steps.type):
        raise file.error(None, STEP, f"must hold integers 0, 1, 2, ..., not {steps.type}")
    unique_ids = _sorted_unique(ids)
    id_codes = _codes(ids, unique_ids)
    step_values = steps.to_numpy().astype(np.int64)
    order = np.lexsort((step_values, id_codes))  # by trajectory, then by step
    sorted_codes = id_codes[order]
    starts = np.flatnonzero(np.diff(sorted_codes, prepend=-1))
    result = _Steps(order, starts, unique_ids)
    sorted_steps = step_values[order]
    expected = np.arange(len(order)) - result.per_row(starts)
    wrong = np.flatnonzero(sorted_steps != expected)
    if len(wrong):
        i = int(wrong[0])
        trajectory = unique_ids[int(sorted_codes[i])].as_py()
        got, want = int(sorted_steps[i]), int(expected[i])
        if want == 0:
            problem = f"starts at step {got}, not 0"
        elif got == sorted_steps[i - 1]:
            problem = f"step {got} appears twice (also {file.format.row_name(int(order[i - 1]))})"
        else:
            problem = f"step {want} is missing (step {want - 1} is followed by step {got})"
        raise file.trajectory_error(trajectory, int(order[i]), STEP, problem)
    return result


def _per_trajectory(file: _File, steps: _Steps, column: str, values: np.ndarray) -> np.ndarray:
    """The value of ``column`` (``values``, one per file row) of each trajectory, which must be
    the same on all of its rows."""
    in_order = values[steps.order]
    first = in_order[steps.starts]
    differs = np.flatnonzero(in_order != steps.per_row(first))
    if len(differs):
        i = int(differs[0])
        trajectory = steps.ids[int(np.searchsorted(steps.starts, i, side="right") - 1)].as_py()
        raise file.trajectory_error(
            trajectory, int(steps.order[i]), column, "differs between rows of the trajectory; it must be the same"
        )
    return first


def _outcomes(file: _File, steps: _Steps) -> list[int | None]:
    if not file.has(OUTCOME):
        return [None] * len(steps.starts)
    values = file.column(OUTCOME)
    if not (pa.types.is_integer(values.type) or pa.types.is_boolean(values.type) or values.null_count == len(values)):
        raise file.error(None, OUTCOME, f"must hold {SURVIVED} (survived) or {DIED} (died), not {values.type}")
    # Unknown (empty) is -1 here, None on the trajectory.
    codes = pc.fill_null(pc.cast(values, pa.int64()), -1).to_numpy()
    bad = np.flatnonzero(~np.isin(codes, (SURVIVED, DIED, -1)))
    if len(bad):
        raise file.error(int(bad[0]), OUTCOME, f"{codes[bad[0]]} is neither {SURVIVED} (survived) nor {DIED} (died)")
    return [None if code == -1 else int(code) for code in _per_trajectory(file, steps, OUTCOME, codes)]


# --- the source ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Part:
    """One file's trajectories, in trajectory_id order, before the action labels are coded."""

    file: _File
    steps: _Steps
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
            _, names = _header(path)
            for column in (*REQUIRED_COLUMNS, *(self.features or ())):
                if column not in names:
                    raise DataFileError(f"{path}: column {column!r}: missing")

    def load(self, seed: int) -> SourceData:
        """The files' trajectories, ids 0..n-1 in file order, then trajectory_id order. The
        seed is unused: the files are the data."""
        return self.read().data

    def read(self) -> FilesData:
        assert self.paths  # __post_init__
        paths = [Path(path) for path in self.paths]
        columns = None if self.features is None else [*REQUIRED_COLUMNS, *self.features, OUTCOME, SITE]
        files = [_File.read(path, columns) for path in paths]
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

    def _feature_names(self, files: Sequence[_File]) -> tuple[list[str], list[str]]:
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

    def _part(self, file: _File, features: Sequence[str]) -> _Part:
        steps = _steps(file)
        states = np.empty((file.table.num_rows, len(features)), dtype=np.float32)
        for j, name in enumerate(features):  # one column at a time: one float64 copy at most
            values = file.numbers(name)
            if self.scaling is not None and name in self.scaling:
                mean, std = self.scaling[name]
                values = (values - mean) / std
            states[:, j] = values[steps.order]
        site_labels = None
        if file.has(SITE):
            labels = file.labels(SITE)
            vocabulary = _sorted_unique(labels)
            codes = _per_trajectory(file, steps, SITE, _codes(labels, vocabulary))
            site_labels = vocabulary.to_numpy(zero_copy_only=False)[codes]
        return _Part(file, steps, states, _outcomes(file, steps), site_labels)

    def _actions(self, parts: Sequence[_Part]) -> tuple[tuple[str, ...], list[np.ndarray]]:
        """The action names in id order, and each part's action ids (in sorted row order)."""
        labels = [part.file.labels(ACTION) for part in parts]
        if self.actions is not None:
            vocabulary = pa.array([str(name) for name in self.actions], pa.string())
            labels = [pc.cast(column, pa.string()) for column in labels]
        else:
            text = [part.file.path for part, column in zip(parts, labels) if _is_text(column.type)]
            numbers = [part.file.path for part, column in zip(parts, labels) if not _is_text(column.type)]
            if text and numbers:
                raise DataFileError(f"{text[0]}: column {ACTION!r} holds text, but integers in {numbers[0]}")
            # Integers sort as numbers, text as text.
            vocabulary = _sorted_unique(pa.chunked_array([pc.unique(column) for column in labels]))
        ids = []
        for part, column in zip(parts, labels):
            codes = _codes(column, vocabulary)
            if (unseen := np.flatnonzero(codes < 0)).size:  # only with given actions
                row = int(unseen[0])
                raise part.file.error(
                    row, ACTION, f"{column[row].as_py()!r} is not an action of the run (data.actions)"
                )
            ids.append(codes[part.steps.order])
        return tuple(str(name) for name in vocabulary.to_pylist()), ids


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


# --- writing -------------------------------------------------------------------------------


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
