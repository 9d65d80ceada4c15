"""Error and control-quality metrics on sampled signals.

Every function takes 1-D arrays ``(n_samples,)`` and returns a float, or 2-D arrays
``(n_samples, n_channels)`` and returns one value per column, shape ``(n_channels,)``.
Non-finite input (NaN, inf) raises :class:`ValueError` naming the argument, the sample and the
channel: a metric of a diverged or gappy signal is a bug upstream, never a number.

Time integrals (:func:`time_outside_band`, :func:`actuator_energy`, :func:`energy_kj`) use
the zero-order-hold rule the closed loop applies to inputs: sample ``i`` holds over
``[t[i], t[i+1])``, so the last sample carries no weight and the integrals span
``t[-1] - t[0]``.

Error metrics follow the thesis (seed 002, §3.1): RMSE eq. (3.5) and SMAPE eq. (3.6), the
latter with an optional floor on its denominator; :func:`smape_for_unit` states the policy
tmscal reports (temperatures in K, flows with a floor).
"""

from __future__ import annotations

import numpy as np

from tmscal.data import units as U

SMAPE_FLOORS = {"volume_flow": 0.5, "mass_flow": 0.01}
"""SMAPE denominator floors by quantity, in canonical units (l/min, kg/s).

A closed valve has zero flow, where eq. (3.6) gives 200 % for any nonzero prediction.
0.5 l/min is about the low-flow cut-off of a coolant flow meter (0.5-1 % of a 50-100 l/min
full scale); 0.01 kg/s is the same order for water (0.6 l/min).
"""

KELVIN_OFFSET = 273.15


def _array(name: str, a) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    if a.ndim not in (1, 2):
        raise ValueError(f"{name} must be 1-D (n_samples,) or 2-D (n_samples, n_channels), got shape {a.shape}")
    if a.shape[0] == 0:
        raise ValueError(f"{name} has no samples")
    bad = ~np.isfinite(a)
    if bad.any():
        idx = np.argwhere(bad)[0]
        what = "NaN" if np.isnan(a[tuple(idx)]) else "inf"
        where = f"sample {idx[0]}" + (f", channel {idx[1]}" if a.ndim == 2 else "")
        raise ValueError(f"{name} contains {what} at {where} ({int(bad.sum())} non-finite values in all)")
    return a


def _pair(y_true, y_pred) -> tuple[np.ndarray, np.ndarray]:
    y_true, y_pred = _array("y_true", y_true), _array("y_pred", y_pred)
    if y_true.shape != y_pred.shape:
        raise ValueError(f"y_true has shape {y_true.shape} but y_pred has shape {y_pred.shape}")
    return y_true, y_pred


def _times(t, n_samples: int) -> np.ndarray:
    t = _array("t", t)
    if t.ndim != 1 or t.shape[0] != n_samples:
        raise ValueError(f"t must have shape ({n_samples},), got {t.shape}")
    if n_samples > 1 and not np.all(np.diff(t) > 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"t must be strictly increasing, but t[{i + 1}] = {t[i + 1]} <= t[{i}] = {t[i]}")
    return t


def _per_channel(values: np.ndarray, ndim: int):
    return float(values) if ndim == 1 else np.asarray(values, dtype=float)


def _hold_integral(t: np.ndarray, values: np.ndarray) -> np.ndarray:
    dt = np.diff(t)
    return np.tensordot(dt, values[:-1], axes=(0, 0))


def _range_or_raise(name: str, y: np.ndarray, what: str) -> np.ndarray:
    span = np.ptp(y, axis=0)
    flat = np.atleast_1d(span == 0)
    if flat.any():
        where = f" in channel {int(np.argmax(flat))}" if y.ndim == 2 else ""
        raise ValueError(f"{name} is constant{where}, so its {what} is undefined")
    return span


def rmse(y_true, y_pred):
    """Root mean square error, eq. (3.5): ``sqrt(mean((y_pred - y_true)**2))``.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (n_samples,) or (n_samples, n_channels)

    Returns
    -------
    float or ndarray, shape (n_channels,)
        In the unit of the signals.
    """
    y_true, y_pred = _pair(y_true, y_pred)
    return _per_channel(np.sqrt(np.mean((y_pred - y_true) ** 2, axis=0)), y_true.ndim)


def nrmse(y_true, y_pred):
    """RMSE normalised by the range of the reference: ``rmse / (max(y_true) - min(y_true))``.

    Dimensionless (a fraction, not %). A constant reference has no range: ValueError.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (n_samples,) or (n_samples, n_channels)

    Returns
    -------
    float or ndarray, shape (n_channels,)
    """
    y_true, y_pred = _pair(y_true, y_pred)
    span = _range_or_raise("y_true", y_true, "range-normalised RMSE")
    return _per_channel(np.sqrt(np.mean((y_pred - y_true) ** 2, axis=0)) / span, y_true.ndim)


