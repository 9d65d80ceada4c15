"""Linearise a model at a point from CasADi Jacobians of its ``f`` and ``h``.

Around ``(x0, u0, d0)`` the model is approximated by the affine system (deviations
``δx = x - x0`` etc.)::

    dδx/dt = f0 + A δx + B δu + Bd δd,        y = y0 + C δx + D δu + Dd δd

with ``f0 = f(x0, u0, d0; p)`` (zero at an equilibrium) and ``y0 = h(x0, u0, d0; p)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tmscal.models.casadi_tools import cached, symbols
from tmscal.models.protocol import Model, casadi_name


@dataclass(frozen=True)
class LinearModel:
    """A continuous-time affine model linearised at ``(x0, u0, d0)``.

    Attributes
    ----------
    A : ndarray, shape (n_x, n_x)
    B : ndarray, shape (n_x, n_u)
    Bd : ndarray, shape (n_x, n_d)
    C : ndarray, shape (n_y, n_x)
    D : ndarray, shape (n_y, n_u)
    Dd : ndarray, shape (n_y, n_d)
    x0, u0, d0, y0 : ndarray, shapes (n_x,), (n_u,), (n_d,), (n_y,)
        The linearisation point and the output there.
    f0 : ndarray, shape (n_x,)
        ``f`` at the point: the affine term (zero at an equilibrium).
    """

    A: np.ndarray
    B: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    D: np.ndarray
    Dd: np.ndarray
    x0: np.ndarray
    u0: np.ndarray
    d0: np.ndarray
    y0: np.ndarray
    f0: np.ndarray

    def rhs(self, x, u, d) -> np.ndarray:
        """The affine ``dx/dt`` at ``(x, u, d)``, shape (n_x,)."""
        return self.f0 + self.A @ (x - self.x0) + self.B @ (u - self.u0) + self.Bd @ (d - self.d0)

    def output(self, x, u, d) -> np.ndarray:
        """The affine ``y`` at ``(x, u, d)``, shape (n_y,)."""
        return self.y0 + self.C @ (x - self.x0) + self.D @ (u - self.u0) + self.Dd @ (d - self.d0)


def jacobian_function(model: Model) -> ca.Function:
    """``(x, u, d, p) -> (f, h, df/dx, df/du, df/dd, dh/dx, dh/du, dh/dd)``, cached per model."""

    def build():
        x, u, d, p = symbols(model)
        f, h = model.f(x, u, d, p), model.h(x, u, d, p)
        outs = [f, h] + [ca.jacobian(e, v) for e in (f, h) for v in (x, u, d)]
        return ca.Function(casadi_name(model.name, "jac"), [x, u, d, p], outs)

    return cached(("jacobians",), model, build)


def linearise(model: Model, x, u, d, p=None) -> LinearModel:
    """Linearise ``model`` at ``(x, u, d)`` with parameters ``p`` (the model's when None).

    Parameters
    ----------
    x : array_like, shape (n_x,)
    u : array_like, shape (n_u,)
    d : array_like, shape (n_d,)
    p : array_like, shape (n_p,), optional

    Returns
    -------
    LinearModel
    """
    x, u, d = (np.asarray(v, dtype=float).reshape(-1) for v in (x, u, d))
    p = model.p if p is None else np.asarray(p, dtype=float).reshape(-1)
    f, h, A, B, Bd, C, D, Dd = (np.asarray(v, dtype=float) for v in jacobian_function(model)(x, u, d, p))
    shape = lambda m, r, c: m.reshape(r, c)  # noqa: E731  (CasADi returns 0-sized blocks as (0, 0))
    nx, nu, nd, ny = model.nx, model.nu, model.nd, model.ny
    return LinearModel(
        A=shape(A, nx, nx), B=shape(B, nx, nu), Bd=shape(Bd, nx, nd),
        C=shape(C, ny, nx), D=shape(D, ny, nu), Dd=shape(Dd, ny, nd),
        x0=x, u0=u, d0=d, y0=h.reshape(-1), f0=f.reshape(-1),
    )


def equilibrium(model: Model, x, free, u, d, p=None, iterations: int = 20, tol: float = 1e-9) -> np.ndarray:
    """``x`` with the states ``free`` moved to where their rates vanish, the others held (Newton on ``f``).

    Used to start the states nobody measured or gave (an actuator lag ``τ·ż = u − z`` settles at
    ``z = u``). Returns ``x`` unchanged when Newton's method fails (singular or non-finite).

    Parameters
    ----------
    x : array_like, shape (n_x,)
    free : array_like of int
        Indices of the states to solve for.
    u, d : array_like
    """
    x = np.asarray(x, dtype=float).reshape(-1)
    free = np.asarray(free, dtype=int)
    if free.size == 0:
        return x.copy()
    z = x.copy()
    for _ in range(iterations):
        lin = linearise(model, z, u, d, p)
        f = lin.f0[free]
        if np.max(np.abs(f), initial=0.0) < tol:
            break
        try:
            z[free] += np.linalg.solve(lin.A[np.ix_(free, free)], -f)
        except np.linalg.LinAlgError:
            return x.copy()
        if not np.all(np.isfinite(z)):
            return x.copy()
    return z
