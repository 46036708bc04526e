"""The data files' formats (Parquet and CSV), their column names, and ``DataFileError``.

``file_format`` picks a format by the file's suffix; ``read_header`` reads a file's column
names only (a CSV's header, a Parquet file's footer), so that a file can be refused before
its rows are read. The columns' contents are checked in ``fedskill.data.data_file``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

TRAJECTORY_ID, STEP, ACTION, OUTCOME, SITE = "trajectory_id", "step", "action", "outcome", "site"
REQUIRED_COLUMNS = (TRAJECTORY_ID, STEP, ACTION)
RESERVED_COLUMNS = frozenset({TRAJECTORY_ID, STEP, ACTION, OUTCOME, SITE})  # never features


class DataFileError(ValueError):
    """A data file (or a data.* setting) the user can fix: the CLI prints the one line and
    exits with code 2, as for a ``ConfigError``. Not a subclass of it: the sources must not
    import ``fedskill.config``, which reads their settings."""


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


def read_header(path: Path) -> tuple[FileFormat, list[str]]:
    """The file's format and column names, read from its header (CSV) or footer (Parquet)."""
    form = file_format(path)
    if not path.is_file():
        raise DataFileError(f"{path}: no such file")
    try:
        names = list(pq.read_schema(path).names if form is FORMATS[".parquet"] else pa_csv.open_csv(path).schema.names)
    except (pa.ArrowException, OSError) as err:
        raise unreadable(path, err) from None
    if repeated := sorted({name for name in names if names.count(name) > 1}):
        raise DataFileError(f"{path}: column {repeated[0]!r}: appears twice; column names must be unique")
    return form, names


def unreadable(path: Path, err: Exception) -> DataFileError:
    """The error for a file that its format's reader refused."""
    first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return DataFileError(f"{path}: cannot be read as {path.suffix.lower()[1:]}: {first_line}")
