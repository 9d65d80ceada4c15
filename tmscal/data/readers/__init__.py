"""Readers of log files: each returns the raw columns, the units it found and where rows are.

One reader per format (:mod:`.csv`, :mod:`.parquet`, :mod:`.mat`, :mod:`.mdf4`, :mod:`.dat`);
:func:`read_source` picks one by the file's suffix. A reader does no mapping, no unit
conversion and no validation beyond "is this a readable file of numbers": that is
:mod:`tmscal.data.ingest`'s job. Every failure is a :class:`~tmscal.errors.DataError` naming
the file (and the column and row where there is one).
"""

from __future__ import annotations

import codecs
import re
from dataclasses import dataclass, field
from typing import Callable
from pathlib import Path

import numpy as np

from tmscal.errors import ConfigError, DataError

_BRACKETS = re.compile(r"^\s*(?P<name>.*?)\s*\[(?P<unit>[^\[\]]*)\]\s*$")


@dataclass
class RawSource:
    """What a reader found in one file.

    Attributes
    ----------
    path : Path
    format : str
        ``csv``, ``parquet``, ``mat``, ``mdf4`` or ``dat``.
    names : list of str
        Every column (or channel) the file has, units stripped from the names.
    columns : dict of str to ndarray, each shape (n_rows,)
        The requested columns on one shared row index: float64 (NaN where a cell is empty),
        or, for columns read as text (time, case), float64, datetime64 or object (str).
    signals : dict of str to (ndarray, ndarray), each shape (n_samples,)
        Multi-rate sources (MDF4): per channel its own timestamps in s and its values.
    groups : dict of str to int
        For :attr:`signals`: the channel group each channel came from.
    units : dict of str to str
        The unit the file states for a column, where it states one.
    first_row : int
        The 1-based line (or sample) number of row 0 of :attr:`columns`, for messages.
    options : dict
        What the reader detected (separator, decimal mark, unit row, ...), for provenance.
    line_of : callable or None
        ``i -> the file's line number of row i`` where rows are not lines one to one (blank lines
        skipped); None when row ``i`` is line ``first_row + i``. Use :meth:`row`.
    """

    path: Path
    format: str
    names: list[str]
    columns: dict[str, np.ndarray] = field(default_factory=dict)
    signals: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    groups: dict[str, int] = field(default_factory=dict)
    units: dict[str, str] = field(default_factory=dict)
    first_row: int = 1
    options: dict = field(default_factory=dict)
    line_of: Callable[[int], int] | None = None

    def row(self, i: int) -> int:
        """The 1-based line (or sample) number of row ``i`` of :attr:`columns`, for messages."""
        return self.line_of(int(i)) if self.line_of is not None else self.first_row + int(i)

    @property
    def n_rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0


def split_unit(header: str) -> tuple[str, str | None]:
    """Split ``"T_out [degC]"`` into ``("T_out", "degC")``; a name without brackets has no unit."""
    m = _BRACKETS.match(header)
    if m and m.group("name"):
        return m.group("name"), m.group("unit").strip() or None
    return header.strip(), None


def names_and_units(headers: list[str], path: Path) -> tuple[list[str], dict[str, str], dict[str, str]]:
    """Names, bracket units and ``name -> header`` for a file's column headers.

    Raises
    ------
    DataError
        Two headers give the same name.
    """
    names, units, raw = [], {}, {}
    for h in headers:
        name, unit = split_unit(str(h))
        if name in raw:
            raise DataError(f"two columns are named {name!r} ({raw[name]!r} and {h!r})", file=path, column=name)
        names.append(name)
        raw[name] = str(h)
        if unit:
            units[name] = unit
    return names, units, raw


HEAD_BYTES = 1 << 20
"""Bytes read to tell text from binary and to choose the encoding."""
MAX_LINE_CHARS = 16 << 20
"""The longest line (one sample) a text reader accepts; a longer one is refused with its row."""

_BOMS = (  # longest first: UTF-32 LE starts like UTF-16 LE
    (b"\xff\xfe\x00\x00", "utf-32"), (b"\x00\x00\xfe\xff", "utf-32"),
    (b"\xef\xbb\xbf", "utf-8-sig"), (b"\xff\xfe", "utf-16"), (b"\xfe\xff", "utf-16"),
)


@dataclass
class TextHead:
    """The start of a text file, read line by line.

    Attributes
    ----------
    lines : list of str
        The first non-blank lines (without line ends), at most as many as asked for.
    encoding : str
        ``utf-8-sig``, ``utf-16``, ``utf-32`` or ``cp1252``.
    n_blank : int
        Blank lines before the first of :attr:`lines`.
    whole : bool
        Whether :attr:`lines` are all the file's non-blank lines.
    longest : int
        The longest of :attr:`lines`, in characters.
    """

    lines: list[str]
    encoding: str
    n_blank: int
    whole: bool
    longest: int


