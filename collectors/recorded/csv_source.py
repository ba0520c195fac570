"""Read a mapping's signals from a CSV file with a header row (see ``sources`` for bags and logs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from collectors.recorded.mapping import UNITS, ImportMap, ImportMapError, mapped
from collectors.recorded.series import RawTopic, Recording, SourceError, sorted_series, to_si
from lfbl_data.errors import first_line


def read_csv(path: Path, mapping: ImportMap) -> Recording:
    """The mapping's signals from a CSV file with a header row.

    Raises:
        SourceError: the file is not a CSV, a named column is missing or not numeric.
    """
    signals = mapped(mapping.signals)
    wanted = list(dict.fromkeys([mapping.time.field, *(s.field for s in signals.values())]))
    separator = mapping.csv.separator
    with open(path, "rb") as f:
        first = f.read(4096)
    if b"\x00" in first or first.decode("utf-8", errors="replace").count("\ufffd") > 8:  # not text
        raise SourceError(f"{path} is not a text file (its first line holds binary bytes): give a CSV file")
    source: Path | bytes = path
    if b"\r" in first and b"\n" not in first:  # old Mac line ends, which polars reads as one line
        source = path.read_bytes().replace(b"\r", b"\n")
    header = _header(path, source, wanted, separator)
    try:
        frame = pl.read_csv(source, infer_schema_length=None, separator=separator)
    except pl.exceptions.PolarsError as err:
        why = _row_problem(source, len(header), separator) or first_line(err)
        raise SourceError(f"{path}: cannot read the mapped columns ({why})") from None
    columns = {}
    if mapping.time.unit == "datetime":  # ISO 8601 text (or a column polars typed as dates)
        columns[mapping.time.field] = _datetime_seconds(frame[mapping.time.field], path)
    for column in wanted:
        if column in columns:
            continue
        try:
            columns[column] = frame[column].cast(pl.Float64, strict=True).to_numpy()
        except pl.exceptions.PolarsError:
            text = frame[column].cast(pl.String).drop_nulls()
            bad = text.filter(text.cast(pl.Float64, strict=False).is_null())
            count, first = bad.len(), bad.head(1).to_list()[0]
            if first in frame.columns:  # the header row again: files joined with their headers
                line = frame[column].cast(pl.String).to_list().index(first) + 2  # the header is line 1
                raise SourceError(
                    f"{path}: the header row comes again inside the file ({count:,} time(s), first on line "
                    f"{line}): files joined with their headers? delete the repeated header rows"
                ) from None
            raise SourceError(
                f"{path}: column {column!r} holds {count:,} cell(s) that are not numbers (e.g. {first!r}); "
                "map a numeric column, or leave cells without a value empty"
            ) from None
    seconds = columns[mapping.time.field] * UNITS["time"].get(mapping.time.unit, 1.0)
    if not np.isfinite(seconds).any():
        raise SourceError(f"{path}: the time column {mapping.time.field!r} holds no numbers")
    good = np.isfinite(seconds)
    check_time_unit(path, mapping.time.unit, seconds[good])
    time_ns = np.round(seconds[good] * 1e9).astype(np.int64)
    series = {
        name: sorted_series(time_ns, to_si(name, s, columns[s.field][good])) for name, s in signals.items()
    }
    raw = RawTopic("csv", time_ns, {c: v[good] for c, v in _every_number(frame, columns).items()})
    del raw.values[mapping.time.field]  # each raw message's log time
    return Recording(series, [raw])


def _header(path: Path, source: Path | bytes, wanted: list[str], separator: str) -> list[str]:
    """The CSV's column names, refusing one that lacks a mapped column (naming a wrong separator)."""
    try:
        header = pl.read_csv(source, n_rows=0, separator=separator).columns
    except (pl.exceptions.PolarsError, UnicodeDecodeError) as err:
        raise SourceError(f"{path} is not a CSV file with a header row ({first_line(err)})") from None
    if missing := [c for c in wanted if c not in header]:
        if len(header) == 1 and (
            other := next((c for c in ";\t|," if c in header[0] and c != separator), None)
        ):
            raise ImportMapError(
                f"{path} has one column {header[0][:60]!r}: its columns are separated by {other!r}, "
                f"not {separator!r}; set csv.separator = {other!r}"
            )
        shown = ", ".join(header[:40]) + (" …" if len(header) > 40 else "")
        raise ImportMapError(
            f"column {missing[0]!r} named by the mapping is not in {path}; its columns: {shown}"
        )
    return header


