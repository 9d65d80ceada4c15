"""State-variable filters: ``s^k / (s + λ)^n`` applied to a sampled signal, for continuous-time
identification without signal derivatives (Ioannou & Sun, *Robust Adaptive Control*, §2.4).

A linear ODE ``D(s) y = N(s) u`` holds just as well for ``F(s) y`` and ``F(s) u`` with any
stable ``F``; with ``F = s^k/(s+λ)^n`` (``k ≤ n``) the filtered signals are the derivatives of
``y`` seen through a low-pass of bandwidth ``λ``, so the parameters enter a linear regression
and no derivative of a noisy signal is taken. The filters start at rest on the signal's
deviation from its first sample, so for a record that starts at rest (an equilibrium) the
filtered identity is exact from the first sample; otherwise the mismatch decays like
``t^{n-1} e^{-λt}`` (drop the first few ``n/λ`` seconds, :func:`burn_in`).

Discretisation is exact for the signal's hold: ``"zoh"`` for a signal held over each sample
(commands, steps of load), ``"foh"`` for a continuous one sampled (temperatures: linear between
samples, an error of order ``dt²·ÿ``).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.signal import cont2discrete, lfilter, ss2tf

from tmscal.errors import ConfigError

HOLDS = ("zoh", "foh")


@lru_cache(maxsize=64)
def _coefficients(lam: float, order: int, dt: float, hold: str) -> tuple:
    """Discrete transfer functions ``(b_k, a)`` of ``s^k/(s+λ)^n`` for ``k = 0..n``."""
    den = np.poly(np.full(order, -lam))  # (s+λ)^n, highest power first
    # controllable canonical form of 1/(s+λ)^n: states x_i = s^(i-1)/Λ u, i = 1..n
    A = np.zeros((order, order))
    A[:-1, 1:] = np.eye(order - 1)
    A[-1, :] = -den[::-1][:-1]
    B = np.zeros((order, 1))
    B[-1, 0] = 1.0
    C = np.vstack([np.eye(order), -den[::-1][:-1][None, :]])  # rows: s^0/Λ .. s^(n-1)/Λ, then s^n/Λ - u
    D = np.zeros((order + 1, 1))
    D[-1, 0] = 1.0
    Ad, Bd, Cd, Dd, _ = cont2discrete((A, B, C, D), dt, method=hold)
    out = []
    for k in range(order + 1):
        b, a = ss2tf(Ad, Bd, Cd[k : k + 1], Dd[k : k + 1])
        out.append((np.asarray(b).ravel(), np.asarray(a).ravel()))
    return tuple(out)


def svf(signal, lam: float, order: int, dt: float, hold: str = "foh", deviation: bool = True) -> np.ndarray:
    """``s^k/(s+λ)^n`` of ``signal − signal[0]`` (of ``signal`` with ``deviation=False``) for ``k = 0..n``, from rest.

    Parameters
    ----------
    signal : array_like, shape (n_t,)
    lam : float
        The filter's pole ``λ`` (1/s, > 0): its bandwidth.
    order : int
        ``n`` ≥ 1.
    dt : float
        Sample step, s.
    hold : {"zoh", "foh"}
        How the signal behaves between samples.

    Returns
    -------
    ndarray, shape (n_t, order + 1)
        Column ``k`` is ``s^k/(s+λ)^n`` of the deviation.
    """
    if not lam > 0 or order < 1 or not dt > 0:
        raise ConfigError(f"svf: needs lam > 0, order >= 1, dt > 0; got {lam}, {order}, {dt}")
    if hold not in HOLDS:
        raise ConfigError(f"svf: hold must be one of {HOLDS}, got {hold!r}")
    x = np.asarray(signal, dtype=float)
    coef = _coefficients(float(lam), int(order), float(dt), hold)
    out = np.column_stack([lfilter(b, a, x - x[0]) for b, a in coef])
    if not deviation and x[0] != 0:  # the first value as a step at t = 0, exact with a hold (not a ramp from zero)
        step = np.full(x.size, x[0])
        out += np.column_stack([lfilter(b, a, step) for b, a in _coefficients(float(lam), int(order), float(dt), "zoh")])
    return out


def burn_in(lam: float, order: int, dt: float, factor: float = 5.0) -> int:
    """Samples to drop at a record's start so that an initial mismatch has decayed (``factor·n/λ`` s)."""
    return int(np.ceil(factor * order / lam / dt))