def detect_encoding(path: Path) -> str:
    """The encoding of a text file: a byte-order mark's, else UTF-8, else Windows-1252.

    Raises
    ------
    DataError
        The file is empty, holds binary data, or is UTF-16/32 without a byte-order mark.
    """
    with open(path, "rb") as fh:
        head = fh.read(HEAD_BYTES)
    if not head.strip():
        raise DataError("the file is empty", file=path)
    for bom, encoding in _BOMS:
        if head.startswith(bom):
            return encoding
    nul = head.find(b"\0")
    if nul >= 0:
        # UTF-16 text of Latin characters has a NUL in every other byte (odd ones LE, even ones BE)
        shares = sorted(half.count(0) / max(len(half), 1) for half in (head[0::2], head[1::2]))
        if shares[0] < 0.05 and shares[1] > 0.3:
            raise DataError(
                "looks like UTF-16 text without a byte-order mark; save it as UTF-8 (or UTF-16 with a BOM)", file=path
            )
        raise DataError(f"not a text file: binary data at byte {nul}; expected text with one sample per line", file=path)
    controls = sum(head.count(bytes([c])) for c in range(32) if c not in (9, 10, 12, 13))
    if controls > len(head) // 100:
        at = next(i for i, b in enumerate(head) if b < 32 and b not in (9, 10, 12, 13))
        raise DataError(f"not a text file: binary data at byte {at}; expected text with one sample per line", file=path)
    # a multi-byte character may be cut at the sample's end: decode incrementally, not finally
    for encoding in ("utf-8-sig", "cp1252"):
        try:
            codecs.getincrementaldecoder(encoding)().decode(head, final=len(head) < HEAD_BYTES)
            return encoding
        except UnicodeDecodeError:
            continue
    raise DataError("not a text file: the bytes are neither UTF-8 nor Windows-1252 text", file=path)


def text_head(path: Path, n_lines: int) -> TextHead:
    """The first ``n_lines`` non-blank lines of a text file, read line by line (a wide file's
    header may be longer than any fixed number of bytes).

    Raises
    ------
    DataError
        Empty, binary, an undecodable byte, or a line longer than :data:`MAX_LINE_CHARS`.
    """
    encoding = detect_encoding(path)
    lines, n_blank, longest, whole = [], 0, 0, True
    try:
        with open(path, encoding=encoding, newline=None) as fh:
            number = 0
            while True:
                line = fh.readline(MAX_LINE_CHARS + 1)
                if not line:
                    break
                number += 1
                if len(line) > MAX_LINE_CHARS:
                    raise DataError(
                        f"line {number} is longer than {MAX_LINE_CHARS >> 20} Mi characters; expected one sample per line",
                        file=path, row=number,
                    )
                if not line.strip():
                    if not lines:
                        n_blank += 1
                    continue
                if len(lines) == n_lines:
                    whole = False
                    break
                text = line.rstrip("\r\n")
                lines.append(text)
                longest = max(longest, len(text))
    except UnicodeDecodeError as exc:
        raise DataError(f"not {encoding} text: {exc.reason} at a byte after the first {HEAD_BYTES >> 20} MiB", file=path) from None
    if not lines:
        raise DataError("the file is empty", file=path)
    return TextHead(lines, encoding, n_blank, whole, longest)


def line_numbers(path: Path, encoding: str, skip: int) -> Callable[[int], int]:
    """A function ``i -> the line number of data row i``, where data rows are the non-blank lines
    after the first ``skip`` lines. It reads the file only when called (in error paths)."""

    def line_of(i: int) -> int:
        seen = -1
        with open(path, encoding=encoding, errors="replace", newline=None) as fh:
            for number, line in enumerate(iter(lambda: fh.readline(MAX_LINE_CHARS + 1), ""), start=1):
                if number > skip and line.strip():
                    seen += 1
                    if seen == i:
                        return number
        return skip + i + 1

    return line_of


def read_source(path, *, columns=None, text_columns=(), sep=None, decimal=None, dat_columns=None) -> RawSource:
    """Read ``path`` with the reader its suffix names.

    Parameters
    ----------
    path : path-like
    columns : list of str or None
        Only these columns (names without units); None reads all. Names the file lacks are
        skipped here; the caller reports them.
    text_columns : collection of str
        Columns that may hold text (ISO 8601 timestamps, case labels); every other column
        must be numeric.
    sep, decimal : str or None
        CSV separator and decimal mark; None detects them.
    dat_columns : list of str or None
        The column names of a headerless ``.dat`` file, in order.

    Returns
    -------
    RawSource
    """
    from tmscal.data.readers import csv, dat, mat, mdf4, parquet

    path = Path(path)
    if not path.is_file():
        raise DataError("is a directory, not a log file" if path.is_dir() else
                        "not a regular file (a device or a pipe?)" if path.exists() else "no such file", file=path)
    suffix = path.suffix.lower()
    if suffix in (".csv", ".txt", ".tsv"):
        return csv.read(path, columns=columns, text_columns=text_columns, sep=sep, decimal=decimal)
    if suffix in (".parquet", ".pq"):
        return parquet.read(path, columns=columns, text_columns=text_columns)
    if suffix == ".mat":
        return mat.read(path, columns=columns)
    if suffix in (".mf4", ".mdf"):
        return mdf4.read(path, columns=columns)
    if suffix == ".dat":
        return dat.read(path, names=dat_columns, columns=columns)
    raise ConfigError(
        f"{path}: unknown file type {path.suffix!r}; tmscal reads .csv/.txt/.tsv, .parquet, .mat, .mf4/.mdf and .dat"
    )