def _every_number(frame: pl.DataFrame, mapped: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The mapped columns and every other column that holds numbers (text cells become NaN, left out
    of their messages), so ``lfbl-import log`` can later map a column this import did not."""
    columns = dict(mapped)
    for name in frame.columns:
        if name not in columns:
            values = frame[name].cast(pl.Float64, strict=False).to_numpy()
            if np.isfinite(values).any():
                columns[name] = values
    return columns


def _datetime_seconds(column: pl.Series, path: Path) -> np.ndarray:
    """Seconds since the epoch of a column of ISO 8601 date-times ("2024-05-01 12:00:00.125",
    "2024-05-01T12:00:00.125Z"); a value that does not parse is refused."""
    try:
        if column.dtype == pl.String:
            column = column.str.to_datetime(time_unit="ns", strict=True)
        if not column.dtype.is_temporal():
            raise pl.exceptions.InvalidOperationError("not a date-time")
        nanoseconds = column.cast(pl.Datetime("ns")).dt.epoch("ns")
    except pl.exceptions.PolarsError:
        bad = column.drop_nulls().head(1).to_list()
        raise SourceError(
            f"{path}: time column {column.name!r} is not ISO 8601 date-times (e.g. {bad[0]!r}); "
            "set time.unit to s, ms, us or ns for numbers"
        ) from None
    return nanoseconds.cast(pl.Float64).to_numpy() / 1e9


def _row_problem(source: Path | bytes, fields: int, separator: str) -> str | None:
    """The first line holding more fields than the header, named with its number (polars says only
    that one does); None when every line fits. Quoted fields are not parsed: this is for the message."""
    text = (
        source.decode("utf-8", "replace")
        if isinstance(source, bytes)
        else source.read_text("utf-8", "replace")
    )
    for number, line in enumerate(text.splitlines(), start=1):
        if line.count(separator) + 1 > fields and '"' not in line:
            return (
                f"line {number} holds {line.count(separator) + 1} fields, the header {fields}: mend or "
                "delete that line (a logger that wrote two rows into one?), or add the missing column "
                "names to the header"
            )
    return None


SAMPLE_SPACING = (1e-4, 2.0)
"""The spacing [s] of a car log's samples (median): faster than 10 kHz or slower than one sample in
2 s means the time column's unit is not the declared one."""


def check_time_unit(path: Path, unit: str, seconds: np.ndarray) -> None:
    """Refuse a time column whose samples, read in ``unit``, are spaced as no car logs them, naming
    the unit that fits (time in ms mapped as s reads as one sample in 10 s); datetime text is not
    checked. Times beyond what 64-bit nanoseconds hold (the year 2262) are refused too."""
    if unit == "datetime" or len(seconds) < 2:
        return
    steps = np.diff(np.unique(seconds))
    if not len(steps):  # one time stamp: the signals' own check says so
        return
    spacing = float(np.median(steps))
    low, high = SAMPLE_SPACING
    if low <= spacing <= high:
        if np.abs(seconds).max() > 9e9:
            raise ImportMapError(
                f"{path}: time column values reach {np.abs(seconds).max():.3g} s with time.unit = "
                f"{unit!r}, past the year 2262 that 64-bit nanoseconds reach: subtract a start time"
            )
        return
    scale = UNITS["time"][unit]
    fits = [u for u, f in UNITS["time"].items() if u != "µs" and low <= spacing / scale * f <= high]
    hint = f"is the time column in {fits[0]}? set time.unit = {fits[0]!r}" if fits else "check time.field"
    raise ImportMapError(
        f"{path}: read with time.unit = {unit!r}, the samples are {spacing:.3g} s apart (median), as no "
        f"car logs them (between {low:g} and {high:g} s): {hint}"
    )
