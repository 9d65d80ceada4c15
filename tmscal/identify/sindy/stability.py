"""Contraction constraints: state equations fitted so that the model cannot blow up on the data.

A model ``ẋ = f(x, u, d)`` whose Jacobian ``J = ∂f/∂x`` has a non-positive log norm,
``μ(J) ≤ 0``, along the states it visits is non-expansive: two of its free runs never draw
apart, so an error in the initial state or a transient modelling error is not amplified.
In the weighted ∞-norm ``‖x‖ = maxᵢ |xᵢ|/sᵢ`` the log norm is a maximum over rows,

    μ(J) = maxᵢ ρᵢ,   ρᵢ = Jᵢᵢ + Σ_{j≠i} (sⱼ/sᵢ)·|Jᵢⱼ|,

and row ``i`` involves the coefficients of state ``i``'s equation only: each state's
regression gets its own constraints ``ρᵢ(z) ≤ margin`` at sampled points ``z = (x, u, d)``.
The physics agrees with equal weights for temperatures: advection and heat exchange give a
Metzler Jacobian whose rows sum to minus the heat losses (what flows in equals what flows
out). For a library of polynomials of degree ≤ 2 in ``(x, u, d)`` (any rescale) ``J`` is
affine in ``z``, so ``ρᵢ`` is convex and holding at the points it holds on their convex hull.

Each ``|Jᵢⱼ|`` makes the constraint non-smooth; it is imposed by cutting planes (Kelley): solve
the least-squares problem on the sparse fit's support, find the most violated points, add at
each the linear constraint with the signs of ``Jᵢⱼ`` there (``Σⱼ σⱼJᵢⱼ ≤ Σⱼ|Jᵢⱼ|``, so a cut
never excludes a feasible model), solve again, until no point is violated. Each solve is a
least-squares problem with linear inequalities, reduced to non-negative least squares
(Lawson & Hanson, *Solving Least Squares Problems*, ch. 23).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from scipy import linalg, optimize

from tmscal.results import SolveResult

CUTS_PER_ROUND = 20
"""Most violated points turned into constraints per round."""


@dataclass(kw_only=True)
class ConstrainedRow(SolveResult):
    """One state equation refitted under its contraction constraints.

    Attributes
    ----------
    coef : ndarray, shape (n_support,)
        Coefficients on the support given (library order).
    n_cuts : int
        Linear constraints active in the last solve's problem.
    max_violation_before, max_violation : float
        Largest ``ρᵢ − margin`` (1/s) over the points, for the coefficients given and returned.
    """

    coef: np.ndarray
    n_cuts: int
    max_violation_before: float
    max_violation: float

    def to_dict(self) -> dict:
        return {"success": self.success, "status": self.status, "iterations": self.iterations, "wall_s": self.wall_s,
                "message": self.message, "n_cuts": self.n_cuts, "max_violation_before": self.max_violation_before,
                "max_violation": self.max_violation}


def row_log_norm(J: np.ndarray, i: int, ratio: np.ndarray) -> np.ndarray:
    """``ρᵢ`` at each point.

    Parameters
    ----------
    J : ndarray, shape (n_points, n_x)
        Row ``i`` of the Jacobian at each point.
    i : int
    ratio : ndarray, shape (n_x,)
        ``sⱼ/sᵢ`` (entry ``i`` unused).

    Returns
    -------
    ndarray, shape (n_points,)
    """
    w = ratio.astype(float).copy()
    w[i] = 0.0
    return J[:, i] + np.abs(J) @ w


def log_norm(J: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``μ(J)`` in the norm ``maxᵢ |xᵢ|/sᵢ`` at each point.

    Parameters
    ----------
    J : ndarray, shape (n_points, n_x, n_x)
    scale : ndarray, shape (n_x,)

    Returns
    -------
    ndarray, shape (n_points,)
    """
    n = J.shape[1]
    return np.max([row_log_norm(J[:, i, :], i, scale / scale[i]) for i in range(n)], axis=0) if n else np.zeros(len(J))


def lsi(A: np.ndarray, g: np.ndarray, C: np.ndarray, h: np.ndarray) -> np.ndarray | None:
    """Minimise ``ξᵀAξ − 2gᵀξ`` subject to ``Cξ ≤ h``, for a positive definite ``A``.

    Parameters
    ----------
    A : ndarray, shape (n, n)
    g : ndarray, shape (n,)
    C : ndarray, shape (m, n)
    h : ndarray, shape (m,)

    Returns
    -------
    ndarray, shape (n,), or None when the constraints admit no ``ξ``.
    """
    R = linalg.cholesky(A, lower=False)  # A = RᵀR
    xi_free = linalg.cho_solve((R, False), g)
    if C.shape[0] == 0 or np.all(C @ xi_free <= h):
        return xi_free
    # with z = R(ξ − ξ_free): minimise ‖z‖ subject to E z ≥ f (least distance programming)
    E = -linalg.solve_triangular(R, C.T, trans="T", lower=False).T  # −C R⁻¹
    f = C @ xi_free - h
    scale = max(float(np.abs(f).max()), float(np.abs(E).max()), 1e-300)
    M = np.vstack([E.T, f[None, :]]) / scale
    rhs = np.zeros(M.shape[0])
    rhs[-1] = 1.0
    w, _ = optimize.nnls(M, rhs, maxiter=50 * M.shape[1])
    r = M @ w - rhs
    if abs(r[-1]) < 1e-12:
        return None
    z = -r[:-1] / r[-1]
    return xi_free + linalg.solve_triangular(R, z, lower=False)


