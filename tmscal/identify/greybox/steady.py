"""Steady-state detection: windows where the loop sits at an equilibrium.

A sample is *steady* when, over the trailing window of ``window`` samples ending at it, every
monitored channel's least-squares slope stays below its threshold and every held channel
(speed, load, heater powers: set points of the rig) is constant. Each run of steady samples
gives one steady point: the means over the last ``window`` samples of the run (the most settled
part), so a long hold is one equilibrium, not many correlated ones.

The thresholds follow the data (:func:`slope_limits`): a channel's slope counts as a drift when it
exceeds what its own sensor noise can fake over the window. White noise of sd ``σ`` gives the
least-squares slope over ``W`` samples spaced ``dt`` the sd ``σ·sqrt(12 / (W (W² − 1))) / dt``
(:func:`slope_sd`); the limit is ``significance`` times that, never below a floor. ``σ`` is
estimated per channel from its second differences (:func:`noise_sd`), which a slow settling
hardly moves. Noise-free data so get strict holds (a hold still drifting by 2e-3 K/s leaves the
engine block tenths of a kelvin from its equilibrium), noisy data keep the holds their noise
cannot tell from steady.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class SteadyPoint:
    """One detected equilibrium.

    Attributes
    ----------
    case : int
        The case index in the dataset.
    start, stop : int
        Sample range of its window (``stop`` exclusive) within the case.
    t_start, t_end : float
        Its window in the case's time, s.
    mean : dict of str to float
        Every channel's mean over the window.
    max_slope : dict of str to float
        Each monitored channel's slope at the window's end.
    """

    case: int
    start: int
    stop: int
    t_start: float
    t_end: float
    mean: dict
    max_slope: dict


def rolling_slope(y: np.ndarray, window: int, dt: float) -> np.ndarray:
    """Least-squares slope of ``y`` over the trailing ``window`` samples, shape (n,); NaN before the first full window."""
    y = np.asarray(y, dtype=float)
    n, W = y.size, int(window)
    out = np.full(n, np.nan)
    if n < W or W < 2:
        return out
    k = np.arange(n, dtype=float)
    cy, cky = np.r_[0.0, np.cumsum(y)], np.r_[0.0, np.cumsum(k * y)]
    e = np.arange(W, n + 1)
    Sy, Sky = cy[e] - cy[e - W], cky[e] - cky[e - W]
    kbar = (e - 1) - (W - 1) / 2.0
    Skk = W * (W * W - 1) / 12.0
    out[W - 1:] = (Sky - kbar * Sy) / Skk / dt
    return out


def noise_sd(*ys: np.ndarray) -> float:
    """Robust sd of the white noise on the records ``ys`` (each shape (n_i,), pooled):
    ``median|Δ²y| / (0.6745·√6)``, the median over every record's second differences.

    The second difference of white noise of sd ``σ`` has sd ``√6·σ``; a smooth settling adds
    only its curvature, steps a few outliers the median ignores. 0 for noise-free smooth data
    (to its curvature).
    """
    d2 = np.concatenate([np.diff(np.asarray(y, dtype=float), 2) for y in ys]) if ys else np.empty(0)
    return float(np.median(np.abs(d2)) / (0.6745 * np.sqrt(6.0))) if d2.size else 0.0


def slope_sd(sigma: float, window: int, dt: float) -> float:
    """Sd of the least-squares slope of white noise of sd ``sigma`` over ``window`` samples spaced ``dt``, per s."""
    W = float(window)
    return float(sigma) * np.sqrt(12.0 / (W * (W * W - 1.0))) / float(dt)


def slope_limits(frames, channels, window: int, dt: float, significance: float, floor: float) -> tuple[dict, dict]:
    """Each channel's slope limit from its measured noise.

    Parameters
    ----------
    frames : list of pandas.DataFrame
        The cases searched (their noise is pooled per channel: median over the cases' samples).
    channels : list of str
    window : int
        Samples of the slope window.
    significance : float
        ``k``: a slope above ``k`` slope sds is a drift.
    floor : float
        The smallest limit (its unit per s): below it a slope does not matter whatever the noise.

    Returns
    -------
    limits, sigmas : dict of str to float
        Channel -> ``max(k·slope_sd(σ̂), floor)`` and channel -> ``σ̂``.
    """
    sigmas = {c: noise_sd(*(f[c].to_numpy(dtype=float) for f in frames)) for c in channels}
    limits = {c: max(significance * slope_sd(sigmas[c], window, dt), floor) for c in channels}
    return limits, sigmas


def steady_mask(frame, monitored: dict[str, float], held: list[str], window: int, dt: float) -> np.ndarray:
    """Whether each sample of one case ends a steady window, shape (n,).

    Parameters
    ----------
    frame : pandas.DataFrame
        One case's channels.
    monitored : dict of str to float
        Channel -> largest |slope| allowed (its unit per second).
    held : list of str
        Channels that must be constant over the window.
    window : int
        Samples.
    """
    n = len(frame)
    ok = np.ones(n, dtype=bool)
    ok[: window - 1] = False
    for name, limit in monitored.items():
        s = rolling_slope(frame[name].to_numpy(), window, dt)
        ok &= np.nan_to_num(np.abs(s), nan=np.inf) < limit
    for name in held:
        y = frame[name].to_numpy()
        change = np.r_[False, y[1:] != y[:-1]]
        last = np.maximum.accumulate(np.where(change, np.arange(n), 0))  # index of the last change at or before k
        ok &= np.arange(n) - last >= window - 1
    return ok


def bridged(mask: np.ndarray, gap: int) -> np.ndarray:
    """``mask`` with its gaps shorter than ``gap`` samples filled: noise that lifts one slope above its
    threshold for a moment does not split an equilibrium into several."""
    out = mask.copy()
    idx = np.flatnonzero(mask)
    if idx.size < 2:
        return out
    for a, b in zip(idx[:-1], idx[1:]):
        if 1 < b - a <= gap:
            out[a:b] = True
    return out


def detect(ds, cases, monitored: dict[str, float], held: list[str], window_s: float) -> list[SteadyPoint]:
    """Steady points of ``cases`` (indices) of dataset ``ds``: one per run of steady samples."""
    dt = float(ds.dt)
    W = max(2, int(round(window_s / dt)))
    slices = ds.case_slices()
    names = ds.channel_names
    points = []
    for c in cases:
        frame = ds.table.iloc[slices[c]]
        mask = bridged(steady_mask(frame, monitored, held, W, dt), W)
        ends = np.flatnonzero(mask & ~np.r_[mask[1:], False])  # last sample of each steady run
        t = frame["t"].to_numpy()
        for e in ends:
            sl = slice(e - W + 1, e + 1)
            block = frame.iloc[sl]
            slopes = {k: float(rolling_slope(frame[k].to_numpy()[sl], W, dt)[-1]) for k in monitored}
            points.append(SteadyPoint(int(c), int(sl.start), int(sl.stop), float(t[sl.start]), float(t[e]),
                                      {k: float(block[k].mean()) for k in names}, slopes))
    return points