def smape(y_true, y_pred, floor=0.0):
    """Symmetric mean absolute percentage error, eq. (3.6), in %, with a denominator floor.

    ``100 / n * sum(|y_pred - y_true| / max((|y_pred| + |y_true|) / 2, floor))``

    The denominator is the mean of the two magnitudes, so values lie in [0, 200] % (the
    thesis says 0-100 %, but its own tables reach 199.7 %). With ``floor = 0`` this is
    eq. (3.6) exactly, and a sample where both values are exactly zero counts as 0 (a
    perfect prediction). A positive ``floor``, in the signals' unit, keeps near-zero values
    (a closed valve's flow) from counting as 200 % errors: below it, the term is the
    absolute error relative to the floor. SMAPE is not offset-invariant: compute it for
    temperatures in K (see :func:`smape_for_unit`).

    Parameters
    ----------
    y_true, y_pred : array_like, shape (n_samples,) or (n_samples, n_channels)
    floor : float or array_like, shape (n_channels,)
        Lower bound of the denominator, >= 0, in the unit of the signals.

    Returns
    -------
    float or ndarray, shape (n_channels,)
        In %.
    """
    y_true, y_pred = _pair(y_true, y_pred)
    floor = np.asarray(floor, dtype=float)
    n_channels = 1 if y_true.ndim == 1 else y_true.shape[1]
    shape_ok = floor.ndim == 0 or floor.shape == (n_channels,)
    if not shape_ok or not np.all(np.isfinite(floor)) or np.any(floor < 0):
        raise ValueError(f"floor must be a finite value >= 0 or one per channel, shape ({n_channels},); got {floor!r}")
    if floor.ndim == 1 and y_true.ndim == 1:
        floor = floor[0]
    error = np.abs(y_pred - y_true)
    denominator = np.maximum((np.abs(y_pred) + np.abs(y_true)) / 2.0, floor)
    # A zero denominator (floor 0) only occurs where both values, hence the error, are 0.
    ratio = np.divide(error, denominator, out=np.zeros_like(error), where=denominator > 0)
    return _per_channel(100.0 * np.mean(ratio, axis=0), y_true.ndim)


def smape_for_unit(y_true, y_pred, unit: str, *, difference: bool = False, floor=None):
    """SMAPE as tmscal reports it for a channel in ``unit``.

    Temperatures (any temperature unit, ``difference=False``) are converted to K first,
    as the thesis computed them; flows get the floor of :data:`SMAPE_FLOORS` (in canonical
    units: values are converted to them first); every other quantity is eq. (3.6) as it is.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (n_samples,) or (n_samples, n_channels)
        All columns in ``unit``.
    unit : str
        A unit of the allow-list (:mod:`tmscal.data.units`).
    difference : bool
        The channel is a temperature difference: no offset to K, floor 0.
    floor : float, optional
        Overrides the stated floor, in the canonical unit of ``unit``'s quantity.

    Returns
    -------
    float or ndarray, shape (n_channels,)
        In %.
    """
    quantity = U.quantity_of(unit)
    y_true, y_pred = _pair(y_true, y_pred)
    y_true = U.to_canonical(y_true, unit, difference=difference)[0]
    y_pred = U.to_canonical(y_pred, unit, difference=difference)[0]
    if quantity == "temperature" and not difference:
        y_true, y_pred = y_true + KELVIN_OFFSET, y_pred + KELVIN_OFFSET
    if floor is None:
        floor = SMAPE_FLOORS.get(quantity, 0.0)
    return smape(y_true, y_pred, floor=floor)


def r2(y_true, y_pred):
    """Coefficient of determination, ``1 - sum((y_true - y_pred)**2) / sum((y_true - mean(y_true))**2)``.

    1 is a perfect fit, 0 no better than the reference's mean, negative worse. A constant
    reference has no variance: ValueError.

    Parameters
    ----------
    y_true, y_pred : array_like, shape (n_samples,) or (n_samples, n_channels)

    Returns
    -------
    float or ndarray, shape (n_channels,)
    """
    y_true, y_pred = _pair(y_true, y_pred)
    _range_or_raise("y_true", y_true, "R²")
    residual = np.sum((y_true - y_pred) ** 2, axis=0)
    total = np.sum((y_true - y_true.mean(axis=0)) ** 2, axis=0)
    return _per_channel(1.0 - residual / total, y_true.ndim)


def time_outside_band(t, y, lower, upper):
    """Seconds the signal spends outside ``[lower, upper]`` (bounds count as inside).

    Zero-order hold: sample ``i`` counts for ``t[i+1] - t[i]`` if it is outside.

    Parameters
    ----------
    t : array_like, shape (n_samples,)
        Time in s, strictly increasing.
    y : array_like, shape (n_samples,) or (n_samples, n_channels)
    lower, upper : float or array_like
        Broadcastable to ``y``'s shape: a scalar, one per channel ``(n_channels,)``, or a
        time-varying band ``(n_samples,)`` for 1-D ``y``, ``(n_samples, 1)`` or
        ``(n_samples, n_channels)`` for 2-D. ``-inf`` / ``inf`` make it one-sided.

    Returns
    -------
    float or ndarray, shape (n_channels,)
        In s.
    """
    y = _array("y", y)
    t = _times(t, y.shape[0])
    bounds = []
    for name, b in (("lower", lower), ("upper", upper)):
        b = np.asarray(b, dtype=float)
        if np.isnan(b).any():
            raise ValueError(f"{name} contains NaN")
        try:
            bounds.append(np.broadcast_to(b, y.shape))
        except ValueError:
            raise ValueError(f"{name} of shape {b.shape} does not broadcast to y's shape {y.shape}") from None
    lower, upper = bounds
    if np.any(lower > upper):
        raise ValueError("lower exceeds upper somewhere: the band is empty")
    outside = ((y < lower) | (y > upper)).astype(float)
    return _per_channel(_hold_integral(t, outside), y.ndim)


