"""Sparse regression from the Gram matrix: STLSQ and LASSO without ever holding the library Θ.

SINDy regresses the derivatives ``Ẋ`` (n_samples, n_targets) on the library
``Θ`` (n_samples, n_features). Both STLSQ and LASSO only need

    G = ΘᵀΘ (n_features, n_features),   b = ΘᵀẊ (n_features, n_targets),

which are sums over samples, so they are accumulated chunk by chunk
(:func:`accumulate_gram`, :func:`gram_from_library`): at thesis scale (1.3 M rows, 325 terms)
Θ would be 3.4 GB, and pysindy holds several copies of it; G is 0.8 MB.

STLSQ, exactly as pysindy's ``STLSQ(threshold, alpha, max_iter, normalize_columns=True)``
(Algorithm 1 of the thesis, Appendix A.1, with pysindy's ridge and unbiasing steps):

1. Normalised columns: every term ``θ_j`` is divided by its norm ``‖θ_j‖₂ = sqrt(G_jj)``.
   The threshold applies to the coefficients of the normalised terms, ``ξ_j ‖θ_j‖₂``. Since
   ``‖θ_j‖₂ = sqrt(N) · rms(θ_j)``, **λ scales with √N**: the same physical cut-off on a
   coefficient times its term's rms value, ``c``, is ``λ = c · sqrt(N)``; sweep λ accordingly.
2. Start from every term; per target, ridge regression on the active terms,
   ``(G_SS + α I) ξ_S = b_S`` (sklearn's ``ridge_regression``, its Cholesky solver), then
   zero every coefficient with ``|ξ| < λ`` (kept when ``|ξ| >= λ``).
3. Stop when the support no longer changes (or nothing was ever removed); after ``max_iter``
   iterations the status is ``"max_iter"`` (pysindy's ``ConvergenceWarning``).
4. Unbias: ordinary least squares on the final support, ``G_SS ξ_S = b_S``.
5. Coefficients back in the units of the un-normalised terms: ``ξ_j / ‖θ_j‖₂``.

Solving the normal equations squares the condition number that pysindy's least squares on
Θ sees: each fit records ``max_condition`` of its final systems (normalised units); with
``max_condition · 1e-16`` well below the accuracy wanted, the two agree (tests: 1e-8).

LASSO, eq. (2.5), is solved with scikit-learn's scaling,
``(1/(2N)) ‖Ẋ - Θξ‖² + α ‖ξ‖₁`` (so the thesis's λ is ``2 N α``), by coordinate descent on
G (:func:`lasso_gram`), equal to ``sklearn.linear_model.Lasso(fit_intercept=False)``.

Two faces: :func:`fit_gram` / :func:`stlsq_sweep` / :func:`lasso_gram` take a Gram (the
streaming path the pipeline uses), and :class:`GramSTLSQ` is a pysindy optimizer for small
data, a drop-in for ``STLSQ(normalize_columns=True)`` in ``pysindy.SINDy``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Iterable, Iterator, Sequence

import numpy as np
import pysindy as ps
from pysindy.optimizers.base import BaseOptimizer
from scipy import linalg

from tmscal.errors import ConfigError, DataError
from tmscal.progress import Progress, of
from tmscal.results import SolveResult

CHUNK_ROWS = 4096
"""Rows of Θ built at a time: 4096 × 325 terms is 11 MB, which stays in cache between building and multiplying."""

LIBRARY_FIT_ROWS = 1000
"""pysindy libraries learn only their shapes in ``fit``: a small sample fits them."""

_SUPPORT_TOL = 1e-14
"""pysindy's support test after the iterations, ``|ξ| > 1e-14`` in normalised units."""


# -- results ------------------------------------------------------------------------------------


