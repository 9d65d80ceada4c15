"""First-order actuator lags of held commands: ``τ·ż = u − z``, discretised exactly.

A logged command (a valve position set-point, a pump speed request) reaches the plant through
its actuator: a valve motor, a pump's speed controller. Over a sample step ``Δt`` with the
command held (zero-order hold), the lag's exact solution is

    z[k+1] = a·z[k] + (1 − a)·u[k],   a = exp(−Δt/τ),

from ``z[0] = u[0]`` (the actuator at rest at its first command); ``τ = 0`` gives ``z = u``.
A model fitted on ``z`` instead of ``u`` sees what the actuator did, not what it was asked.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.signal import lfilter


def first_order_lag(u, tau: Sequence[float], dt: float) -> np.ndarray:
    """The lagged commands of one case.

    Parameters
    ----------
    u : array_like, shape (n, k)
        Commands, held over each sample step.
    tau : sequence of float, length k
        Time constants in seconds (0: no lag).
    dt : float
        The sample step in seconds.

    Returns
    -------
    ndarray, shape (n, k)
        ``z`` with ``z[0] = u[0]``.
    """
    u = np.asarray(u, dtype=float)
    if u.ndim != 2 or u.shape[1] != len(tau):
        raise ValueError(f"first_order_lag: u has shape {u.shape}, expected (n, {len(tau)})")
    if not dt > 0:
        raise ValueError(f"first_order_lag: dt must be > 0, got {dt}")
    z = u.copy()
    for j, t in enumerate(tau):
        if t < 0 or not np.isfinite(t):
            raise ValueError(f"first_order_lag: time constant {t} of column {j} must be finite and >= 0")
        if t == 0 or len(u) < 2:
            continue
        a = np.exp(-dt / t)
        # z[k] - u[0] = a·(z[k-1] - u[0]) + (1 - a)·(u[k-1] - u[0]), k >= 1
        z[1:, j] = lfilter([1 - a], [1, -a], u[:-1, j] - u[0, j]) + u[0, j]
    return z
