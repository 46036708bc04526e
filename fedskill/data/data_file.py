"""One data file, read and checked column by column: its labels, numbers and steps.

Every check is columnar (pyarrow, then numpy), so no Python code runs per row, and every
malformed value raises ``DataFileError`` with one line naming the file, the row or
trajectory, and the column. ``trajectory_steps`` puts the rows in trajectory order with one
sort and checks each trajectory's steps; ``FilesSource`` (``fedskill.data.files``) builds
the trajectories from them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from fedskill.data.file_formats import (
    OUTCOME,
    RESERVED_COLUMNS,
    STEP,
    TRAJECTORY_ID,
    DataFileError,
    FileFormat,
    read_header,
    unreadable,
)
from fedskill.data.types import DIED, SURVIVED

# A text value that reads as a number, as arrow's string-to-float cast accepts it.
_NUMBER = r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$"


@dataclass(frozen=True, eq=False)
class DataFile:
    """One data file, read, with the names errors give its rows."""

    path: Path
    table: pa.Table
    format: FileFormat

    @classmethod
    def read(cls, path: Path, columns: Sequence[str] | None) -> DataFile:
        """``columns``: those to read (the rest of the file is not loaded), or None for all.
        Reading checks only that the file can be read and names each column once: the
        columns' contents are checked after."""
        form, names = read_header(path)
        try:
            table = form.read(path, None if columns is None else [c for c in columns if c in names])
        except (pa.ArrowException, OSError) as err:
            raise unreadable(path, err) from None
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
        if not (pa.types.is_integer(values.type) or is_text(values.type)):
            raise self.error(None, name, f"must hold integers or text, not {values.type}")
        if is_text(values.type) and (blank := pc.equal(pc.utf8_trim_whitespace(values), "")).to_numpy().any():
            raise self.error(_first(blank), name, "empty")
        return values

    def numbers(self, name: str) -> np.ndarray:
        """A feature column as float64: numbers (or booleans), none missing or infinite."""
        values = self.column(name)
        if is_text(values.type):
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
            looks_numeric = is_text(values.type) and pc.any(pc.match_substring_regex(values, _NUMBER)).as_py()
            if _is_numeric(values.type) or looks_numeric:
                features.append(name)
            else:
                ignored.append(name)
        return features, ignored


def is_text(kind: pa.DataType) -> bool:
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


def sorted_unique(values: pa.ChunkedArray) -> pa.Array:
    unique = pc.unique(values)
    return unique.take(pc.sort_indices(unique))


def codes(values: pa.ChunkedArray, vocabulary: pa.Array) -> np.ndarray:
    """Each value's position in ``vocabulary`` (int64); -1 where it is not in it."""
    return pc.fill_null(pc.index_in(values, value_set=vocabulary), -1).to_numpy().astype(np.int64)


# --- the rows in trajectory order -------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Steps:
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


def trajectory_steps(file: DataFile) -> Steps:
    """Sort the rows by (trajectory_id, step) and check that each trajectory's steps are
    0..T-1, each once."""
    ids = file.labels(TRAJECTORY_ID)
    steps = file.complete(STEP)
    if not pa.types.is_integer(steps.type):
        raise file.error(None, STEP, f"must hold integers 0, 1, 2, ..., not {steps.type}")
    unique_ids = sorted_unique(ids)
    id_codes = codes(ids, unique_ids)
    step_values = steps.to_numpy().astype(np.int64)
    order = np.lexsort((step_values, id_codes))  # by trajectory, then by step
    sorted_codes = id_codes[order]
    starts = np.flatnonzero(np.diff(sorted_codes, prepend=-1))
    result = Steps(order, starts, unique_ids)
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


def per_trajectory(file: DataFile, steps: Steps, column: str, values: np.ndarray) -> np.ndarray:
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


def outcomes(file: DataFile, steps: Steps) -> list[int | None]:
    """Each trajectory's outcome (None where unknown, or where the file has no outcome column)."""
    if not file.has(OUTCOME):
        return [None] * len(steps.starts)
    values = file.column(OUTCOME)
    if not (pa.types.is_integer(values.type) or pa.types.is_boolean(values.type) or values.null_count == len(values)):
        raise file.error(None, OUTCOME, f"must hold {SURVIVED} (survived) or {DIED} (died), not {values.type}")
    # Unknown (empty) is -1 here, None on the trajectory.
    outcome_codes = pc.fill_null(pc.cast(values, pa.int64()), -1).to_numpy()
    bad = np.flatnonzero(~np.isin(outcome_codes, (SURVIVED, DIED, -1)))
    if len(bad):
        raise file.error(
            int(bad[0]), OUTCOME, f"{outcome_codes[bad[0]]} is neither {SURVIVED} (survived) nor {DIED} (died)"
        )
    return [None if code == -1 else int(code) for code in per_trajectory(file, steps, OUTCOME, outcome_codes)]
