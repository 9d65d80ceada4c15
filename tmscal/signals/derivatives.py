"""Time derivatives of sampled signals, per case, for the SINDy regression.

One interface, :func:`differentiate`, over the methods the thesis tried (seed 002, §3.1.2):

``"central"``
    Central difference, eq. (3.4): ``(x[i+1] - x[i-1]) / (2 dt)`` inside the case; at the two
    ends the one-sided second-order formulas ``(-3 x[0] + 4 x[1] - x[2]) / (2 dt)`` and its
    mirror (``numpy.gradient`` with ``edge_order=2``; on a non-uniform time grid its
    second-order non-uniform stencil). No options.
``"smoothed_fd"``
    Savitzky-Golay smoothing, then the central difference above: pysindy's
    ``SmoothedFiniteDifference`` (same defaults, same values). Options ``window_length=11``,
    ``polyorder=3``. Uniform sampling only.
``"spline"``
    A smoothing cubic spline through the case, differentiated: pysindy's
    ``SINDyDerivative(kind="spline", s=...)`` (which calls ``scipy.interpolate.splrep`` and
    evaluates ``splev`` one sample at a time; here ``splev`` is vectorised, same values).
    Options ``s`` (required: the bound on the sum of squared residuals of the fit, so about
    ``n_samples * sigma**2`` for noise of standard deviation sigma; a scalar or one value per
    column, since channels have different noise levels) and ``order=3``.
``"spectral"``
    FFT derivative, exact for band-limited periodic signals. A case is not periodic: its
    periodic extension jumps from the last sample to the first, and the jump rings through
    the whole case (Gibbs). With ``detrend=True`` (default) the straight line through the
    first and last samples is taken out first and its slope added back, so the extension is
    continuous. ``detrend=False`` is pysindy's ``SpectralDerivative`` (same values).
    Uniform sampling only.

Every method works on one case: :func:`differentiate_cases` applies it to each case alone,
so no derivative ever uses samples of two cases.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.interpolate import splev, splrep
from scipy.signal import savgol_filter

from tmscal.errors import ConfigError
from tmscal.signals.cases import check_case_slices

METHOD_OPTIONS = {
    "central": {},
    "smoothed_fd": {"window_length": 11, "polyorder": 3},
    "spline": {"s": None, "order": 3},
    "spectral": {"detrend": True},
}
"""Each method and its options with defaults (``None``: required)."""

_UNIFORM_RTOL = 1e-6


def differentiate(x, t, method: str = "central", *, return_smoothed: bool = False, **options):
    """Time derivative of one case.

    Parameters
    ----------
    x : array_like, shape (n_samples,) or (n_samples, n_features)
        One case, rows in time order; finite values.
    t : array_like, shape (n_samples,)
        Sample times in s, strictly increasing.
    method : {"central", "smoothed_fd", "spline", "spectral"}
    return_smoothed : bool
        Also return the signal the derivative belongs to (the smoothed signal for
        ``smoothed_fd`` and ``spline``, ``x`` itself otherwise), as pysindy's
        ``smoothed_x_``; a library built on the smoothed signal matches its derivative.
    **options
        The method's options (:data:`METHOD_OPTIONS`).

    Returns
    -------
    x_dot : ndarray, same shape as ``x``
    x_smooth : ndarray, same shape as ``x``
        Only with ``return_smoothed=True``.

    Raises
    ------
    ConfigError
        An unknown method or option, a missing required option, or a case too short for it.
    ValueError
        Non-finite samples, ``t`` not strictly increasing or of the wrong length, or
        non-uniform sampling for a method that needs it.
    """
    opts = _options(method, options)
    a = np.asarray(x, dtype=float)
    flat = a.ndim == 1
    a = a.reshape(len(a), -1)
    tt = _check_time(t, len(a))
    bad = ~np.isfinite(a)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(f"sample {row}, column {col} is {a[row, col]}: derivatives need finite samples")
    x_dot, x_smooth = _METHODS[method](a, tt, **opts)
    if flat:
        x_dot, x_smooth = x_dot[:, 0], x_smooth[:, 0]
    return (x_dot, x_smooth) if return_smoothed else x_dot


def differentiate_cases(
    x, t, case_slices: Sequence[slice], method: str = "central", *, return_smoothed: bool = False, **options
):
    """:func:`differentiate` applied to each case on its own.

    Parameters
    ----------
    x : array_like, shape (n_samples,) or (n_samples, n_features)
        All cases stacked in row order.
    t : array_like, shape (n_samples,)
        Sample times; strictly increasing within each case (each case may restart at 0).
    case_slices : sequence of slice
        The rows of each case, tiling the rows in order
        (:meth:`tmscal.data.dataset.Dataset.case_slices`).
    method, return_smoothed, **options
        As for :func:`differentiate`.

    Returns
    -------
    x_dot : ndarray, same shape as ``x``
    x_smooth : ndarray, same shape as ``x``
        Only with ``return_smoothed=True``.
    """
    a = np.asarray(x, dtype=float)
    tt = np.asarray(t, dtype=float)
    if tt.shape != (len(a),):
        raise ValueError(f"t has shape {tt.shape}; expected ({len(a)},), one time per row of x")
    slices = check_case_slices(case_slices, len(a))
    x_dot = np.empty_like(a)
    x_smooth = np.empty_like(a) if return_smoothed else None
    for k, sl in enumerate(slices):
        try:
            out = differentiate(a[sl], tt[sl], method, return_smoothed=return_smoothed, **options)
        except ValueError as e:  # ConfigError included: say which case
            raise type(e)(f"case {k} (rows {sl.start}-{sl.stop - 1}): {e}") from None
        if return_smoothed:
            x_dot[sl], x_smooth[sl] = out
        else:
            x_dot[sl] = out
    return (x_dot, x_smooth) if return_smoothed else x_dot


# -- the methods: (x (n, f), t (n,), **options) -> (x_dot, x_smooth) --------------------------


def _central(x, t):
    n = len(x)
    if n < 2:
        raise ConfigError(f"a derivative needs at least 2 samples, the case has {n}")
    spacing = _uniform_step(t) or t
    return np.gradient(x, spacing, axis=0, edge_order=2 if n >= 3 else 1), x


def _smoothed_fd(x, t, window_length, polyorder):
    n = len(x)
    if not (isinstance(window_length, (int, np.integer)) and window_length % 2 == 1 and polyorder < window_length):
        raise ConfigError(
            f"smoothed_fd: window_length must be an odd integer above polyorder, got {window_length} and {polyorder}"
        )
    if window_length > n:
        raise ConfigError(f"smoothed_fd: window_length {window_length} is longer than the case ({n} samples)")
    _require_uniform(t, "smoothed_fd")
    x_smooth = savgol_filter(x, window_length, polyorder, axis=0)
    x_dot, _ = _central(x_smooth, t)
    return x_dot, x_smooth


def _spline(x, t, s, order):
    n, f = x.shape
    if s is None:
        raise ConfigError("spline: option s (smoothing, about n_samples * noise variance) is required")
    s_arr = np.asarray(s, dtype=float)
    if s_arr.ndim > 1 or (s_arr.ndim == 1 and len(s_arr) != f) or (s_arr < 0).any():
        raise ConfigError(f"spline: s must be >= 0, a scalar or one value per column ({f}), got {s!r}")
    s_col = np.broadcast_to(s_arr, (f,))
    if n <= order:
        raise ConfigError(f"spline: a spline of order {order} needs more than {order} samples, the case has {n}")
    x_dot, x_smooth = np.empty_like(x), np.empty_like(x)
    for j in range(f):
        tck = splrep(t, x[:, j], k=order, s=s_col[j])
        x_dot[:, j] = splev(t, tck, der=1)
        x_smooth[:, j] = splev(t, tck)
    return x_dot, x_smooth


def _spectral(x, t, detrend):
    n = len(x)
    if n < 2:
        raise ConfigError(f"a derivative needs at least 2 samples, the case has {n}")
    dt = _require_uniform(t, "spectral")
    slope = (x[-1] - x[0]) / (t[-1] - t[0]) if detrend else np.zeros(x.shape[1])
    r = x - np.outer(t - t[0], slope) if detrend else x
    omega = 2.0 * np.pi * np.arange(n // 2 + 1) / (n * dt)
    # irfft ignores the imaginary part of the Nyquist bin, as pysindy's ``ifft(...).real`` does.
    x_dot = np.fft.irfft(1j * omega[:, None] * np.fft.rfft(r, axis=0), n=n, axis=0) + slope
    return x_dot, x


_METHODS = {"central": _central, "smoothed_fd": _smoothed_fd, "spline": _spline, "spectral": _spectral}


# -- checks -------------------------------------------------------------------------------------


def _options(method: str, options: dict) -> dict:
    if method not in METHOD_OPTIONS:
        raise ConfigError(f"derivative method {method!r} is not one of {', '.join(METHOD_OPTIONS)}")
    allowed = METHOD_OPTIONS[method]
    unknown = sorted(set(options) - set(allowed))
    if unknown:
        have = ", ".join(allowed) or "none"
        raise ConfigError(f"derivative method {method!r} has no option {', '.join(unknown)} (its options: {have})")
    return {**allowed, **options}


def _check_time(t, n: int) -> np.ndarray:
    tt = np.asarray(t, dtype=float)
    if tt.shape != (n,):
        raise ValueError(f"t has shape {tt.shape}; expected ({n},), one time per sample")
    if not np.isfinite(tt).all():
        raise ValueError("t holds non-finite times")
    steps = np.diff(tt)
    if (steps <= 0).any():
        k = int(np.argmax(steps <= 0))
        raise ValueError(f"t must be strictly increasing; t[{k + 1}] = {tt[k + 1]} follows t[{k}] = {tt[k]}")
    return tt


def _uniform_step(t: np.ndarray) -> float | None:
    """The step of a uniform grid (within a relative 1e-6), else None."""
    if len(t) < 2:
        return None
    dt = (t[-1] - t[0]) / (len(t) - 1)
    return dt if np.allclose(np.diff(t), dt, rtol=_UNIFORM_RTOL, atol=0.0) else None


def _require_uniform(t: np.ndarray, method: str) -> float:
    dt = _uniform_step(t)
    if dt is None:
        raise ValueError(f"{method}: needs uniform sampling; resample the case first")
    return dt
