"""Readers of log files: each returns the raw columns, the units it found and where rows are.

One reader per format (:mod:`.csv`, :mod:`.parquet`, :mod:`.mat`, :mod:`.mdf4`, :mod:`.dat`);
:func:`read_source` picks one by the file's suffix. A reader does no mapping, no unit
conversion and no validation beyond "is this a readable file of numbers": that is
:mod:`tmscal.data.ingest`'s job. Every failure is a :class:`~tmscal.errors.DataError` naming
the file (and the column and row where there is one).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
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


TEXT_SAMPLE_BYTES = 1 << 16


def text_head(path: Path) -> tuple[str, str, bool]:
    """The decoded start of a text file, its encoding, and whether that is the whole file.

    Raises
    ------
    DataError
        The file is empty or holds binary data.
    """
    with open(path, "rb") as fh:
        head = fh.read(TEXT_SAMPLE_BYTES)
        whole = not fh.read(1)
    if not head.strip():
        raise DataError("the file is empty", file=path)
    nul = head.find(b"\0")
    controls = sum(head.count(bytes([c])) for c in range(32) if c not in (9, 10, 13))
    if nul >= 0 or controls > len(head) // 100:
        at = nul if nul >= 0 else next(i for i, b in enumerate(head) if b < 32 and b not in (9, 10, 13))
        raise DataError(f"not a text file: binary data at byte {at}; expected text with one sample per line", file=path)
    for encoding in ("utf-8-sig", "cp1252"):
        try:
            # a multi-byte character may be cut at the sample's end; drop a partial last line
            text = head.decode(encoding) if whole else head[: head.rfind(b"\n") + 1].decode(encoding)
            return text, encoding, whole
        except UnicodeDecodeError:
            continue
    raise DataError("not a text file: the bytes are neither UTF-8 nor Windows-1252 text", file=path)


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
        raise DataError("no such file", file=path)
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
