"""Whitespace-separated ``.dat`` logs without a header (DaISy style).

The file names neither its columns nor its sampling step: both come from the channel map
(``[source] columns = [...]`` and ``dt``).
"""

from __future__ import annotations

import re
from pathlib import Path

import pandas as pd

from tmscal.data.readers import RawSource, text_head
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
        Every requested column as float64; row ``i`` is line ``i + 1``.
    """
    if not names:
        raise ConfigError(
            f"{path}: a .dat file has no header; list its columns in the channel map, "
            f'[source] columns = ["t", "u", "y"]'
        )
    _, encoding, _ = text_head(path)
    try:
        df = pd.read_csv(path, sep=r"\s+", header=None, dtype=str, encoding=encoding, skip_blank_lines=True)
    except pd.errors.EmptyDataError:
        raise DataError("the file is empty", file=path) from None
    except pd.errors.ParserError as exc:
        m = _LINE.search(str(exc))
        if m:
            raise DataError(f"expected {len(names)} fields, found {m.group(2)}", file=path, row=int(m.group(1))) from None
        raise DataError(f"cannot parse as whitespace-separated numbers ({exc})", file=path) from None
    if df.shape[1] != len(names):
        raise DataError(
            f"the file has {df.shape[1]} columns but the channel map names {len(names)} ({', '.join(names)})", file=path
        )
    wanted = list(names) if columns is None else [n for n in dict.fromkeys(columns) if n in names]
    out = {n: numbers_from_text(df[names.index(n)].to_numpy(), ".", path, n, 1) for n in wanted}
    return RawSource(path=path, format="dat", names=list(names), columns=out, first_row=1)
