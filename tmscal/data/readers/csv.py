"""CSV logs: ``,`` ``;`` or tab separated, ``.`` or ``,`` decimals, a header row, and an
optional unit row (GT-SUITE style) or units in brackets (``T_out [degC]``).

The separator, the decimal mark and the unit row are detected from the file's first lines
(``sep`` and ``decimal`` override the detection). The numbers are parsed by pyarrow's
multi-threaded CSV reader; when it refuses a column (padded or otherwise unusual numbers),
that column is re-read as text and converted by pandas, which either succeeds or names the
first cell that is not a number.
"""

from __future__ import annotations

import csv as _csv
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pacsv

from tmscal.data.readers import RawSource, names_and_units, text_head
from tmscal.data.units import UNITS
from tmscal.errors import ConfigError, DataError

SEPARATORS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "\\t": "\t"}
DECIMALS = (".", ",")
SNIFF_LINES = 50
NULL_VALUES = frozenset(pacsv.ConvertOptions().null_values)
_NUMBER = re.compile(r"^[+-]?(\d+([.,]\d*)?|[.,]\d+)([eE][+-]?\d+)?$")
_DECIMAL_COMMA = re.compile(r"^[+-]?\d*,\d+([eE][+-]?\d+)?$")


def _fields(line: str, sep: str) -> list[str]:
    return [f.strip() for f in next(_csv.reader([line], delimiter=sep), [])]


def _is_number(field: str) -> bool:
    return bool(_NUMBER.match(field)) or field.lower() in ("nan", "inf", "-inf", "+inf")


def detect_separator(lines: list[str]) -> str:
    """The separator giving every sampled line the same number (> 1) of fields.

    Tab and ``;`` are tried before ``,``, which may be a decimal mark.
    """
    for sep in ("\t", ";", ","):
        counts = {len(_fields(line, sep)) for line in lines}
        if len(counts) == 1 and counts.pop() > 1:
            return sep
    header = lines[0]
    best = max(("\t", ";", ","), key=header.count)
    return best if header.count(best) else ","


def detect_decimal(fields: list[str], sep: str) -> str:
    """``,`` when the separator is not ``,`` and some number is written with a decimal comma."""
    if sep != "," and any(_DECIMAL_COMMA.match(f) for f in fields):
        return ","
    return "."


def _check_options(sep, decimal) -> tuple[str | None, str | None]:
    if sep is not None and sep.lower() not in SEPARATORS:
        raise ConfigError(f"separator {sep!r} is not one of ',', ';', 'tab'")
    if decimal is not None and decimal not in DECIMALS:
        raise ConfigError(f"decimal mark {decimal!r} is not one of '.', ','")
    return (None if sep is None else SEPARATORS[sep.lower()]), decimal


