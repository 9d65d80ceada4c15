"""CSV logs: ``,`` ``;`` or tab separated, ``.`` or ``,`` decimals, a header row, and an
optional unit row (GT-SUITE style) or units in brackets (``T_out [degC]``).

The separator, the decimal mark and the unit row are detected from the file's first lines
(``sep`` and ``decimal`` override the detection), read line by line, so a header of any width
is seen whole. The file is then streamed through pyarrow's CSV reader in blocks, each block
converted to numbers as it comes, so memory holds the result and one block, never the file.
When pyarrow refuses a column (padded or otherwise unusual numbers), the file is streamed
again with the columns as text, converted by pandas, which either succeeds or names the
first cell that is not a number.

One decimal mark per file: in a file whose mark is ``,``, a cell holding ``.`` (``1.500``:
one and a half, or fifteen hundred?) is refused with its row, and in a file whose mark is
``.``, a cell holding ``,`` is not a number. Encodings: UTF-8 (with or without a byte-order
mark), UTF-16 and UTF-32 with a byte-order mark, else Windows-1252.
"""

from __future__ import annotations

import csv as _csv
import re
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.csv as pacsv

from tmscal.data.readers import MAX_LINE_CHARS, RawSource, line_numbers, names_and_units, text_head
from tmscal.data.units import UNITS
from tmscal.errors import ConfigError, DataError

SEPARATORS = {",": ",", ";": ";", "\t": "\t", "tab": "\t", "\\t": "\t"}
DECIMALS = (".", ",")
SNIFF_LINES = 50
BLOCK_BYTES = 4 << 20
"""pyarrow's block: the unit streamed and converted at a time (and the longest row it takes)."""
MAX_EXPECTED_ROWS = 1 << 23
"""The most rows a numeric column's buffer starts with (it grows by half beyond)."""
NULL_VALUES = frozenset(pacsv.ConvertOptions().null_values)
_NUMBER = re.compile(r"^[+-]?(\d+([.,]\d*)?|[.,]\d+)([eE][+-]?\d+)?$")
_DECIMAL_COMMA = re.compile(r"^[+-]?\d*,\d+([eE][+-]?\d+)?$")


def _fields(line: str, sep: str) -> list[str]:
    """A line's fields (quotes as in CSV), stripped; a field may be as long as a line may be."""
    if '"' not in line:
        return [f.strip() for f in line.split(sep)] if line else []
    limit = _csv.field_size_limit(MAX_LINE_CHARS)
    try:
        return [f.strip() for f in next(_csv.reader([line], delimiter=sep), [])]
    finally:
        _csv.field_size_limit(limit)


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
    head = text_head(path, SNIFF_LINES + 2)
    lines, n_blank, whole = head.lines, head.n_blank, head.whole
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
    line_of = line_numbers(path, head.encoding, skip)
    wanted = names if columns is None else [n for n in dict.fromkeys(columns) if n in raw]
    sample = {n: [row[i] for row in data if i < len(row)] for i, n in enumerate(names)}
    text_cols = {
        n for n in wanted if n in text_columns and not all(_is_number(f.replace(decimal, ".")) or not f for f in sample[n])
    }
    stream = _Stream(path, headers, raw, wanted, sep, decimal, skip, head.encoding, head.longest)
    try:
        out = stream.read(lambda n: pa.string() if n in text_cols else pa.float64(), convert=None)
    except _ConversionError:
        out = stream.read(lambda n: pa.string(), convert=lambda n, cells, row0: cells if n in text_columns else
                          numbers_from_text(cells, decimal, path, n, lambda i: line_of(row0 + i)))
        for n in wanted:
            if n in text_columns:
                try:
                    out[n] = numbers_from_text(out[n], decimal, path, n, line_of)
                except DataError:
                    pass  # text it may be: timestamps or case labels
    if not out or len(next(iter(out.values()))) == 0:
        raise DataError("the file has a header row but no data rows", file=path, row=skip + 1)
    return RawSource(
        path=path, format="csv", names=names, columns=out, units=units, first_row=skip + 1,
        options={"sep": sep, "decimal": decimal, "unit_row": unit_row is not None, "encoding": head.encoding},
        line_of=line_of,
    )


