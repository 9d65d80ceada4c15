"""Drive cycles shipped with tmscal: vehicle speed traces sampled at 1 s."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from tmscal.errors import DataError

DATA = Path(__file__).with_name("data")
CYCLES = {"wltc_class3b": "wltc_class3b.csv"}


@lru_cache(maxsize=None)
def _read(name: str) -> tuple[np.ndarray, np.ndarray]:
    try:
        path = DATA / CYCLES[name]
    except KeyError:
        raise DataError(f"unknown drive cycle {name!r}; shipped cycles: {', '.join(CYCLES)}") from None
    table = pd.read_csv(path)
    for col in ("t_s", "v_kmh"):
        if col not in table.columns:
            raise DataError(f"expected columns t_s, v_kmh, found {', '.join(table.columns)}", file=path, column=col)
    t, v = table["t_s"].to_numpy(float), table["v_kmh"].to_numpy(float)
    if not np.allclose(np.diff(t), 1.0):
        row = int(np.flatnonzero(~np.isclose(np.diff(t), 1.0))[0]) + 3  # 1-based, header counted
        raise DataError("expected a uniform 1 s time step", file=path, column="t_s", row=row)
    t.setflags(write=False)
    v.setflags(write=False)
    return t, v


def load_cycle(name: str = "wltc_class3b") -> tuple[np.ndarray, np.ndarray]:
    """A shipped drive cycle.

    Returns
    -------
    t : ndarray, shape (n_t,)
        Time from the cycle's start, s (read-only).
    v : ndarray, shape (n_t,)
        Vehicle speed, km/h (read-only).
    """
    return _read(name)