def max_minus_min_in_window(t, y, window_s: float):
    """The fluctuation metric: the largest ``max(y) - min(y)`` over any window of ``window_s`` seconds.

    A window ``[t[i], t[i] + window_s]`` (closed) starts at each sample; windows starting
    between samples hold no sample the one starting at the next sample lacks, so this is the
    maximum over all window positions. A window longer than the record gives the record's range.

    Parameters
    ----------
    t : array_like, shape (n_samples,)
        Time in s, strictly increasing.
    y : array_like, shape (n_samples,) or (n_samples, n_channels)
    window_s : float
        Window length in s, > 0.

    Returns
    -------
    float or ndarray, shape (n_channels,)
        In the unit of ``y``.
    """
    y = _array("y", y)
    t = _times(t, y.shape[0])
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window_s must be a finite number of seconds > 0, got {window_s!r}")
    y2 = y.reshape(y.shape[0], -1)
    start = np.arange(len(t))
    stop = np.searchsorted(t, t + window_s, side="right")  # the window is y2[start:stop]
    level = np.floor(np.log2(stop - start)).astype(int)
    # Sparse tables: level k holds the max / min of y2[i : i + 2**k]; a window of length L is
    # covered by two overlapping blocks of level floor(log2(L)). O(n log(samples per window)).
    highs, lows = [y2], [y2]
    for k in range(1, level.max() + 1):
        half = 2 ** (k - 1)
        highs.append(np.maximum(highs[-1][:-half], highs[-1][half:]))
        lows.append(np.minimum(lows[-1][:-half], lows[-1][half:]))
    span = np.empty(y2.shape)
    for k in np.unique(level):
        rows = np.flatnonzero(level == k)
        a, b = start[rows], stop[rows] - 2**k
        span[rows] = np.maximum(highs[k][a], highs[k][b]) - np.minimum(lows[k][a], lows[k][b])
    return _per_channel(span.max(axis=0).reshape(y.shape[1:]), y.ndim)


def actuator_energy(t, u, kind: str = "squared"):
    """Actuator effort over time: ``∫ u² dt`` (``kind="squared"``) or ``∫ |u| dt`` (``"absolute"``).

    Zero-order hold, as the closed loop applies ``u``. The unit is the input's unit squared
    (or as is) times seconds; for an energy in kJ from a power signal use :func:`energy_kj`.

    Parameters
    ----------
    t : array_like, shape (n_samples,)
        Time in s, strictly increasing.
    u : array_like, shape (n_samples,) or (n_samples, n_inputs)
    kind : {"squared", "absolute"}

    Returns
    -------
    float or ndarray, shape (n_inputs,)
    """
    transforms = {"squared": np.square, "absolute": np.abs}
    if kind not in transforms:
        raise ValueError(f"kind must be one of {', '.join(transforms)}, got {kind!r}")
    u = _array("u", u)
    t = _times(t, u.shape[0])
    return _per_channel(_hold_integral(t, transforms[kind](u)), u.ndim)


def energy_kj(t, power, unit: str = "kW"):
    """Energy of a power signal, ``∫ P dt``, in kJ (zero-order hold).

    Power is integrated with its sign, so regeneration counts negative.

    Parameters
    ----------
    t : array_like, shape (n_samples,)
        Time in s, strictly increasing.
    power : array_like, shape (n_samples,) or (n_samples, n_channels)
    unit : str
        A power unit of the allow-list (``"W"`` or ``"kW"``).

    Returns
    -------
    float or ndarray, shape (n_channels,)
        In kJ.
    """
    if U.quantity_of(unit) != "power":
        raise ValueError(f"unit {unit!r} is not a power unit")
    power = _array("power", power)
    t = _times(t, power.shape[0])
    kw = U.to_canonical(power, unit)[0]
    return _per_channel(_hold_integral(t, kw), power.ndim)


def total_variation(u):
    """Total variation ``Σ |u[i+1] - u[i]|``: how much an actuator moves.

    Parameters
    ----------
    u : array_like, shape (n_samples,) or (n_samples, n_inputs)

    Returns
    -------
    float or ndarray, shape (n_inputs,)
        In the unit of ``u``; 0 for a single sample.
    """
    u = _array("u", u)
    return _per_channel(np.sum(np.abs(np.diff(u, axis=0)), axis=0), u.ndim)
