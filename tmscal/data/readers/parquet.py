"""Parquet logs (pyarrow): one column per channel; units may be given in brackets in the names."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from tmscal.data.readers import RawSource, names_and_units
from tmscal.errors import DataError


def read(path: Path, *, columns=None, text_columns=()) -> RawSource:
    """Read a parquet log.

    Parameters
    ----------
    path : Path
    columns : list of str or None
        Names (units stripped) to read; None reads all; names the file lacks are skipped.
    text_columns : collection of str
        Columns that may hold timestamps or text (returned as datetime64 or object).

    Returns
    -------
    RawSource
        Numeric columns as float64, timestamp columns as datetime64[ns], text as object.
    """
    try:
        pf = pq.ParquetFile(path)
        schema, num_rows = pf.schema_arrow, pf.metadata.num_rows
    except Exception as exc:  # ArrowException, OSError, UnicodeDecodeError (a damaged footer): all mean "not parquet"
        raise DataError(f"not a parquet file ({type(exc).__name__}: {exc})", file=path) from None
    names, units, raw = names_and_units(schema.names, path)
    if num_rows == 0:
        raise DataError("the file has columns but no rows", file=path)
    if not any(pa.types.is_floating(f.type) or pa.types.is_integer(f.type) for f in schema):
        raise DataError("no numeric data: no column holds numbers", file=path)
    wanted = names if columns is None else [n for n in dict.fromkeys(columns) if n in raw]
    try:
        table = pf.read(columns=[raw[n] for n in wanted])
    except Exception as exc:  # a damaged data page: ArrowException, OSError, UnicodeDecodeError
        raise DataError(f"cannot read the parquet data ({type(exc).__name__}: {exc})", file=path) from None
    out = {}
    for n in wanted:
        col = table.column(raw[n])
        t = col.type
        try:
            if pa.types.is_floating(t) or pa.types.is_integer(t) or pa.types.is_boolean(t):
                out[n] = col.cast(pa.float64()).to_numpy()
            elif pa.types.is_timestamp(t) and n in text_columns:
                out[n] = col.cast(pa.timestamp("ns", tz=t.tz)).to_numpy().astype("datetime64[ns]")
            elif n in text_columns and (pa.types.is_string(t) or pa.types.is_large_string(t) or pa.types.is_dictionary(t)):
                out[n] = col.cast(pa.string()).to_numpy()
            else:
                raise DataError(f"expected numbers, found a column of type {t}", file=path, column=n)
        except pa.ArrowException as exc:  # timestamps beyond what nanoseconds hold, ...
            raise DataError(f"cannot convert the column ({exc})", file=path, column=n) from None
    return RawSource(path=path, format="parquet", names=names, columns=out, units=units, first_row=1)
