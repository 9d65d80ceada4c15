"""Bounded nonlinear least squares with 95 % intervals and an identifiability check.

:func:`fit` minimises ``½‖r(θ)‖²`` with :func:`scipy.optimize.least_squares` (trust-region
reflective, bounds, several starts) and returns a :class:`ParamFit`: the estimate, the
covariance ``σ² (JᵀJ)⁺`` at the optimum (``σ² = ‖r‖²/(m − p)``, Jacobian ``J`` exact from the
caller), the 95 % half-widths ``t_{0.975, m−p}·√diag`` (what lmfit, MATLAB's ``nlgreyest`` and
pyomo's ``parmest`` report), and :class:`Identifiability`.

Identifiability is judged on the Jacobian of relative changes, ``J·diag(|θ|)``: its singular
values give the numerical rank and the condition number; a singular value below
``RANK_RTOL·σ_max`` is a direction the data cannot see, and the parameters with weight in it
are named (an invariance such as scaling ``hA, kA, C`` together shows up as one such
direction with equal weights); pairs whose estimates correlate beyond
:data:`CORRELATION_LIMIT` are named as near-dependent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
from scipy import stats
from scipy.optimize import least_squares

from tmscal.identify.estimate import LEAST_SQUARES_STATUS
from tmscal.results import SolveResult

RANK_RTOL = 1e-7
"""A relative singular value below this is taken as zero (a direction the data cannot see)."""
CORRELATION_LIMIT = 0.99
"""Estimates correlated beyond this are named as a near-dependent pair."""
NULL_WEIGHT = 0.05
"""A parameter with at least this weight (relative to the largest) in an unseen direction is named in it."""


@dataclass
class Identifiability:
    """What the data can tell apart.

    Attributes
    ----------
    rank, n_params : int
    condition : float
        ``σ_max/σ_min`` of the relative Jacobian (inf when rank-deficient).
    singular_values : list of float
        Relative to the largest.
    null_directions : list of dict
        Each unseen direction: ``{"parameters": [...], "weights": [...], "uniform_scaling": bool}``
        (``uniform_scaling``: equal weights of one sign, i.e. scaling those parameters together).
    pairs : list of dict
        ``{"a", "b", "correlation"}`` of near-dependent pairs.
    identifiable : dict of str to bool
        False for a parameter with weight in an unseen direction.
    """

    rank: int
    n_params: int
    condition: float
    singular_values: list
    null_directions: list = field(default_factory=list)
    pairs: list = field(default_factory=list)
    identifiable: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"rank": self.rank, "n_params": self.n_params, "condition": self.condition,
                "singular_values": self.singular_values, "null_directions": self.null_directions,
                "pairs": self.pairs, "identifiable": self.identifiable}

    def findings(self) -> list[str]:
        """One line per finding, for the report."""
        out = [f"rank {self.rank} of {self.n_params}, condition {self.condition:.3g}"]
        for d in self.null_directions:
            names = ", ".join(d["parameters"])
            if d["uniform_scaling"]:
                out.append(f"invariance: scaling {names} together by one factor leaves the fit unchanged")
            else:
                out.append(f"unseen direction in {names} (weights {', '.join(f'{w:+.2f}' for w in d['weights'])})")
        out += [f"near-dependent: {p['a']} and {p['b']} (correlation {p['correlation']:+.4f})" for p in self.pairs]
        return out


def identifiability(J: np.ndarray, theta: np.ndarray, names: Sequence[str]) -> Identifiability:
    """:class:`Identifiability` from the Jacobian ``J`` (m, p) at ``theta`` (p,)."""
    names = list(names)
    scale = np.where(np.asarray(theta) != 0, np.abs(theta), 1.0)
    Js = np.asarray(J, dtype=float) * scale
    if Js.size == 0 or not np.all(np.isfinite(Js)):
        return Identifiability(0, len(names), float("inf"), [], identifiable={n: False for n in names})
    _, sv, Vt = np.linalg.svd(Js, full_matrices=Js.shape[0] < Js.shape[1])  # Vt (p, p) either way
    sv_full = np.zeros(len(names))
    sv_full[: sv.size] = sv
    top = sv_full[0] if sv_full[0] > 0 else 1.0
    rel = sv_full / top
    seen = rel > RANK_RTOL
    rank = int(seen.sum())
    ok = {n: True for n in names}
    nulls = []
    for k in np.flatnonzero(~seen):
        v = Vt[k] / np.max(np.abs(Vt[k]))
        members = np.flatnonzero(np.abs(v) >= NULL_WEIGHT)
        w = v[members]
        uniform = bool(len(members) > 1 and np.allclose(np.abs(w), 1.0, atol=0.05) and (np.all(w > 0) or np.all(w < 0)))
        nulls.append({"parameters": [names[i] for i in members], "weights": [float(x) for x in w], "uniform_scaling": uniform})
        for i in members:
            ok[names[i]] = False
    pairs = []
    cov = np.linalg.pinv(Js.T @ Js)
    d = np.sqrt(np.clip(np.diag(cov), 1e-300, None))
    corr = cov / np.outer(d, d)
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if ok[names[i]] and ok[names[j]] and abs(corr[i, j]) > CORRELATION_LIMIT:
                pairs.append({"a": names[i], "b": names[j], "correlation": float(corr[i, j])})
    cond = float(top / sv_full[-1]) if rank == len(names) and sv_full[-1] > 0 else float("inf")
    return Identifiability(rank, len(names), cond, [float(x) for x in rel], nulls, pairs, ok)


@dataclass(kw_only=True)
class ParamFit(SolveResult):
    """A fitted parameter vector with its intervals.

    Attributes
    ----------
    names : list of str
    value : ndarray, shape (p,)
    ci95 : ndarray, shape (p,)
        Half-widths of the 95 % intervals; inf for a parameter the data cannot see.
    covariance : ndarray, shape (p, p)
    residual : ndarray, shape (m,)
    jacobian : ndarray, shape (m, p)
    sigma2 : float
        Residual variance ``‖r‖²/(m − p)``.
    dof : int
    cost : float
        ``½‖r‖²``.
    identifiability : Identifiability
    starts : int
        Starts tried.
    """

    names: list
    value: np.ndarray
    ci95: np.ndarray
    covariance: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    sigma2: float
    dof: int
    cost: float
    identifiability: Identifiability
    starts: int = 1

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names, (float(v) for v in self.value)))

    def to_dict(self) -> dict:
        return {**SolveResult(self.success, self.status, self.iterations, self.wall_s, self.message).to_dict(),
                "parameters": {n: {"value": float(v), "ci95": float(c) if np.isfinite(c) else None}
                               for n, v, c in zip(self.names, self.value, self.ci95)},
                "sigma2": self.sigma2, "dof": self.dof, "cost": self.cost, "n_residuals": int(self.residual.size),
                "starts": self.starts, "identifiability": self.identifiability.to_dict()}


def scaled_inverse(J: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """``(JᵀJ)⁺`` computed on the relative Jacobian ``J·diag(|θ|)`` and scaled back: parameters of very
    different sizes (``a3`` of 1e-5 beside ``a0`` of 1) would otherwise lose their small directions
    to the pseudo-inverse's cut-off."""
    s = np.where(np.asarray(theta) != 0, np.abs(theta), 1.0)
    Js = np.asarray(J) * s
    return np.linalg.pinv(Js.T @ Js) * np.outer(s, s)


