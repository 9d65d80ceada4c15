"""Moving-average filters: the thesis's forward window, eq. (3.2), and a centred one.

Eq. (3.2) of the thesis (seed 002, §3.1.1) is a *forward* window,

    y[i] = (1/M) * sum_{j=0}^{M-1} x[i + j],

so sample ``i`` averages itself and the ``M - 1`` samples after it. It reduces noise, but it
moves the signal ``(M - 1)/2`` samples earlier in time: a step in ``x`` at sample ``k`` starts
in ``y`` at ``k - M + 1``. For system identification that lead shifts every state ahead of the
inputs that drive it, so tmscal also offers the centred window, which has no lag:

    y[i] = (1/M) * sum_{j=-h}^{h} x[i + j],   M = 2h + 1.

Edges (documented, and tested against hand-computed values):

- forward: near the end of a case the window would run past the last sample; it is
  truncated there, ``y[i]`` is the mean of ``x[i:]`` (so the last sample is unchanged);
- centred: the window shrinks symmetrically, ``h_i = min(h, i, n - 1 - i)``, so the filter
  stays zero-lag up to the edges and the first and last samples are unchanged (a free run
  starts from the measured initial state).

Both filters work on one case; :func:`moving_average_cases` applies them per case, never
across a case boundary.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from tmscal.signals.cases import apply_per_case

KINDS = ("forward", "centred")


def moving_average(x: np.ndarray, window: int, kind: str = "forward") -> np.ndarray:
    """Moving average of one case, eq. (3.2) (``kind="forward"``) or centred.

    Parameters
    ----------
    x : array_like, shape (n_samples,) or (n_samples, n_channels)
        One case, rows in time order; finite values.
    window : int
        ``M``, the number of samples averaged (>= 1). Odd for ``kind="centred"``.
    kind : {"forward", "centred"}

    Returns
    -------
    y : ndarray, same shape as ``x``

    Raises
    ------
    ValueError
        A bad ``window`` or ``kind``, or a non-finite sample (named by row and column).
    """
    if kind not in KINDS:
        raise ValueError(f"moving average kind {kind!r} is not one of {', '.join(KINDS)}")
    if not isinstance(window, (int, np.integer)) or window < 1:
        raise ValueError(f"moving average window must be an integer >= 1, got {window!r}")
    if kind == "centred" and window % 2 == 0:
        raise ValueError(f"a centred moving average needs an odd window, got {window}")
    a = np.asarray(x, dtype=float)
    flat = a.ndim == 1
    a = a.reshape(len(a), -1)
    _check_finite(a)
    n = len(a)
    # Cumulative sums about the first sample: the same exact window sums, with less
    # cancellation for signals with a large offset (temperatures in K).
    ref = a[:1]
    c = np.vstack([np.zeros((1, a.shape[1])), np.cumsum(a - ref, axis=0)])
    i = np.arange(n)
    if kind == "forward":
        lo, hi = i, np.minimum(i + window, n)
    else:
        h = np.minimum(np.minimum(window // 2, i), n - 1 - i)
        lo, hi = i - h, i + h + 1
    y = (c[hi] - c[lo]) / (hi - lo)[:, None] + ref
    return y[:, 0] if flat else y


def moving_average_cases(
    x: np.ndarray, case_slices: Sequence[slice], window: int, kind: str = "forward"
) -> np.ndarray:
    """:func:`moving_average` applied to each case on its own.

    Parameters
    ----------
    x : array_like, shape (n_samples,) or (n_samples, n_channels)
        All cases, stacked in row order.
    case_slices : sequence of slice
        The rows of each case; they must tile ``x``'s rows in order
        (:meth:`tmscal.data.dataset.Dataset.case_slices`).
    window, kind
        As for :func:`moving_average`.

    Returns
    -------
    y : ndarray, same shape as ``x``
    """
    return apply_per_case(lambda xc: moving_average(xc, window, kind), case_slices, np.asarray(x, dtype=float))


def _check_finite(a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(f"sample {row}, column {col} is {a[row, col]}: a filter needs finite samples")
