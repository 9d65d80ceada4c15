"""Whitespace-separated ``.dat`` logs without a header (DaISy style).

The file names neither its columns nor its sampling step: both come from the channel map
(``[source] columns = [...]`` and ``dt``). Every line must hold one field per column: a short
line is an error with its line number (whitespace cannot mark an empty cell).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from tmscal.data.readers import RawSource, detect_encoding, line_numbers
from tmscal.data.readers.csv import numbers_from_text
from tmscal.errors import ConfigError, DataError

_LINE = re.compile(r"in line (\d+), saw (\d+)")


def read(path: Path, *, names=None, columns=None) -> RawSource:
    """Read a headerless whitespace-separated log.

    Parameters
    ----------
    path : Path
    names : list of str
        The name of each column, in file order.
    columns : list of str or None
        Names to return; None returns all.

    Returns
    -------
    RawSource
        Every requested column as float64; rows are the file's non-blank lines.
    """
    if not names:
        raise ConfigError(
            f"{path}: a .dat file has no header; list its columns in the channel map, "
            f'[source] columns = ["t", "u", "y"]'
        )
    encoding = detect_encoding(path)
    try:
        df = pd.read_csv(path, sep=r"\s+", header=None, dtype=str, encoding=encoding, skip_blank_lines=True,
                         keep_default_na=False, na_values=[])
    except pd.errors.EmptyDataError:
        raise DataError("the file is empty", file=path) from None
    except pd.errors.ParserError as exc:
        m = _LINE.search(str(exc))
        if m:
            raise DataError(f"expected {len(names)} fields, found {m.group(2)}", file=path, row=int(m.group(1))) from None
        raise DataError(f"cannot parse as whitespace-separated numbers ({exc})", file=path) from None
    except UnicodeDecodeError as exc:
        raise DataError(f"not {encoding} text: {exc.reason}", file=path) from None
    line_of = line_numbers(path, encoding, 0)
    if df.shape[1] != len(names):
        raise DataError(
            f"the file has {df.shape[1]} columns but the channel map names {len(names)} ({', '.join(names)})", file=path
        )
    empty = (df.isna() | (df == "")).to_numpy()  # whitespace cannot make an empty cell: a short row does
    short = np.flatnonzero(empty.any(axis=1))
    if short.size:
        i = int(short[0])
        found = int((~empty[i]).sum())
        raise DataError(f"expected {len(names)} fields, found {found}", file=path, row=line_of(i))
    wanted = list(names) if columns is None else [n for n in dict.fromkeys(columns) if n in names]
    out = {n: numbers_from_text(df[names.index(n)].to_numpy(), ".", path, n, line_of) for n in wanted}
    return RawSource(path=path, format="dat", names=list(names), columns=out, first_row=1, line_of=line_of)
