"""Aligning samples on a uniform step, and the rules for it.

Upsampling (the target step is no longer than the source's) interpolates continuous signals
linearly and holds commands and setpoints (the previous sample's value). Downsampling
averages each bin ``[t - step/2, t + step/2)`` centred on the grid time ``t``, so the mean
has no half-step delay; a bin with no sample takes the linearly interpolated value.
"""

from __future__ import annotations

import re

import numpy as np

from tmscal.errors import ConfigError

METHODS = ("linear", "hold", "bin mean")
_STEP = re.compile(r"^\s*(?P<value>\d+(\.\d*)?|\.\d+)\s*(?P<unit>ms|s|min|h)?\s*$")
_STEP_SCALE = {"ms": 1e-3, "s": 1.0, "min": 60.0, "h": 3600.0}


def parse_step(text: str | float) -> float:
    """``"1s"``, ``"100ms"``, ``"0.5"`` (s), ``"2min"`` -> the step in s.

    Raises
    ------
    ConfigError
        Not a positive duration.
    """
    m = _STEP.match(str(text))
    value = float(m.group("value")) * _STEP_SCALE[m.group("unit") or "s"] if m else 0.0
    if value <= 0:
        raise ConfigError(f"resample step {text!r} is not a positive duration such as 1s, 100ms or 2min")
    return value


def method_for(step: float, source_step: float, interpolation: str) -> str:
    """``"bin mean"`` when downsampling, else the channel's ``interpolation`` (linear or hold)."""
    return "bin mean" if step > source_step * (1 + 1e-9) else interpolation


def grid(start: np.ndarray, end: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """A uniform grid per case from ``start`` to at most ``end``.

    Parameters
    ----------
    start, end : ndarray, shape (n_cases,)
        Each case's first and last time (s).
    step : float

    Returns
    -------
    case : ndarray of int64, shape (n_points,)
        The case of each grid point.
    offset : ndarray, shape (n_points,)
        ``k * step``: the grid point's time from its case's ``start``.
    """
    counts = np.floor((end - start) / step + 1e-9).astype(np.int64) + 1
    case = np.repeat(np.arange(len(start)), counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return case, k * step


def resample(key: np.ndarray, values: np.ndarray, at: np.ndarray, step: float, method: str) -> np.ndarray:
    """``values`` sampled at ``key``, taken at the grid times ``at``.

    Parameters
    ----------
    key, values : ndarray, shape (n_samples,)
        Strictly increasing sample times and the values there. Several cases may share one
        call when their keys are shifted apart by more than a case's span plus ``step``.
    at : ndarray, shape (n_points,)
        Increasing grid times, each within the span of ``key``.
    step : float
        The grid's step (sets the bins of ``"bin mean"``).
    method : {"linear", "hold", "bin mean"}

    Returns
    -------
    ndarray, shape (n_points,)
    """
    eps = 1e-9 * step  # a grid time equal to a sample time up to rounding counts as equal
    if method == "linear":
        return np.interp(at, key, values)
    if method == "hold":
        return values[np.searchsorted(key, at + eps, side="right") - 1]
    if method != "bin mean":
        raise ValueError(f"method {method!r} is not one of {METHODS}")
    lo = np.searchsorted(key, at - step / 2 - eps)
    hi = np.searchsorted(key, at + step / 2 - eps)
    csum = np.r_[0.0, np.cumsum(values)]
    n = hi - lo
    out = np.empty(len(at))
    full = n > 0
    out[full] = (csum[hi[full]] - csum[lo[full]]) / n[full]
    out[~full] = np.interp(at[~full], key, values)
    return out