class _ConversionError(Exception):
    """pyarrow refused to convert a cell: read again as text."""


class _RowTooLong(Exception):
    """A row did not fit in one block."""


class _Stream:
    """The file's data rows, streamed block by block through pyarrow."""

    def __init__(self, path, headers, raw, wanted, sep, decimal, skip, encoding, longest):
        self.path, self.headers, self.raw, self.wanted = path, headers, raw, wanted
        self.sep, self.decimal, self.skip, self.encoding = sep, decimal, skip, encoding
        # a block must hold a whole row; a row far longer than the sampled ones is read again (read())
        self.block = int(min(max(BLOCK_BYTES, 8 * 4 * longest), 4 * MAX_LINE_CHARS))  # bytes: 4 per character at most
        # rows the file holds if its rows are like the sampled ones (capped: a guess, not a promise)
        self.expected_rows = int(min(path.stat().st_size / max(longest * 0.8, 1.0) + 16, MAX_EXPECTED_ROWS))

    def read(self, types, convert) -> dict[str, np.ndarray]:
        """Every wanted column as numpy: ``convert(name, text cells, first row index)`` per block
        when given, else pyarrow's own conversion (:class:`_ConversionError` if it refuses).
        A row longer than a block (far longer than the sampled rows) is read again with blocks
        four times as large, up to the longest line allowed."""
        while True:
            try:
                return self._read(types, convert)
            except _RowTooLong as exc:
                too_long = self._too_long_line(exc.args[0])
                if too_long is not None or self.block >= 4 * MAX_LINE_CHARS:
                    raise too_long or self._parse_error(None) from None
                self.block *= 4

    def _too_long_line(self, rows_read: int) -> DataError | None:
        """The error for a line beyond :data:`MAX_LINE_CHARS` in the block after ``rows_read``
        data rows, if there is one (so a file of junk is refused without reading it in larger
        blocks first)."""
        with open(self.path, encoding=self.encoding, errors="replace", newline=None) as fh:
            number, row, seen = 0, -1, 0
            while seen < 2 * self.block:
                line = fh.readline(MAX_LINE_CHARS + 1)
                if not line:
                    return None
                number += 1
                if number <= self.skip or not line.strip():
                    continue
                row += 1
                if row < rows_read:
                    continue
                if len(line) > MAX_LINE_CHARS:
                    return DataError(f"the line is longer than {MAX_LINE_CHARS >> 20} Mi characters; expected one "
                                     f"sample per line", file=self.path, row=number)
                seen += len(line)
        return None

    def _read(self, types, convert) -> dict[str, np.ndarray]:
        columns = {n: _Column(self.expected_rows) for n in self.wanted}
        pool = pa.default_memory_pool()
        n_rows = 0
        try:
            reader = pacsv.open_csv(
                self.path,
                read_options=pacsv.ReadOptions(column_names=self.headers, skip_rows=self.skip,
                                               encoding=_arrow_encoding(self.encoding), block_size=self.block),
                parse_options=pacsv.ParseOptions(delimiter=self.sep),
                convert_options=pacsv.ConvertOptions(
                    include_columns=[self.raw[n] for n in self.wanted],
                    column_types={self.raw[n]: types(n) for n in self.wanted},
                    decimal_point=self.decimal,
                    strings_can_be_null=True,
                ),
            )
            while True:
                try:
                    batch = reader.read_next_batch()
                except StopIteration:
                    break
                for n in self.wanted:
                    cells = batch.column(self.raw[n]).to_numpy(zero_copy_only=False)
                    columns[n].append(cells if convert is None else convert(n, cells, n_rows))
                n_rows += batch.num_rows
                del batch
                pool.release_unused()  # arrow keeps freed blocks for reuse; the next block needs few
        except pa.ArrowInvalid as exc:
            if "conversion error" in str(exc) and convert is None:
                raise _ConversionError from None
            if "straddl" in str(exc):
                raise _RowTooLong(n_rows) from None
            raise self._parse_error(exc) from None
        except UnicodeDecodeError as exc:
            raise DataError(f"not {self.encoding} text: {exc.reason}", file=self.path) from None
        return {n: columns.pop(n).array() for n in list(columns)}

    def _parse_error(self, exc: Exception | None) -> DataError:
        """A :class:`DataError` at the first line that is too long or whose field count differs
        from the header's; memory stays bounded however long the line."""
        with open(self.path, encoding=self.encoding, errors="replace", newline=None) as fh:
            number = 0
            while True:
                line = fh.readline(MAX_LINE_CHARS + 1)
                if not line:
                    break
                number += 1
                if len(line) > MAX_LINE_CHARS:
                    return DataError(
                        f"the line is longer than {MAX_LINE_CHARS >> 20} Mi characters; expected one sample per line",
                        file=self.path, row=number,
                    )
                if number <= self.skip or not line.strip():
                    continue
                row = _fields(line.rstrip("\r\n"), self.sep)
                if len(row) != len(self.headers):
                    return DataError(
                        f"expected {len(self.headers)} fields as in the header, found {len(row)}", file=self.path,
                        row=number,
                    )
        reason = str(exc).splitlines()[0] if exc is not None else "a row longer than any block"
        return DataError(f"cannot parse as CSV: {reason}", file=self.path)