@dataclass(kw_only=True)
class SparseFit(SolveResult):
    """One sparse regression: the :class:`~tmscal.results.SolveResult` fields plus the model.

    Attributes
    ----------
    coef : ndarray, shape (n_targets, n_features)
        Coefficients of the un-normalised library terms.
    support : ndarray of bool, shape (n_targets, n_features)
        The active terms (pysindy's ``ind_``).
    method : str
        ``"stlsq"`` or ``"lasso"``.
    threshold : float or None
        STLSQ's λ (normalised units); None for LASSO.
    alpha : float
        STLSQ's ridge α, or LASSO's l1 weight (scikit-learn scaling).
    n_samples : int
    max_condition : float
        Largest 2-norm condition number of the final normalised systems (NaN if none).
    history : list of ndarray, shape (n_targets, n_features) each
        STLSQ: the least-squares start and the coefficients after each iteration, in the
        units of ``coef`` (pysindy's ``history_``). Empty for LASSO.
    constraints : list of ConstrainedRow or None
        Per target, its refit under contraction constraints (None: an empty equation); empty
        when the fit was not constrained (:mod:`tmscal.identify.sindy.stability`).
    """

    coef: np.ndarray
    support: np.ndarray
    method: str
    threshold: float | None
    alpha: float
    n_samples: int
    max_condition: float = float("nan")
    history: list = field(default_factory=list, repr=False)
    constraints: list = field(default_factory=list, repr=False)

    @property
    def n_active(self) -> int:
        return int(self.support.sum())

    def to_dict(self) -> dict:
        """The scalar fields as plain JSON values (the arrays belong in an artifact)."""
        return {
            "success": self.success,
            "status": self.status,
            "iterations": self.iterations,
            "wall_s": self.wall_s,
            "message": self.message,
            "method": self.method,
            "threshold": self.threshold,
            "alpha": self.alpha,
            "n_samples": self.n_samples,
            "n_active": self.n_active,
            # None when no system was solved (every term thresholded away): JSON has no NaN
            "max_condition": self.max_condition if np.isfinite(self.max_condition) else None,
            **({"constraints": [c.to_dict() if c is not None else None for c in self.constraints]} if self.constraints else {}),
        }


@dataclass
class Gram:
    """The sums a least-squares fit needs, over the samples seen so far.

    Attributes
    ----------
    G : ndarray, shape (n_features, n_features)
        ``ΘᵀΘ``.
    b : ndarray, shape (n_features, n_targets)
        ``ΘᵀẊ``.
    yy : ndarray, shape (n_targets,)
        ``Σ Ẋ²`` per target, for residuals.
    n_samples : int
    """

    G: np.ndarray
    b: np.ndarray
    yy: np.ndarray
    n_samples: int

    def __add__(self, other: "Gram") -> "Gram":
        """The Gram of both sample sets (for example two cases, or two workers' shares)."""
        if self.G.shape != other.G.shape or self.b.shape != other.b.shape:
            raise ValueError(f"Grams of shapes {self.b.shape} and {other.b.shape} cannot be added")
        return Gram(self.G + other.G, self.b + other.b, self.yy + other.yy, self.n_samples + other.n_samples)

    def residual_ss(self, coef: np.ndarray) -> np.ndarray:
        """Sum of squared residuals ``‖Ẋ_i - Θ ξ_i‖²`` per target, shape (n_targets,).

        ``coef`` has shape (n_targets, n_features). Computed from the sums (``yy - 2 ξᵀb +
        ξᵀGξ``), so it loses digits to cancellation when the fit is very close.
        """
        coef = np.atleast_2d(coef)
        return self.yy - 2.0 * np.einsum("ip,pi->i", coef, self.b) + np.einsum("ip,pq,iq->i", coef, self.G, coef)


# -- building the Gram in chunks ---------------------------------------------------------------


