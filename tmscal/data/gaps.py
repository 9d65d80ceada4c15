"""Missing samples: short runs of NaN are filled, long ones are reported."""

from __future__ import annotations

import numpy as np


def fill_gaps(t, case, v, *, max_gap: int, hold: bool) -> tuple[np.ndarray, int, int, tuple | None]:
    """Fill runs of NaN no longer than ``max_gap`` samples within each case.

    Parameters
    ----------
    t, case, v : ndarray, shape (n_samples,)
        Time (s), case index (each case's samples contiguous) and values.
    max_gap : int
    hold : bool
        Fill with the previous value instead of interpolating linearly in time.

    Returns
    -------
    filled : ndarray, shape (n_samples,)
        ``v`` itself when it has no NaN, else a filled copy.
    n_gaps, n_samples : int
        How many runs and samples were filled.
    refused : (start, length) or None
        The first run longer than ``max_gap``, or one spanning its whole case (nothing to
        fill from); nothing is filled then.

    Notes
    -----
    A run at a case's start or end takes the nearest value of its case.
    """
    nan = np.isnan(v)
    if not nan.any():
        return v, 0, 0, None
    n = len(v)
    new_case = np.r_[True, case[1:] != case[:-1]]
    ends_case = np.r_[new_case[1:], True]
    starts = np.flatnonzero(nan & (new_case | ~np.r_[False, nan[:-1]]))
    stops = np.flatnonzero(nan & (ends_case | ~np.r_[nan[1:], False])) + 1
    lengths = stops - starts
    case_start = np.flatnonzero(new_case)
    case_stop = np.r_[case_start[1:], n]
    which = np.searchsorted(case_start, starts, side="right") - 1
    first, stop = case_start[which], case_stop[which]
    bad = np.flatnonzero((lengths > max_gap) | ((starts == first) & (stops == stop)))
    if bad.size:
        return v, 0, 0, (int(starts[bad[0]]), int(lengths[bad[0]]))
    v = v.copy()
    for a, b, lo, hi in zip(starts, stops, first, stop):  # one iteration per gap, not per sample
        left, right = (a - 1 if a > lo else None), (b if b < hi else None)
        if left is None:
            v[a:b] = v[right]
        elif right is None or hold:
            v[a:b] = v[left]
        else:
            v[a:b] = np.interp(t[a:b], [t[left], t[right]], [v[left], v[right]])
    return v, len(starts), int(lengths.sum()), None