def intervals(J: np.ndarray, r: np.ndarray, theta: np.ndarray, names: Sequence[str]):
    """Covariance, 95 % half-widths, ``σ²``, degrees of freedom and identifiability at an optimum."""
    m, p = J.shape
    dof = max(m - p, 1)
    sigma2 = float(r @ r) / dof
    ident = identifiability(J, theta, names)
    cov = sigma2 * scaled_inverse(J, theta)
    half = stats.t.ppf(0.975, dof) * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    half = np.array([h if ident.identifiable[n] else np.inf for h, n in zip(half, names)])
    return cov, half, sigma2, dof, ident


def fit(residual: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], np.ndarray] | str,
        starts: Sequence, bounds: tuple, names: Sequence[str], *, max_nfev: int = 500,
        x_scale="jac", ftol: float = 1e-12, xtol: float = 1e-12, gtol: float = 1e-12, prior=None) -> ParamFit:
    """Bounded least squares from each of ``starts``; the best optimum with its intervals.

    Parameters
    ----------
    residual : callable
        ``θ -> r``, shape (m,).
    jacobian : callable or "2-point" / "3-point"
        ``θ -> ∂r/∂θ``, shape (m, p), or a finite-difference scheme.
    starts : sequence of array_like, shape (p,) each
    bounds : (lower, upper)
    names : sequence of str

    prior : (theta0, rel_sd), optional
        A Gaussian prior of relative standard deviation ``rel_sd`` about ``theta0``: after a fit on
        the data alone gives their noise ``σ̂``, rows ``σ̂·(θ − θ0)/(rel_sd·|θ0|)`` are appended and
        the fit repeated (the maximum a-posteriori estimate). It holds what the data cannot see near
        ``θ0`` and vanishes with the noise (noise-free data are fitted as without it). The
        identifiability check and the residual variance use the data's rows only.

    Returns
    -------
    ParamFit
        ``status`` is scipy's (by name); ``success`` False when no start converged.
    """
    if prior is not None:
        first = fit(residual, jacobian, starts, bounds, names, max_nfev=max_nfev, x_scale=x_scale, ftol=ftol, xtol=xtol,
                    gtol=gtol)
        if not np.all(np.isfinite(first.value)):
            return first
        th0, rel = np.asarray(prior[0], dtype=float), float(prior[1])
        w = np.sqrt(max(first.sigma2, 0.0)) / (rel * np.maximum(np.abs(th0), 1e-300))
        if not np.all(np.isfinite(w)) or np.max(w) == 0:
            return first

        def res_p(th):
            return np.concatenate([residual(th), w * (th - th0)])

        jac_p = (lambda th: np.vstack([jacobian(th), np.diag(w)])) if callable(jacobian) else jacobian
        out = fit(res_p, jac_p, [first.value, th0], bounds, names, max_nfev=max_nfev, x_scale=x_scale, ftol=ftol,
                  xtol=xtol, gtol=gtol)
        n = first.residual.size
        r, J = out.residual[:n], out.jacobian[:n]
        out.covariance, out.ci95, out.sigma2, out.dof, out.identifiability = intervals(J, r, out.value, names)
        out.residual, out.jacobian, out.starts = r, J, first.starts
        return out
    t0 = time.perf_counter()
    lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), (len(names),)) for b in bounds)
    best, n_iter = None, 0
    for s in starts:
        finite = np.isfinite(lo)
        inside = lo.copy()
        inside[finite] = lo[finite] + 1e-9 * np.maximum(1.0, np.abs(lo[finite]))  # strictly feasible
        x0 = np.clip(np.asarray(s, dtype=float), inside, hi)
        try:
            sol = least_squares(residual, x0, jac=jacobian, bounds=(lo, hi), method="trf", x_scale=x_scale,
                                max_nfev=max_nfev, ftol=ftol, xtol=xtol, gtol=gtol)
        except (ValueError, np.linalg.LinAlgError):
            continue
        n_iter += int(sol.njev or 0)
        if np.isfinite(sol.cost) and (best is None or sol.cost < best.cost):
            best = sol
    if best is None:
        p = len(names)
        nan = np.full(p, np.nan)
        return ParamFit(success=False, status="failed", iterations=n_iter, wall_s=time.perf_counter() - t0,
                        message="no start gave a finite cost", names=list(names), value=nan, ci95=np.full(p, np.inf),
                        covariance=np.full((p, p), np.nan), residual=np.zeros(0), jacobian=np.zeros((0, p)),
                        sigma2=float("nan"), dof=0, cost=float("inf"),
                        identifiability=Identifiability(0, p, float("inf"), []), starts=len(starts))
    J = np.asarray(best.jac) if callable(jacobian) is False else np.asarray(jacobian(best.x))
    r = np.asarray(best.fun)
    cov, half, sigma2, dof, ident = intervals(J, r, best.x, names)
    return ParamFit(success=bool(best.success), status=LEAST_SQUARES_STATUS.get(int(best.status), str(best.status)),
                    iterations=n_iter, wall_s=time.perf_counter() - t0, message=str(best.message), names=list(names),
                    value=best.x.copy(), ci95=half, covariance=cov, residual=r, jacobian=J, sigma2=sigma2, dof=dof,
                    cost=float(best.cost), identifiability=ident, starts=len(starts))


