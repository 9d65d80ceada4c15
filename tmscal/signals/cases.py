"""Per-case application of signal operations: nothing is ever computed across a case boundary.

A dataset's table is sorted by case, so its cases are contiguous row slices
(:meth:`tmscal.data.dataset.Dataset.case_slices`). Filters and derivatives take those slices
and work on each case alone; the last sample of one case and the first of the next are
unrelated recordings.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np


def check_case_slices(case_slices: Sequence[slice], n_samples: int) -> list[slice]:
    """Check that ``case_slices`` tile ``range(n_samples)`` in order, and return them.

    Parameters
    ----------
    case_slices : sequence of slice
        One slice of rows per case, with explicit ``start`` and ``stop`` and step 1.
    n_samples : int

    Returns
    -------
    list of slice

    Raises
    ------
    ValueError
        A slice with a step, a gap or overlap between consecutive cases, an empty case, or
        slices that do not end at ``n_samples``.
    """
    slices = list(case_slices)
    if not slices:
        raise ValueError("no cases: case_slices is empty")
    expected = 0
    for k, sl in enumerate(slices):
        if not isinstance(sl, slice) or sl.step not in (None, 1):
            raise ValueError(f"case {k}: expected a slice of consecutive rows, got {sl!r}")
        if sl.start != expected:
            raise ValueError(
                f"case {k}: starts at row {sl.start}, expected {expected} "
                "(cases must tile the rows in order, with no gap or overlap)"
            )
        if sl.stop is None or sl.stop <= sl.start:
            raise ValueError(f"case {k}: empty or open slice {sl!r}")
        expected = sl.stop
    if expected != n_samples:
        raise ValueError(f"the cases end at row {expected}, but there are {n_samples} rows")
    return slices


def apply_per_case(
    func: Callable[..., np.ndarray], case_slices: Sequence[slice], *arrays: np.ndarray
) -> np.ndarray:
    """Apply ``func`` to each case's rows of ``arrays`` and stack the results in row order.

    Parameters
    ----------
    func : callable
        ``func(*case_arrays) -> ndarray`` with as many rows as the case.
    case_slices : sequence of slice
        See :func:`check_case_slices`.
    *arrays : ndarray, shape (n_samples, ...)
        Sliced by rows; the first one sets ``n_samples``.

    Returns
    -------
    ndarray, shape (n_samples, ...)
    """
    n = len(arrays[0])
    for a in arrays[1:]:
        if len(a) != n:
            raise ValueError(f"arrays of {n} and {len(a)} rows: one row per sample expected in each")
    slices = check_case_slices(case_slices, n)
    return np.concatenate([np.asarray(func(*(a[sl] for a in arrays))) for sl in slices], axis=0)
