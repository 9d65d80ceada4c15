"""Discretise a :class:`~tmscal.models.linearise.LinearModel` with inputs held per sample.

In deviations from the linearisation point (``δx = x - x0`` etc.)::

    δx[k+1] = A δx[k] + B δu[k] + Bd δd[k] + offset,      y[k] = y0 + C δx[k] + D δu[k] + Dd δd[k]

``"zoh"`` is exact for inputs held over ``[t_k, t_k + dt)``: with the augmented matrix
``M = [[Ac, Bc, Bdc, f0], [0, 0, 0, 0]]``, ``expm(M dt) = [[A, B, Bd, offset], [0, I]]``; the affine
term ``f0`` is treated as one more input fixed at 1. ``"euler"`` is forward Euler:
``A = I + Ac dt``, ``B = Bc dt``, ``Bd = Bdc dt``, ``offset = f0 dt``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from tmscal.errors import ConfigError
from tmscal.models.linearise import LinearModel


@dataclass(frozen=True)
class DiscreteLinearModel:
    """A sampled affine model (see the module docstring for the equations).

    Attributes
    ----------
    A : ndarray, shape (n_x, n_x)
    B : ndarray, shape (n_x, n_u)
    Bd : ndarray, shape (n_x, n_d)
    offset : ndarray, shape (n_x,)
        Per-sample state increment from the continuous affine term ``f0``.
    C, D, Dd : ndarray, shapes (n_y, n_x), (n_y, n_u), (n_y, n_d)
    x0, u0, d0, y0 : ndarray
        The linearisation point and the output there.
    dt : float
    method : str
        ``"zoh"`` or ``"euler"``.
    """

    A: np.ndarray
    B: np.ndarray
    Bd: np.ndarray
    offset: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Dd: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    d0: np.ndarray
    y0: np.ndarray
    dt: float
    method: str

    def step(self, x, u, d) -> np.ndarray:
        """``x[k+1]`` (absolute, not a deviation) from ``x[k], u[k], d[k]``, shape (n_x,)."""
        dx = self.A @ (x - self.x0) + self.B @ (u - self.u0) + self.Bd @ (d - self.d0) + self.offset
        return self.x0 + dx

    def output(self, x, u, d) -> np.ndarray:
        """``y[k]`` at ``x[k], u[k], d[k]``, shape (n_y,)."""
        return self.y0 + self.C @ (x - self.x0) + self.D @ (u - self.u0) + self.Dd @ (d - self.d0)


def discretise(lin: LinearModel, dt: float, method: str = "zoh") -> DiscreteLinearModel:
    """Sample ``lin`` with step ``dt`` by exact zero-order hold or forward Euler.

    Parameters
    ----------
    lin : LinearModel
    dt : float
        Sample step, > 0.
    method : {"zoh", "euler"}

    Returns
    -------
    DiscreteLinearModel
    """
    dt = float(dt)
    if not dt > 0:
        raise ConfigError(f"discretise: dt must be > 0, got {dt}")
    nx, nu, nd = lin.A.shape[0], lin.B.shape[1], lin.Bd.shape[1]
    inputs = np.hstack([lin.B, lin.Bd, lin.f0.reshape(nx, 1)])
    if method == "zoh":
        M = np.zeros((nx + inputs.shape[1], nx + inputs.shape[1]))
        M[:nx, :nx], M[:nx, nx:] = lin.A, inputs
        E = expm(M * dt)
        A, G = E[:nx, :nx], E[:nx, nx:]
    elif method == "euler":
        A, G = np.eye(nx) + lin.A * dt, inputs * dt
    else:
        raise ConfigError(f"discretise: method must be 'zoh' or 'euler', got {method!r}")
    return DiscreteLinearModel(
        A=A, B=G[:, :nu], Bd=G[:, nu : nu + nd], offset=G[:, -1],
        C=lin.C, D=lin.D, Dd=lin.Dd, x0=lin.x0, u0=lin.u0, d0=lin.d0, y0=lin.y0, dt=dt, method=method,
    )