def constrain_row(A: np.ndarray, g: np.ndarray, coef: np.ndarray, D: np.ndarray, i: int, ratio: np.ndarray,
                  margin: float = 0.0, J0: np.ndarray | None = None, *, tol: float = 1e-7, max_rounds: int = 60
                  ) -> ConstrainedRow:
    """Refit one state equation on its support so that ``ρᵢ ≤ margin`` at every point.

    Parameters
    ----------
    A : ndarray, shape (n_s, n_s)
        The (normalised) Gram of the support's terms, positive definite.
    g : ndarray, shape (n_s,)
        ``Θᵀẋᵢ`` in the same units; the objective is ``ξᵀAξ − 2gᵀξ``.
    coef : ndarray, shape (n_s,)
        The unconstrained coefficients (the sparse fit's), returned when nothing is violated.
    D : ndarray, shape (n_points, n_s, n_x)
        ``∂ẋᵢ/∂xⱼ`` per unit coefficient: ``Jᵢⱼ = Σₖ ξₖ D[:, k, j]``.
    i : int
        The state whose equation this is.
    ratio : ndarray, shape (n_x,)
        ``sⱼ/sᵢ`` of the norm.
    margin : float
        Largest ``ρᵢ`` allowed (1/s): 0 for non-expansive, negative for a contraction rate.
    J0 : ndarray, shape (n_points, n_x), optional
        A fixed part of the row (terms off the support): ``Jᵢⱼ = J0[:, j] + Σₖ ξₖ D[:, k, j]``.
    tol : float
        Violation (1/s) tolerated at the end.
    max_rounds : int

    Returns
    -------
    ConstrainedRow
        ``status`` ``"feasible"`` (nothing was violated), ``"constrained"``, ``"max_rounds"``
        (violations above ``tol`` remain: the least violating iterate is returned) or
        ``"infeasible"`` (no coefficients on this support satisfy the constraints: the given
        coefficients are returned).
    """
    t0 = time.perf_counter()
    J0 = np.zeros((D.shape[0], D.shape[2])) if J0 is None else J0

    def evaluate(xi):
        """The row at every point, its ``ρᵢ − margin`` and the largest of those."""
        J = J0 + np.einsum("pkj,k->pj", D, xi)
        rho = row_log_norm(J, i, ratio) - margin
        return J, rho, float(rho.max()) if rho.size else 0.0

    J, rho, before = evaluate(coef)
    if before <= tol:
        return ConstrainedRow(success=True, status="feasible", iterations=0, wall_s=time.perf_counter() - t0,
                              message="no point violates the constraint", coef=coef.copy(), n_cuts=0,
                              max_violation_before=before, max_violation=before)
    cuts: list[np.ndarray] = []
    bounds: list[float] = []
    xi, best, best_v = coef, coef, before
    for k in range(1, max_rounds + 1):
        worst = np.argsort(rho)[::-1][:CUTS_PER_ROUND]
        for p in worst[rho[worst] > tol]:
            sw = np.where(J[p] >= 0, 1.0, -1.0) * ratio  # the cut's weights: signs of the row, Jᵢᵢ's +1
            sw[i] = 1.0
            cuts.append(D[p] @ sw)
            bounds.append(margin - float(J0[p] @ sw))
        C = np.array(cuts)
        new = lsi(A, g, C, np.array(bounds))
        if new is None:
            return ConstrainedRow(success=False, status="infeasible", iterations=k, wall_s=time.perf_counter() - t0,
                                  message="no coefficients on this support satisfy the constraints", coef=coef.copy(),
                                  n_cuts=len(cuts), max_violation_before=before, max_violation=before)
        xi = new
        J, rho, v = evaluate(xi)
        if v < best_v:
            best, best_v = xi, v
        if v <= tol:
            return ConstrainedRow(success=True, status="constrained", iterations=k, wall_s=time.perf_counter() - t0,
                                  message=f"{len(cuts)} cuts", coef=xi, n_cuts=len(cuts),
                                  max_violation_before=before, max_violation=v)
    return ConstrainedRow(success=False, status="max_rounds", iterations=max_rounds, wall_s=time.perf_counter() - t0,
                          message=f"violation {best_v:.3g} 1/s after {max_rounds} rounds", coef=best, n_cuts=len(cuts),
                          max_violation_before=before, max_violation=best_v)
