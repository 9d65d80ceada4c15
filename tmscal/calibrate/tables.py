"""Lookup tables of actuator settings, the alternative the SVM is compared with (Table III).

The space of operating conditions is cut into ``n`` equal cells per dimension; each cell stores
the optimal setting at its centre (two values: slow and fast input), and a condition takes the
setting of the cell it falls in (nearest cell outside the range). Stored values: two per cell
plus the interior breakpoints, ``2 n^d + d (n - 1)`` (the paper's 170, 2612 and 20036 for
``n = 3, 6, 10`` and ``d = 4``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.calibrate.fitness import CLASS_BETWEEN, CLASS_OFF, CLASS_ON


@dataclass
class LookupTable:
    """Cells over ``ranges`` with a stored setting each.

    Attributes
    ----------
    ranges : ndarray, shape (d, 2)
    n : int
        Cells per dimension.
    slow, fast : ndarray, shape (n**d,)
        Stored setting per cell (C order over the dimensions); ``fast`` may be NaN for a cell
        whose centre has no feasible setting.
    slow_limits : (float, float)
        The slow input's range, which decides the class of a stored setting.
    """

    ranges: np.ndarray
    n: int
    slow: np.ndarray
    fast: np.ndarray
    slow_limits: tuple[float, float]

    @staticmethod
    def centres(ranges, n: int) -> np.ndarray:
        """Cell centres, shape (n**d, d), in the C order the cells are stored in."""
        ranges = np.asarray(ranges, dtype=float)
        axes = [lo + (np.arange(n) + 0.5) * (hi - lo) / n for lo, hi in ranges]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(ranges))

    def breakpoints(self) -> list[np.ndarray]:
        """Interior cell boundaries per dimension, ``n - 1`` each."""
        return [lo + np.arange(1, self.n) * (hi - lo) / self.n for lo, hi in self.ranges]

    def cell(self, X) -> np.ndarray:
        """Cell index of each condition, shape (n_samples,)."""
        X = np.atleast_2d(np.asarray(X, dtype=float))
        idx = [np.searchsorted(b, X[:, j], side="right") for j, b in enumerate(self.breakpoints())]
        return np.ravel_multi_index(idx, (self.n,) * len(self.ranges))

    def lookup(self, X) -> tuple[np.ndarray, np.ndarray]:
        """``(slow, fast)`` settings of each condition's cell."""
        c = self.cell(X)
        return self.slow[c], self.fast[c]

    def classes(self, X) -> np.ndarray:
        """Class (S0/S1/S2 as 0/1/2) of the looked-up slow setting."""
        slow, _ = self.lookup(X)
        lo, hi = self.slow_limits
        tol = 1e-9 * max(abs(hi - lo), 1.0)
        return np.where(slow <= lo + tol, CLASS_OFF, np.where(slow >= hi - tol, CLASS_ON, CLASS_BETWEEN))

    def stored_values(self) -> int:
        d = len(self.ranges)
        return 2 * self.n**d + d * (self.n - 1)
