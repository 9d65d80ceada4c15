"""The dataset: one table of samples plus the channels' names, units and roles.

A dataset's table has one row per sample: ``case`` (int, 0-based), ``t`` (s from the case's
start) and one float column per channel, in canonical units. Per-case attributes (label,
configuration, climate, ...) and provenance live beside it, in ``dataset.json``.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass, field
from typing import Iterator

import numpy as np
import pandas as pd

from tmscal.data import units as U
from tmscal.errors import ConfigError, DataError

ROLES = ("state", "input", "disturbance", "output")
INTERPOLATION = ("linear", "hold")


@dataclass
class Channel:
    """One channel of a dataset.

    Attributes
    ----------
    name : str
        Canonical name, the table's column.
    unit : str
        Canonical unit of its quantity (:data:`tmscal.data.units.CANONICAL`).
    role : str
        One of :data:`ROLES`.
    quantity : str
    source : str
        The column or variable it was read from.
    source_unit : str
        The unit it was recorded in.
    difference : bool
        A temperature difference (converted without the 273.15 offset).
    interpolation : str
        ``"linear"`` for continuous signals, ``"hold"`` for commands and setpoints.
    """

    name: str
    unit: str
    role: str = "output"
    quantity: str = ""
    source: str = ""
    source_unit: str = ""
    difference: bool = False
    interpolation: str = "linear"

    def __post_init__(self):
        if self.role not in ROLES:
            raise ConfigError(f"channel {self.name!r}: role {self.role!r} is not one of {', '.join(ROLES)}")
        if self.interpolation not in INTERPOLATION:
            raise ConfigError(
                f"channel {self.name!r}: interpolation {self.interpolation!r} is not one of {', '.join(INTERPOLATION)}"
            )
        if not self.quantity:
            self.quantity = U.quantity_of(self.unit)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Dataset:
    """A table of samples with its channels, cases and provenance.

    Attributes
    ----------
    name : str
    table : pandas.DataFrame, shape (n_samples, 2 + n_channels)
        Columns ``case``, ``t``, then one per channel, sorted by case then time.
    channels : list of Channel
    dt : float or None
        The uniform sampling step in s, or None when the cases are not uniformly sampled.
    cases : list of dict
        Per case (index = case number): ``label`` and attributes.
    provenance : dict
    """

    name: str
    table: pd.DataFrame
    channels: list[Channel]
    dt: float | None = None
    cases: list[dict] = field(default_factory=list)
    provenance: dict = field(default_factory=dict)

    # -- channels -----------------------------------------------------------
    @property
    def channel_names(self) -> list[str]:
        return [c.name for c in self.channels]

    def channel(self, name: str) -> Channel:
        for c in self.channels:
            if c.name == name:
                return c
        raise ConfigError(
            f"dataset {self.name!r} has no channel {name!r}; it has {', '.join(self.channel_names)}"
        )

    def names_by_role(self, role: str) -> list[str]:
        return [c.name for c in self.channels if c.role == role]

    # -- cases ----------------------------------------------------------------
    @property
    def n_cases(self) -> int:
        return len(self.cases)

    def case_ids(self) -> list[int]:
        return list(range(len(self.cases)))

    def case_slices(self) -> list[slice]:
        """Row slices of each case in :attr:`table` (the table is sorted by case)."""
        case = self.table["case"].to_numpy()
        bounds = np.flatnonzero(np.diff(case)) + 1
        starts = np.r_[0, bounds]
        stops = np.r_[bounds, len(case)]
        return [slice(int(a), int(b)) for a, b in zip(starts, stops)]

    def iter_cases(self, columns: list[str] | None = None) -> Iterator[tuple[int, pd.DataFrame]]:
        """Yield ``(case, frame)`` per case, each frame holding ``t`` and ``columns``."""
        cols = ["t"] + list(columns if columns is not None else self.channel_names)
        sub = self.table[cols]
        case = self.table["case"].to_numpy()
        for sl in self.case_slices():
            yield int(case[sl.start]), sub.iloc[sl]

    def case_array(self, case: int, columns: list[str]) -> np.ndarray:
        """Values of ``columns`` in ``case``, shape (n_samples, len(columns))."""
        sl = self.case_slices()[case]
        return self.table[columns].to_numpy(dtype=float)[sl]

    # -- identity -------------------------------------------------------------
    def content_sha256(self) -> str:
        """A hash of the table's content (column names, dtypes and values), not of any file."""
        return table_sha256(self.table)


def table_sha256(table: pd.DataFrame) -> str:
    """sha256 over each column's name, dtype and little-endian values, in column order."""
    h = hashlib.sha256()
    for name in table.columns:
        col = table[name].to_numpy()
        if col.dtype.kind == "f":
            col = np.ascontiguousarray(col, dtype="<f8")
        elif col.dtype.kind in "iub":
            col = np.ascontiguousarray(col, dtype="<i8")
        else:
            raise DataError(f"column {name!r} has dtype {col.dtype}; a dataset holds numbers only")
        h.update(str(name).encode())
        h.update(b"\0")
        h.update(col.dtype.str.encode())
        h.update(col.tobytes())
    return h.hexdigest()
