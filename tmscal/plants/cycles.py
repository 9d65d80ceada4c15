"""Drive cycles shipped with tmscal, sampled at 1 s.

A cycle is a CSV file in ``tmscal/plants/data/``: a time column ``t_s`` (s, a uniform 1 s
step), the vehicle speed ``v_kmh`` (km/h), and any further columns the cycle carries, named
with their unit as suffix (``grade_pct`` in %, ``f_terrain`` dimensionless); columns that are
not numbers (such as ``state``, the driving state of each sample) are kept as labels.
:func:`load_cycle` gives the time and speed of any cycle (what speed-only users need);
:func:`load_cycle_table` gives every column.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from tmscal.errors import DataError

DATA = Path(__file__).with_name("data")
CYCLES = {"wltc_class3b": "wltc_class3b.csv", "hetv_tracked": "hetv_tracked.csv"}
REQUIRED = ("t_s", "v_kmh")


@dataclass(frozen=True)
class CycleTable:
    """Every column of a drive cycle.

    Attributes
    ----------
    name : str
    t : ndarray, shape (n_t,)
        Time from the cycle's start, s (read-only).
    columns : dict of str to ndarray, shape (n_t,) each
        The numeric columns other than ``t_s``, among them ``v_kmh`` (read-only).
    labels : dict of str to ndarray of str, shape (n_t,) each
        The text columns (read-only).
    """

    name: str
    t: np.ndarray
    columns: dict
    labels: dict

    def __getitem__(self, key: str) -> np.ndarray:
        if key in self.columns:
            return self.columns[key]
        if key in self.labels:
            return self.labels[key]
        raise DataError(f"drive cycle {self.name!r} has no column {key!r}; it has {', '.join([*self.columns, *self.labels])}")

    def column(self, key: str, default: float | None = None) -> np.ndarray:
        """A numeric column, or a constant ``default`` when the cycle lacks it (None: an error)."""
        if key in self.columns or default is None:
            return np.asarray(self[key], dtype=float)
        return np.full(self.t.shape, float(default))


@lru_cache(maxsize=None)
def load_cycle_table(name: str) -> CycleTable:
    """A shipped drive cycle with every column it carries.

    Raises
    ------
    DataError
        Unknown cycle, a missing ``t_s`` or ``v_kmh`` column, a time step other than 1 s, or a
        non-numeric cell in a numeric column.
    """
    try:
        path = DATA / CYCLES[name]
    except KeyError:
        raise DataError(f"unknown drive cycle {name!r}; shipped cycles: {', '.join(CYCLES)}") from None
    table = pd.read_csv(path)
    for col in REQUIRED:
        if col not in table.columns:
            raise DataError(f"expected columns {', '.join(REQUIRED)}, found {', '.join(table.columns)}", file=path, column=col)
    columns, labels = {}, {}
    for col in table.columns:
        values = table[col]
        arr = pd.to_numeric(values, errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(arr))
        if col not in REQUIRED and bad.size == arr.size:
            labels[col] = values.astype(str).to_numpy()  # a text column (no cell is a number)
            continue
        if bad.size:
            raise DataError(f"expected a number, found {values.iloc[bad[0]]!r}", file=path, column=col, row=int(bad[0]) + 2)
        columns[col] = arr
    t = columns.pop("t_s")
    if not np.allclose(np.diff(t), 1.0):
        row = int(np.flatnonzero(~np.isclose(np.diff(t), 1.0))[0]) + 3  # 1-based, header counted
        raise DataError("expected a uniform 1 s time step", file=path, column="t_s", row=row)
    for a in (t, *columns.values(), *labels.values()):
        a.setflags(write=False)
    return CycleTable(name, t, columns, labels)


def load_cycle(name: str = "wltc_class3b") -> tuple[np.ndarray, np.ndarray]:
    """A shipped drive cycle's time and speed.

    Returns
    -------
    t : ndarray, shape (n_t,)
        Time from the cycle's start, s (read-only).
    v : ndarray, shape (n_t,)
        Vehicle speed, km/h (read-only).
    """
    table = load_cycle_table(name)
    return table.t, table.columns["v_kmh"]