class _Column:
    """A column filled block by block: numbers into one buffer grown as needed (one allocation
    the size of the result, not many the size of a block, which the allocator would keep);
    text into a list of blocks."""

    def __init__(self, expected_rows: int):
        self.expected, self.n = expected_rows, 0
        self.buffer: np.ndarray | None = None
        self.text: list[np.ndarray] = []

    def append(self, cells: np.ndarray) -> None:
        if cells.dtype.kind not in "fiub" or self.text:
            self.text.append(cells)
            return
        if self.buffer is None:
            self.buffer = np.empty(max(self.expected, len(cells)), dtype=float)
        if self.n + len(cells) > len(self.buffer):
            grown = np.empty(max(int(len(self.buffer) * 1.5), self.n + len(cells)), dtype=float)
            grown[: self.n] = self.buffer[: self.n]
            self.buffer = grown
        self.buffer[self.n: self.n + len(cells)] = cells
        self.n += len(cells)

    def array(self) -> np.ndarray:
        if self.text:  # a text column (timestamps, labels): its blocks joined, numbers and all
            head = [] if self.buffer is None else [self.buffer[: self.n].astype(object)]
            return np.concatenate(head + self.text) if head or len(self.text) > 1 else self.text[0]
        if self.buffer is None:
            return np.zeros(0)
        self.buffer.resize(self.n, refcheck=False)  # in place: the memory past n is given back
        return self.buffer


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


def numbers_from_text(cells: np.ndarray, decimal: str, path: Path, column: str, row_of) -> np.ndarray:
    """Convert text cells to float64 with one decimal mark; :class:`DataError` at the first cell
    that is not a number, or that holds the other mark (``row_of(i)``: cell ``i``'s line)."""
    s = pd.Series(cells, dtype="string").str.strip()
    empty = s.isna() | (s == "") | s.isin(NULL_VALUES)
    other = "." if decimal == "," else ","
    ambiguous = np.flatnonzero(s.str.contains(other, regex=False).fillna(False).to_numpy() & ~empty.to_numpy())
    if decimal != ".":
        s = s.str.replace(decimal, ".", regex=False)
    values = pd.to_numeric(s.mask(empty), errors="coerce")
    bad = np.flatnonzero(values.isna().to_numpy() & ~empty.to_numpy())
    first = min(int(bad[0]) if bad.size else len(cells), int(ambiguous[0]) if ambiguous.size else len(cells))
    if first < len(cells):
        if ambiguous.size and first == int(ambiguous[0]):
            what = (f"ambiguous decimal mark: {cells[first]!r} holds '{other}', but this file writes decimals with "
                    f"'{decimal}'; one mark per file (pass --decimal '{other}' if '{other}' is the file's mark)")
        else:
            what = f"expected a number, found {cells[first]!r}"
        raise DataError(what, file=path, column=column, row=row_of(first))
    return values.to_numpy(dtype=float, na_value=np.nan)