def read(path: Path, *, columns=None, text_columns=(), sep=None, decimal=None) -> RawSource:
    """Read a CSV log.

    Parameters
    ----------
    path : Path
    columns : list of str or None
        Names (units stripped) to read; None reads all; names the file lacks are skipped.
    text_columns : collection of str
        Columns that may hold text (ISO 8601 timestamps, case labels).
    sep : {",", ";", "\\t", "tab"} or None
    decimal : {".", ","} or None

    Returns
    -------
    RawSource
        Numeric columns as float64 (NaN where empty); text columns as float64 when every
        sampled cell is a number, else object (str).
    """
    sep, decimal = _check_options(sep, decimal)
    text, encoding, whole = text_head(path)
    all_lines = text.splitlines()
    n_blank = next((i for i, line in enumerate(all_lines) if line.strip()), None)
    if n_blank is None:
        raise DataError(f"no line break in the first {len(text)} characters; expected one sample per line", file=path)
    lines = [line for line in all_lines[n_blank:] if line.strip()][: SNIFF_LINES + 2]
    sep = sep or detect_separator(lines)
    headers = _fields(lines[0].lstrip("\ufeff"), sep)
    body = [_fields(line, sep) for line in lines[1:]]
    if not body and whole:
        raise DataError("the file has a header row but no data rows", file=path, row=n_blank + 2)
    unit_row = _unit_row(body[0]) if body else None
    data = body[unit_row is not None:]
    if not data and whole:
        raise DataError("the file has a header row and a unit row but no data rows", file=path, row=n_blank + 3)
    cells = [f for row in data for f in row if f]
    if not any(_is_number(f) or _is_number(f.replace(",", ".")) for f in cells):
        raise DataError(
            f"no numeric data: none of the first {len(body)} rows after the header holds a number", file=path,
            row=n_blank + 2,
        )
    decimal = decimal or detect_decimal(cells, sep)

    names, units, raw = names_and_units(headers, path)
    if unit_row is not None:
        for name, unit in zip(names, unit_row):
            if not unit:
                continue
            if units.get(name, unit) != unit:
                raise DataError(
                    f"the header says [{units[name]}] but the unit row says {unit!r}", file=path, column=name,
                    row=n_blank + 2,
                )
            units[name] = unit
    skip = n_blank + 1 + (unit_row is not None)
    first_row = skip + 1
    wanted = names if columns is None else [n for n in dict.fromkeys(columns) if n in raw]
    sample = {n: [row[i] for row in data if i < len(row)] for i, n in enumerate(names)}
    text_cols = {
        n for n in wanted if n in text_columns and not all(_is_number(f.replace(decimal, ".")) or not f for f in sample[n])
    }

    def arrow_read(types) -> dict[str, pa.ChunkedArray]:
        table = pacsv.read_csv(
            path,
            read_options=pacsv.ReadOptions(column_names=headers, skip_rows=skip, encoding=_arrow_encoding(encoding)),
            parse_options=pacsv.ParseOptions(delimiter=sep),
            convert_options=pacsv.ConvertOptions(
                include_columns=[raw[n] for n in wanted],
                column_types={raw[n]: types(n) for n in wanted},
                decimal_point=decimal,
                strings_can_be_null=True,
            ),
        )
        return {n: table.column(raw[n]) for n in wanted}

    try:
        out = _to_numpy(arrow_read(lambda n: pa.string() if n in text_cols else pa.float64()))
    except pa.ArrowInvalid as exc:
        if "conversion error" not in str(exc):
            raise _parse_error(path, exc, headers, sep, skip, encoding) from None
        out = _to_numpy(arrow_read(lambda n: pa.string()))
        for n in wanted:
            if n in text_columns:
                try:
                    out[n] = numbers_from_text(out[n], decimal, path, n, first_row)
                except DataError:
                    pass  # text it may be: timestamps or case labels
            else:
                out[n] = numbers_from_text(out[n], decimal, path, n, first_row)
    if not out or len(next(iter(out.values()))) == 0:
        raise DataError("the file has a header row but no data rows", file=path, row=first_row)
    return RawSource(
        path=path, format="csv", names=names, columns=out, units=units, first_row=first_row,
        options={"sep": sep, "decimal": decimal, "unit_row": unit_row is not None, "encoding": encoding},
    )


def _unit_row(fields: list[str]) -> list[str] | None:
    """The row after the header is a unit row when every field looks like a unit.

    A field looks like a unit when it is empty, an allowed unit symbol (``m3/h``, ``1``) or
    holds no digit (``°C``, ``-``); at least one must be more than empty or ``1``.
    """
    if not any(f not in ("", "1") for f in fields):
        return None
    if all(not f or f in UNITS or not any(ch.isdigit() for ch in f) for f in fields):
        return fields
    return None


def _arrow_encoding(encoding: str) -> str:
    return "utf8" if encoding.startswith("utf-8") else encoding


def _to_numpy(chunked: dict[str, pa.ChunkedArray]) -> dict[str, np.ndarray]:
    """Columns as numpy, each arrow column released as soon as it is converted (peak memory)."""
    pool = pa.default_memory_pool()
    out = {}
    for n in list(chunked):
        out[n] = chunked.pop(n).to_numpy()
        pool.release_unused()
    return out


def numbers_from_text(cells: np.ndarray, decimal: str, path: Path, column: str, first_row: int) -> np.ndarray:
    """Convert text cells to float64; :class:`DataError` at the first cell that is not a number."""
    s = pd.Series(cells, dtype="string").str.strip()
    if decimal != ".":
        s = s.str.replace(decimal, ".", regex=False)
    empty = s.isna() | (s == "") | s.isin(NULL_VALUES)
    values = pd.to_numeric(s.mask(empty), errors="coerce")
    bad = np.flatnonzero(values.isna().to_numpy() & ~empty.to_numpy())
    if bad.size:
        i = int(bad[0])
        raise DataError(f"expected a number, found {cells[i]!r}", file=path, column=column, row=first_row + i)
    return values.to_numpy(dtype=float, na_value=np.nan)


def _parse_error(path: Path, exc: Exception, headers: list[str], sep: str, skip: int, encoding: str) -> DataError:
    """A :class:`DataError` at the first line whose field count differs from the header's."""
    with open(path, encoding=encoding, errors="replace", newline="") as fh:
        reader = _csv.reader(fh, delimiter=sep)
        for row in reader:
            if reader.line_num > skip and row and len(row) != len(headers):
                return DataError(
                    f"expected {len(headers)} fields as in the header, found {len(row)}", file=path,
                    row=reader.line_num,
                )
    return DataError(f"cannot parse as CSV: {exc}", file=path)