def accumulate_gram(chunks: Iterable[tuple[np.ndarray, np.ndarray]]) -> Gram:
    """Sum ``ΘᵀΘ``, ``ΘᵀẊ`` and ``ẊᵀẊ`` over chunks of rows.

    Rows holding NaN (in Θ or Ẋ) are dropped, as pysindy drops NaN samples (for example the
    endpoints a finite difference leaves out); an infinite value is an error.

    Parameters
    ----------
    chunks : iterable of (theta, x_dot)
        ``theta`` shape (n_rows, n_features) and ``x_dot`` shape (n_rows, n_targets) or
        (n_rows,), the same rows of Θ and Ẋ.

    Returns
    -------
    Gram

    Raises
    ------
    DataError
        An infinite library term or derivative (named by sample and column), chunks of
        different widths, or no finite sample at all.
    """
    gram = None
    offset = 0
    for theta, x_dot in chunks:
        theta = np.asarray(theta, dtype=float)
        x_dot = np.asarray(x_dot, dtype=float)
        x_dot = x_dot.reshape(len(x_dot), -1)
        if theta.ndim != 2 or len(theta) != len(x_dot):
            raise DataError(f"chunk at sample {offset}: theta {theta.shape} and x_dot {x_dot.shape} must have equal rows")
        keep = _finite_rows(theta, x_dot, offset)
        offset += len(theta)
        if keep is not None:
            theta, x_dot = theta[keep], x_dot[keep]
        if gram is None:
            p, t = theta.shape[1], x_dot.shape[1]
            gram = Gram(np.zeros((p, p)), np.zeros((p, t)), np.zeros(t), 0)
        elif theta.shape[1] != gram.G.shape[0] or x_dot.shape[1] != gram.b.shape[1]:
            raise DataError(
                f"chunk at sample {offset - len(theta)}: {theta.shape[1]} terms and {x_dot.shape[1]} targets, "
                f"the first chunk had {gram.G.shape[0]} and {gram.b.shape[1]}"
            )
        # one symmetric product of [Θ, Ẋ] gives ΘᵀΘ, ΘᵀẊ and ẊᵀẊ together
        A = np.concatenate((theta, x_dot), axis=1)
        M = A.T @ A
        p = theta.shape[1]
        gram.G += M[:p, :p]
        gram.b += M[:p, p:]
        gram.yy += np.diag(M)[p:]
        gram.n_samples += len(theta)
    if gram is None or gram.n_samples == 0:
        raise DataError("no finite samples to regress on")
    return gram