def linear_fit(Phi: np.ndarray, z: np.ndarray, names: Sequence[str]) -> ParamFit:
    """Ordinary least squares ``z ≈ Φ θ`` with the same intervals and identifiability as :func:`fit`."""
    t0 = time.perf_counter()
    theta, *_ = np.linalg.lstsq(Phi, z, rcond=None)
    r = Phi @ theta - z
    cov, half, sigma2, dof, ident = intervals(Phi, r, theta, names)
    return ParamFit(success=True, status="lstsq", iterations=1, wall_s=time.perf_counter() - t0, message="",
                    names=list(names), value=theta, ci95=half, covariance=cov, residual=r, jacobian=Phi,
                    sigma2=sigma2, dof=dof, cost=0.5 * float(r @ r), identifiability=ident)


def iv_fit(Phi: np.ndarray, z: np.ndarray, Z: np.ndarray, names: Sequence[str]) -> ParamFit:
    """Instrumental-variable estimate ``θ = (ZᵀΦ)⁻¹ Zᵀz`` of ``z ≈ Φ θ``: consistent where noise in the
    regressors biases least squares, with instruments ``Z`` (same shape as ``Φ``) correlated with the
    regressors' noise-free part and not with the noise. Covariance ``σ² (ZᵀΦ)⁻¹ ZᵀZ (ΦᵀZ)⁻¹``."""
    t0 = time.perf_counter()
    A = Z.T @ Phi
    theta = np.linalg.lstsq(A, Z.T @ z, rcond=None)[0]
    r = Phi @ theta - z
    m, p = Phi.shape
    dof = max(m - p, 1)
    sigma2 = float(r @ r) / dof
    Ai = np.linalg.pinv(A)
    cov = sigma2 * Ai @ (Z.T @ Z) @ Ai.T
    ident = identifiability(Phi, theta, names)
    half = stats.t.ppf(0.975, dof) * np.sqrt(np.clip(np.diag(cov), 0.0, None))
    half = np.array([h if ident.identifiable[n] else np.inf for h, n in zip(half, names)])
    return ParamFit(success=True, status="iv", iterations=1, wall_s=time.perf_counter() - t0, message="",
                    names=list(names), value=theta, ci95=half, covariance=cov, residual=r, jacobian=Phi,
                    sigma2=sigma2, dof=dof, cost=0.5 * float(r @ r), identifiability=ident)