def polynomial_terms(z: np.ndarray, degree: int = 2, include_bias: bool = True) -> np.ndarray:
    """The terms of ``pysindy.PolynomialLibrary(degree)`` (degree <= 2), in its order, vectorised.

    The order is ``1, z_0 … z_{n-1}, z_0², z_0 z_1, …, z_0 z_{n-1}, z_1², …, z_{n-1}²``
    (scikit-learn's combinations with replacement), so coefficients map 1:1 to pysindy's.

    Parameters
    ----------
    z : ndarray, shape (n_samples, n_inputs)
    degree : {0, 1, 2}
    include_bias : bool

    Returns
    -------
    theta : ndarray, shape (n_samples, n_terms)
        A transposed view of a C-ordered (n_terms, n_samples) array: each term is one
        contiguous row, which makes both the products and ``theta.T @ theta`` fast.
    """
    if degree not in (0, 1, 2):
        raise ConfigError(f"polynomial_terms builds degrees 0 to 2, not {degree}")
    zt = np.ascontiguousarray(np.asarray(z, dtype=float).T)
    n, m = zt.shape
    rows = int(include_bias) + (n if degree >= 1 else 0) + (n * (n + 1) // 2 if degree == 2 else 0)
    out = np.empty((rows, m))
    k = 0
    if include_bias:
        out[0] = 1.0
        k = 1
    if degree >= 1:
        out[k : k + n] = zt
        k += n
    if degree == 2:
        for i in range(n):
            np.multiply(zt[i], zt[i:], out=out[k : k + n - i])
            k += n - i
    return out.T


def theta_chunks(library, z: np.ndarray, chunk_rows: int = CHUNK_ROWS) -> Iterator[np.ndarray]:
    """Rows of the library matrix Θ(z), a chunk at a time.

    The library is fitted on the first :data:`LIBRARY_FIT_ROWS` rows (pysindy libraries only
    learn their input and output widths), then applied chunk by chunk. A plain
    ``PolynomialLibrary`` of degree <= 2 (interactions on, not interaction-only) is built by
    :func:`polynomial_terms`, the same terms in the same order, ten times faster; any other
    library goes through its own ``transform``.

    Parameters
    ----------
    library : pysindy feature library
        Pointwise in time (each row of Θ depends on the same row of z only).
    z : ndarray, shape (n_samples, n_inputs)
        The library's inputs, ``[x, u, d]`` side by side as pysindy's ``SINDy`` stacks
        ``x`` and ``u``.
    chunk_rows : int

    Yields
    ------
    theta : ndarray, shape (<= chunk_rows, n_terms)
    """
    z = np.asarray(z, dtype=float)
    if z.ndim != 2 or len(z) == 0:
        raise DataError(f"library inputs must be a non-empty (n_samples, n_inputs) array, got shape {z.shape}")
    library.fit(z[:LIBRARY_FIT_ROWS])
    fast = _plain_polynomial(library)
    for start in range(0, len(z), chunk_rows):
        zc = z[start : start + chunk_rows]
        if fast:
            yield polynomial_terms(zc, library.degree, library.include_bias)
        else:
            yield np.asarray(library.transform(zc))


def gram_from_library(
    library, z: np.ndarray, x_dot: np.ndarray, chunk_rows: int = CHUNK_ROWS, progress: Progress | None = None
) -> Gram:
    """The Gram of ``Θ(z)`` and ``x_dot``, building Θ a chunk at a time (never all of it).

    Parameters
    ----------
    library : pysindy feature library
        See :func:`theta_chunks`; it is fitted here.
    z : ndarray, shape (n_samples, n_inputs)
    x_dot : ndarray, shape (n_samples, n_targets)
    chunk_rows : int
    progress : Progress, optional
        One task, advanced per chunk.

    Returns
    -------
    Gram
    """
    z = np.asarray(z, dtype=float)
    x_dot = np.asarray(x_dot, dtype=float)
    if len(z) != len(x_dot):
        raise DataError(f"library inputs have {len(z)} rows but the derivatives {len(x_dot)}")
    n_chunks = -(-len(z) // chunk_rows)
    with of(progress).task("Gram matrix", total=n_chunks) as advance:

        def pairs():
            for k, theta in enumerate(theta_chunks(library, z, chunk_rows)):
                yield theta, x_dot[k * chunk_rows : (k + 1) * chunk_rows]
                advance(1)

        return accumulate_gram(pairs())


# -- STLSQ --------------------------------------------------------------------------------------


def fit_gram(
    G: np.ndarray,
    b: np.ndarray,
    n_samples: int,
    threshold: float,
    alpha: float = 0.05,
    *,
    max_iter: int = 20,
    normalize_columns: bool = True,
    unbias: bool = True,
) -> SparseFit:
    """STLSQ from the Gram: pysindy's ``STLSQ(threshold, alpha, max_iter, normalize_columns)``.

    Parameters
    ----------
    G : ndarray, shape (n_features, n_features)
        ``ΘᵀΘ``.
    b : ndarray, shape (n_features, n_targets) or (n_features,)
        ``ΘᵀẊ``.
    n_samples : int
        Rows summed into G (recorded; λ's √N scaling, see the module notes).
    threshold : float
        λ, on the normalised coefficients when ``normalize_columns``.
    alpha : float
        Ridge weight of the iterations (pysindy's default 0.05).
    max_iter : int
    normalize_columns : bool
    unbias : bool
        Refit the final support by ordinary least squares (pysindy's default).

    Returns
    -------
    SparseFit
        ``status`` ``"converged"`` or ``"max_iter"``.
    """
    return stlsq_sweep(
        G, b, n_samples, [threshold], alpha, max_iter=max_iter, normalize_columns=normalize_columns, unbias=unbias
    )[0]


def stlsq_sweep(
    G: np.ndarray,
    b: np.ndarray,
    n_samples: int,
    thresholds: Sequence[float],
    alpha: float = 0.05,
    *,
    max_iter: int = 20,
    normalize_columns: bool = True,
    unbias: bool = True,
) -> list[SparseFit]:
    """:func:`fit_gram` for each λ of ``thresholds`` on one Gram (normalised once).

    Returns
    -------
    list of SparseFit
        One per threshold, in order; ``wall_s`` of each includes the shared preparation.
    """
    t0 = time.perf_counter()
    _check_stlsq_params(thresholds, alpha, max_iter)
    norms, Gn, bn = _normalised(G, b, normalize_columns)
    coef0 = np.linalg.lstsq(Gn, bn, rcond=None)[0].T
    prep_s = time.perf_counter() - t0
    fits = []
    for threshold in thresholds:
        t1 = time.perf_counter()
        coef, history, status, iterations, message = _stlsq(Gn, bn, threshold, alpha, max_iter, coef0)
        support = np.abs(coef) > _SUPPORT_TOL
        max_cond = float("nan")
        if unbias:
            coef, max_cond = _least_squares_on_support(Gn, bn, support)
        fits.append(
            SparseFit(
                success=status == "converged",
                status=status,
                iterations=iterations,
                wall_s=prep_s + time.perf_counter() - t1,
                message=message,
                coef=coef / norms,
                support=support,
                method="stlsq",
                threshold=float(threshold),
                alpha=float(alpha),
                n_samples=int(n_samples),
                max_condition=max_cond,
                history=[h / norms for h in history],
            )
        )
    return fits


def _stlsq(Gn, bn, threshold, alpha, max_iter, coef0):
    """pysindy ``STLSQ._reduce`` on a normalised Gram.

    Returns ``(coef (n_targets, n_features), history, status, iterations, message)`` in
    normalised units, before unbiasing.
    """
    n_features, n_targets = bn.shape
    ind = np.ones((n_targets, n_features), dtype=bool)
    n_selected = ind.sum()
    history = [coef0]
    coef = np.zeros((n_targets, n_features))
    status, message = "max_iter", f"the support still changed after {max_iter} iterations"
    for k in range(max_iter):
        if not ind.any():
            coef = np.zeros((n_targets, n_features))
            status, message = "converged", f"threshold {threshold} eliminated every term"
            break
        coef = np.zeros((n_targets, n_features))
        for cols, targets in _support_groups(ind):
            c = np.zeros((len(targets), n_features))
            c[:, cols] = _solve_spd(Gn[np.ix_(cols, cols)], bn[np.ix_(cols, targets)], alpha).T
            big = np.abs(c) >= threshold
            c[~big] = 0.0
            coef[targets] = c
            ind[targets] = big
        history.append(coef)
        if ind.sum() == n_selected or _same_support(history[-1], history[-2]):
            status, message = "converged", f"support fixed after {k + 1} iterations"
            break
    return coef, history, status, len(history) - 1, message


def _support_groups(ind: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """``(columns, targets)`` per distinct nonempty support: one factorisation serves them all."""
    groups: dict[bytes, list[int]] = {}
    for i, row in enumerate(ind):
        if row.any():
            groups.setdefault(row.tobytes(), []).append(i)
    for targets in groups.values():
        yield np.flatnonzero(ind[targets[0]]), np.array(targets)


def _same_support(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.array_equal(a != 0, b != 0))


def _solve_spd(A: np.ndarray, B: np.ndarray, alpha: float = 0.0) -> np.ndarray:
    """Solve ``(A + alpha I) X = B`` for a symmetric positive semi-definite A.

    Cholesky, as scikit-learn's ridge; if that fails (singular A, alpha 0), the minimum-norm
    solution from the eigendecomposition, as a least-squares solver would give.
    """
    A = A + alpha * np.eye(len(A)) if alpha else A
    try:
        # cho_factor/cho_solve, not solve(assume_a="pos"): the same factorisation, without
        # solve's condition estimate, which is slow on small systems with threaded BLAS
        return linalg.cho_solve(linalg.cho_factor(A, check_finite=False), B, check_finite=False)
    except linalg.LinAlgError:
        w, V = linalg.eigh(A)
        keep = w > len(A) * np.finfo(float).eps * max(w.max(), 0.0)
        inv = np.zeros_like(w)
        inv[keep] = 1.0 / w[keep]
        return V @ (inv[:, None] * (V.T @ B))


def _least_squares_on_support(Gn, bn, support):
    """Ordinary least squares of each target on its support; ``(coef, max condition)``."""
    coef = np.zeros(support.shape)
    max_cond = float("nan")
    for cols, targets in _support_groups(support):
        A = Gn[np.ix_(cols, cols)]
        coef[np.ix_(targets, cols)] = _solve_spd(A, bn[np.ix_(cols, targets)]).T
        max_cond = np.nanmax([max_cond, np.linalg.cond(A)])
    return coef, float(max_cond)


def _check_stlsq_params(thresholds, alpha, max_iter):
    if len(thresholds) == 0:
        raise ConfigError("no threshold to fit")
    if any(not np.isfinite(t) or t < 0 for t in thresholds):
        raise ConfigError(f"STLSQ thresholds must be finite and >= 0, got {list(thresholds)}")
    if not np.isfinite(alpha) or alpha < 0:
        raise ConfigError(f"STLSQ ridge alpha must be finite and >= 0, got {alpha}")
    if max_iter < 1:
        raise ConfigError(f"max_iter must be >= 1, got {max_iter}")


def _normalised(G, b, normalize_columns):
    """``(norms, G / (norms normsᵀ), b / norms)``; norms are 1 without normalisation."""
    G = np.asarray(G, dtype=float)
    b = np.asarray(b, dtype=float)
    b = b.reshape(len(b), -1)
    p = G.shape[0]
    if G.shape != (p, p) or b.shape[0] != p:
        raise ValueError(f"G {G.shape} must be square and b {b.shape} have one row per library term")
    if not (np.isfinite(G).all() and np.isfinite(b).all()):
        raise DataError("the Gram matrix holds non-finite sums")
    if not normalize_columns:
        return np.ones(p), G, b
    sq = np.diag(G).copy()
    zero = np.flatnonzero(sq <= 0.0)
    if len(zero):
        raise DataError(
            f"library term(s) {zero.tolist()} are zero on every sample; a normalised regression "
            "divides each term by its norm: drop them from the library"
        )
    norms = np.sqrt(sq)
    return norms, G / np.outer(norms, norms), b / norms[:, None]


# -- LASSO --------------------------------------------------------------------------------------


def lasso_gram(
    G: np.ndarray,
    b: np.ndarray,
    n_samples: int,
    alpha: float,
    *,
    normalize_columns: bool = True,
    max_iter: int = 10_000,
    tol: float = 1e-10,
    unbias: bool = False,
) -> SparseFit:
    """LASSO, eq. (2.5), by coordinate descent on the Gram.

    Minimises, per target, scikit-learn's ``(1/(2N)) ‖Ẋ - Θξ‖² + alpha ‖ξ‖₁`` (on the
    normalised terms when ``normalize_columns``), the objective of
    ``sklearn.linear_model.Lasso(alpha, fit_intercept=False)``; the thesis's λ is ``2 N alpha``.

    Parameters
    ----------
    G, b, n_samples
        As for :func:`fit_gram`; here N matters.
    alpha : float
        l1 weight, >= 0.
    normalize_columns : bool
    max_iter : int
        Sweeps over all coordinates.
    tol : float
        Converged when a whole sweep changes no coefficient by more than
        ``tol * max |ξ|`` (normalised units).
    unbias : bool
        Refit the support by ordinary least squares (removes the l1 shrinkage).

    Returns
    -------
    SparseFit
        ``status`` ``"converged"`` or ``"max_iter"``; ``iterations`` counts sweeps.
    """
    t0 = time.perf_counter()
    if not np.isfinite(alpha) or alpha < 0:
        raise ConfigError(f"LASSO alpha must be finite and >= 0, got {alpha}")
    if max_iter < 1 or not tol > 0:
        raise ConfigError(f"LASSO needs max_iter >= 1 and tol > 0, got {max_iter} and {tol}")
    norms, Gn, bn = _normalised(G, b, normalize_columns)
    p, n_targets = bn.shape
    l1 = alpha * n_samples
    diag = np.diag(Gn).copy()
    W = np.zeros((p, n_targets))
    Q = np.zeros((p, n_targets))  # Gn @ W, kept up to date coordinate by coordinate
    status, message = "max_iter", f"coefficients still changed by more than tol after {max_iter} sweeps"
    for sweep in range(1, max_iter + 1):
        step = 0.0
        for j in np.flatnonzero(diag > 0):
            rho = bn[j] - Q[j] + diag[j] * W[j]
            new = np.sign(rho) * np.maximum(np.abs(rho) - l1, 0.0) / diag[j]
            delta = new - W[j]
            if delta.any():
                Q += np.outer(Gn[:, j], delta)
                W[j] = new
                step = max(step, np.abs(delta).max())
        w_max = np.abs(W).max()
        if w_max == 0.0 or step <= tol * w_max:
            status, message = "converged", f"coordinate descent converged in {sweep} sweeps"
            break
    coef = W.T
    support = np.abs(coef) > _SUPPORT_TOL
    max_cond = float("nan")
    if unbias:
        coef, max_cond = _least_squares_on_support(Gn, bn, support)
    return SparseFit(
        success=status == "converged",
        status=status,
        iterations=sweep,
        wall_s=time.perf_counter() - t0,
        message=message,
        coef=coef / norms,
        support=support,
        method="lasso",
        threshold=None,
        alpha=float(alpha),
        n_samples=int(n_samples),
        max_condition=max_cond,
    )


# -- the pysindy optimizer ----------------------------------------------------------------------


class GramSTLSQ(BaseOptimizer):
    """pysindy's STLSQ computed through the Gram matrix, for ``pysindy.SINDy(optimizer=...)``.

    The same model as ``pysindy.STLSQ(threshold, alpha, max_iter, normalize_columns=...,
    unbias=...)`` (same support, coefficients to 1e-8 relative in the tests): pysindy's
    ``BaseOptimizer.fit`` prepares and normalises the data, then the iterations and the
    unbiasing run on ``ΘᵀΘ`` (:func:`fit_gram`'s algorithm). For small data; the pipeline's
    large fits use :func:`gram_from_library` and :func:`fit_gram`, which never hold Θ.

    Note the default ``normalize_columns=True`` (pysindy's STLSQ defaults to False): the
    threshold is then in normalised units and scales with √N (module notes).

    Parameters
    ----------
    threshold : float
    alpha : float
    max_iter : int
    normalize_columns : bool
    unbias : bool
    copy_X : bool

    Attributes
    ----------
    coef_ : ndarray, shape (n_targets, n_features)
    ind_ : ndarray of bool, shape (n_targets, n_features)
    history_ : list of ndarray
    iters : int
        STLSQ iterations run.
    result_ : SparseFit
        Status, iterations, wall time (of the whole fit) and condition of the final systems.
    """

    def __init__(self, threshold=0.1, alpha=0.05, max_iter=20, normalize_columns=True, unbias=True, copy_X=True):
        super().__init__(max_iter=max_iter, normalize_columns=normalize_columns, copy_X=copy_X, unbias=unbias)
        self.threshold = threshold
        self.alpha = alpha

    def fit(self, x_, y, sample_weight=None, **reduce_kws):
        """Fit on ``x_`` (n_samples, n_features) and ``y`` (n_samples, n_targets); returns self."""
        t0 = time.perf_counter()
        _check_stlsq_params([self.threshold], self.alpha, self.max_iter)
        self._max_condition = float("nan")
        super().fit(x_, y, sample_weight=sample_weight, **reduce_kws)
        self.result_ = SparseFit(
            success=self._status == "converged",
            status=self._status,
            iterations=self.iters,
            wall_s=time.perf_counter() - t0,
            message=self._message,
            coef=self.coef_,
            support=self.ind_,
            method="stlsq",
            threshold=float(self.threshold),
            alpha=float(self.alpha),
            n_samples=int(self._n_samples),
            max_condition=self._max_condition,
            history=self.history_,
        )
        return self

    def _reduce(self, x, y):
        # x arrives normalised (and weighted) from BaseOptimizer.fit, self.coef_ holds its
        # least-squares start.
        self._G, self._b, self._n_samples = x.T @ x, x.T @ y, len(x)
        coef, history, self._status, self.iters, self._message = _stlsq(
            self._G, self._b, self.threshold, self.alpha, self.max_iter, self.coef_
        )
        self.history_.extend(history[1:])
        self.coef_ = coef

    def _unbias(self, x, y):
        self.coef_, self._max_condition = _least_squares_on_support(self._G, self._b, self.ind_)


# -- helpers ------------------------------------------------------------------------------------


def _finite_rows(theta: np.ndarray, x_dot: np.ndarray, offset: int) -> np.ndarray | None:
    """Rows to keep (None: all); DataError on an infinite value."""
    if np.isfinite(theta.sum()) and np.isfinite(x_dot.sum()):  # one reduction instead of a mask
        return None
    ok_t, ok_y = np.isfinite(theta), np.isfinite(x_dot)
    if ok_t.all() and ok_y.all():
        return None
    for name, a, ok in (("library term", theta, ok_t), ("derivative", x_dot, ok_y)):
        inf = ~ok & ~np.isnan(a)
        if inf.any():
            r, c = np.argwhere(inf)[0]
            raise DataError(f"sample {offset + r}: {name} {c} is {a[r, c]} (an inverse of zero?)")
    return ok_t.all(axis=1) & ok_y.all(axis=1)


def _plain_polynomial(library) -> bool:
    return (
        type(library) is ps.PolynomialLibrary
        and library.degree <= 2
        and library.include_interaction
        and not library.interaction_only
    )
