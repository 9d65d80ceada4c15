"""The generalized regression neural network (GRNN) of the seed's eq. (S15), as a scikit-learn regressor.

A GRNN (Specht 1991) is the Nadaraya–Watson kernel regressor with a Gaussian kernel: the
prediction at ``E`` is the average of the training targets weighted by
``exp(−Σ_k (E_k − E_ik)² / (2σ_k²))``. Inputs are standardised (mean 0, standard deviation 1
on the training data), so ``σ`` is in standard deviations of each input. With one ``σ`` for
every input this is (S15) exactly (the seed's Table S2 uses ``σ = 0.13``); with one ``σ_k`` per
input dimension the kernel is anisotropic, so an input that hardly moves the targets gets a
wide kernel instead of diluting the distances.

``σ`` is chosen by leave-one-out (LOO) on the data given to :meth:`GRNNRegressor.fit`: the
LOO prediction of point ``i`` is the same weighted average with the weight of ``i`` itself
removed, so every LOO residual comes from one kernel matrix with its diagonal set to zero, not
from ``n`` refits. The LOO mean squared error (each output scaled by its standard deviation)
is minimised over ``log σ`` by L-BFGS-B with its analytic gradient, started from the best
single ``σ`` of a coarse scan. Weights are computed with each row's largest weight scaled to
one, so a query far from every training point gets its nearest points' average, never 0/0.

Multi-output: the targets share the kernel (one weight matrix for all outputs), or with
``per_output=True`` each output gets its own ``σ`` vector chosen on its own LOO error.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize, minimize_scalar
from sklearn.base import BaseEstimator, RegressorMixin
from threadpoolctl import threadpool_limits
from sklearn.utils.validation import check_is_fitted, validate_data

SELECT = ("none", "one", "per_dimension")
CHUNK = 2048
"""Query rows evaluated at once (bounds the memory of a weight matrix to CHUNK × n_train)."""
LOO_BLOCK = 4_000_000
"""Kernel entries the LOO search holds at once (32 MB): one block for up to 2000 points, row
blocks beyond, so the search's memory stays bounded for large datasets."""


def _sq_dists(Za: np.ndarray, Zb: np.ndarray, k: int) -> np.ndarray:
    """``(Za[:, k] − Zb[:, k])²`` for every pair, shape (n_a, n_b)."""
    return (Za[:, k, None] - Zb[None, :, k]) ** 2


def _exponent(Za: np.ndarray, Zb: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """``A_ij = Σ_k (Za_ik − Zb_jk)² / (2σ_k²)``, shape (n_a, n_b)."""
    A = np.zeros((Za.shape[0], Zb.shape[0]))
    for k in range(Za.shape[1]):
        A += _sq_dists(Za, Zb, k) * (0.5 / sigma[k] ** 2)
    return A


def _weights(A: np.ndarray) -> np.ndarray:
    """Kernel weights ``exp(−A)`` with each row's largest scaled to 1 (the ratio is unchanged)."""
    return np.exp(-(A - A.min(axis=1, keepdims=True)))


def nadaraya_watson(Zq: np.ndarray, Z: np.ndarray, Y: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """GRNN predictions at standardised queries ``Zq`` (m, d) from centres ``Z`` (n, d), targets ``Y`` (n, o)."""
    out = np.empty((Zq.shape[0], Y.shape[1]))
    for a in range(0, Zq.shape[0], CHUNK):
        W = _weights(_exponent(Zq[a : a + CHUNK], Z, sigma))
        out[a : a + CHUNK] = (W @ Y) / W.sum(axis=1, keepdims=True)
    return out


def loo_predictions(Z: np.ndarray, Y: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Leave-one-out predictions, shape (n, o): point ``i`` predicted from the others (one kernel matrix,
    its diagonal removed; in blocks of rows)."""
    n = Z.shape[0]
    out = np.empty((n, Y.shape[1]))
    for a in range(0, n, CHUNK):
        A = _exponent(Z[a : a + CHUNK], Z, sigma)
        A[np.arange(A.shape[0]), np.arange(a, a + A.shape[0])] = np.inf
        W = _weights(A)
        out[a : a + CHUNK] = (W @ Y) / W.sum(axis=1, keepdims=True)
    return out


class LooProblem:
    """The LOO error of a GRNN on fixed data as a function of ``log σ``, with its gradient.

    Parameters
    ----------
    Z : ndarray, shape (n, d)
        Standardised inputs.
    Y : ndarray, shape (n, o)
    y_scale : ndarray, shape (o,), optional
        Each output's scale (default its standard deviation; 1 for a constant output).

    The exponent matrix comes from one matrix product, ``A_ij = a_i + a_j − 2·(Z·c)·Zᵀ`` with
    ``c_k = 1/(2σ_k²)`` and ``a_i = Σ_k c_k·z_ik²``, and the gradient from another, so no
    ``n × n × d`` array of differences is ever formed and each evaluation passes over the
    ``n × n`` kernel a handful of times.
    """

    def __init__(self, Z: np.ndarray, Y: np.ndarray, y_scale: np.ndarray | None = None):
        self.Z, self.Y = np.asarray(Z, dtype=float), np.asarray(Y, dtype=float)
        if y_scale is None:
            y_scale = self.Y.std(axis=0)
            y_scale = np.where(y_scale > 0, y_scale, 1.0)
        self.y_scale = np.asarray(y_scale, dtype=float)
        self.Z2 = self.Z**2
        self.evaluations = 0

    def __call__(self, log_sigma: np.ndarray, shared: bool = False):
        """LOO mean squared error of the scaled targets, and its gradient in ``log σ``.

        ``log_sigma`` has shape (d,), or (1,) with ``shared`` (one σ for every input; the
        gradient is then the sum over inputs).
        """
        self.evaluations += 1
        Z, Z2, Y = self.Z, self.Z2, self.Y
        n, d = Z.shape
        o = Y.shape[1]
        sigma = np.exp(np.broadcast_to(np.asarray(log_sigma, dtype=float), (d,)))
        c = 0.5 / sigma**2
        a = Z2 @ c
        one = np.ones((n, 1))
        left, right = np.hstack([-2.0 * Z * c, a[:, None], one]), np.hstack([Z, one, a[:, None]])
        Z1 = np.hstack([one, Z])
        V = np.zeros((n, (o + 1) * (d + 1)))
        sq = 0.0
        rows = max(1, LOO_BLOCK // n)
        for r0 in range(0, n, rows):  # blocks of rows bound the memory to LOO_BLOCK values
            r1 = min(n, r0 + rows)
            # A_ij = a_i + a_j − 2 Σ_k c_k z_ik z_jk as one product of augmented matrices
            A = left[r0:r1] @ right.T
            A[np.arange(r1 - r0), np.arange(r0, r1)] = np.inf  # leave each point out of its own prediction
            A -= A.min(axis=1, keepdims=True)
            W = np.exp(-A, out=A)
            s = W.sum(axis=1)
            P = (W @ Y) / s[:, None]
            R = (P - Y[r0:r1]) / self.y_scale
            sq += float(np.sum(R**2))
            # dL/dlog σ_k = 2/(n·o·σ_k²) Σ_ij G_ij D_ijk with D_ijk = (z_ik − z_jk)² and
            # G_ij = W_ij Σ_o α_io (y_jo − P_io), α = R / (y_scale·s). The rows of G sum to zero, so
            # Σ_ij G_ij D_ijk = Σ_j (Σ_i G_ij) z_jk² − 2 Σ_ij G_ij z_ik z_jk, and both sums come from
            # H = Gᵀ·[1, Z] = Σ_o y_o ∘ Wᵀ(α_o·[1, Z]) − Wᵀ(β·[1, Z]) with β_i = Σ_o α_io P_io.
            alpha = R / self.y_scale / s[:, None]
            beta = np.sum(alpha * P, axis=1)
            Zb = Z1[r0:r1]
            V += W.T @ np.hstack([alpha[:, [j]] * Zb for j in range(o)] + [beta[:, None] * Zb])
        loss = sq / (n * o)
        H = -V[:, o * (d + 1):]
        for j in range(o):
            H += Y[:, [j]] * V[:, j * (d + 1):(j + 1) * (d + 1)]
        gD = H[:, 0] @ Z2 - 2.0 * np.sum(Z * H[:, 1:], axis=0)
        grad = gD / sigma**2 * (2.0 / (n * o))
        return loss, (np.array([grad.sum()]) if shared else grad)


def loo_loss(log_sigma: np.ndarray, Z: np.ndarray, Y: np.ndarray, y_scale: np.ndarray, shared: bool = False):
    """:class:`LooProblem` evaluated once (for tests and one-off use)."""
    return LooProblem(Z, Y, y_scale)(log_sigma, shared)


def select_sigma(Z: np.ndarray, Y: np.ndarray, select: str, bounds=(1e-3, 1e3), max_iter: int = 200, tol: float = 1e-9,
                 start: np.ndarray | None = None):
    """The σ (shape (d,)) minimising the LOO error, and what the search did.

    ``"one"``: a scan of 19 values of ``log σ`` over ``bounds``, then a bounded Brent search
    around the best; ``"per_dimension"``: from that single σ, L-BFGS-B on ``log σ_k`` with the
    analytic gradient, each within ``bounds``. With ``start`` (σ per dimension, from a search
    of related data such as the same points' shared kernel), L-BFGS-B starts there and the scan is
    skipped.

    Returns
    -------
    sigma : ndarray, shape (d,)
    info : dict
        ``loo_mse`` (scaled), ``loo_mse_one`` and ``sigma_one`` (the best single σ; None when
        started from ``start``), ``loo_mse_start``, ``n_evaluations``, ``status`` (``"ok"`` or the
        optimiser's message), ``iterations``, and the coarse scan ``scan_sigma`` / ``scan_loo_mse``.
    """
    d = Z.shape[1]
    problem = LooProblem(Z, Y)
    lo, hi = np.log(bounds[0]), np.log(bounds[1])
    if start is not None and select == "per_dimension":
        x0 = np.clip(np.log(np.broadcast_to(np.asarray(start, dtype=float), (d,))), lo, hi)
        loss0 = problem(x0)[0]
        info = {"loo_mse_one": None, "sigma_one": None, "loo_mse_start": float(loss0), "iterations": 0}
    else:
        def one(ls):
            return problem(np.array([ls]), shared=True)[0]

        grid = np.linspace(lo, hi, 19)
        values = [one(g) for g in grid]
        i = int(np.argmin(values))
        a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        res1 = minimize_scalar(one, bounds=(a, b), method="bounded", options={"xatol": 1e-4})
        ls1 = float(res1.x) if res1.fun <= values[i] else float(grid[i])
        loss0 = min(float(res1.fun), float(values[i]))
        x0 = np.full(d, ls1)
        info = {"loo_mse_one": loss0, "sigma_one": float(np.exp(ls1)), "loo_mse_start": loss0, "iterations": int(res1.nfev),
                "scan_sigma": np.exp(grid).tolist(), "scan_loo_mse": [float(v) for v in values]}
        if select == "one":
            info.update(loo_mse=loss0, n_evaluations=problem.evaluations, status="ok")
            return np.exp(x0), info
    res = minimize(problem, x0, jac=True, method="L-BFGS-B", bounds=[(lo, hi)] * d,
                   options={"maxiter": max_iter, "ftol": tol, "gtol": 1e-10})
    ls = res.x if res.fun <= loss0 else x0
    info.update(loo_mse=float(min(res.fun, loss0)), n_evaluations=problem.evaluations, iterations=int(res.nit),
                status="ok" if res.success else str(res.message))
    return np.exp(ls), info


class GRNNRegressor(RegressorMixin, BaseEstimator):
    """GRNN (Nadaraya–Watson with a Gaussian kernel) on standardised inputs; eq. (S15).

    Parameters
    ----------
    sigma : float or array_like of shape (n_features,)
        The smoothing parameter in standard deviations of each input: used as given with
        ``select="none"``, and where the LOO search cannot run (fewer than 3 samples).
    select : {"per_dimension", "one", "none"}
        Choose σ by leave-one-out on the fitting data: one σ per input dimension, one σ for
        all, or none (use ``sigma``).
    per_output : bool
        With several outputs, choose a σ (vector) per output on its own LOO error instead of
        one for all outputs.
    sigma_bounds : (float, float)
        Search bounds of each σ.
    max_iter : int
        L-BFGS-B iterations of the per-dimension search.
    loo_points : int, optional
        Choose σ on at most this many of the fitting points (a subsample drawn with
        ``random_state``); every point stays a centre. The search costs ``n²`` per evaluation.
    random_state : int
        Seeds that subsample.

    Attributes
    ----------
    mean_, scale_ : ndarray, shape (n_features,)
        The standardisation (a constant input gets scale 1).
    centres_ : ndarray, shape (n_samples, n_features)
        Standardised training inputs.
    targets_ : ndarray, shape (n_samples, n_outputs)
    sigma_ : ndarray, shape (n_outputs or 1, n_features)
        σ per (output,) input; one row when the outputs share the kernel.
    selection_ : list of dict
        The LOO search per row of ``sigma_`` (empty with ``select="none"``).
    select_s_ : float
        Wall time of the σ search, s.
    n_loo_ : int
        Points the σ search ran on (all of them unless ``loo_points`` is smaller).
    n_iter_ : int
        Most search iterations of any row of ``sigma_`` (0 without a search).
    n_features_in_ : int
    """

    def __init__(self, sigma=0.13, select="per_dimension", per_output=False, sigma_bounds=(1e-3, 1e3), max_iter=200,
                 loo_points=None, random_state=0):
        self.sigma = sigma
        self.select = select
        self.per_output = per_output
        self.sigma_bounds = sigma_bounds
        self.max_iter = max_iter
        self.loo_points = loo_points
        self.random_state = random_state

    def __sklearn_tags__(self):
        tags = super().__sklearn_tags__()
        tags.target_tags.multi_output = True
        tags.target_tags.single_output = True
        return tags

    def fit(self, X, y):
        """Standardise ``X`` (n, d), store the data, choose σ by LOO (``select``); returns self."""
        if self.select not in SELECT:
            raise ValueError(f"select must be one of {SELECT}, got {self.select!r}")
        lo, hi = self.sigma_bounds
        if not 0 < lo < hi:
            raise ValueError(f"sigma_bounds must be 0 < low < high, got {self.sigma_bounds!r}")
        X, y = validate_data(self, X, y, multi_output=True, y_numeric=True, dtype=np.float64)
        self._y_ndim = y.ndim
        Y = y.reshape(-1, 1) if y.ndim == 1 else y
        d = X.shape[1]
        sigma0 = np.broadcast_to(np.asarray(self.sigma, dtype=float), (d,)).copy()
        if np.any(~np.isfinite(sigma0)) or np.any(sigma0 <= 0):
            raise ValueError(f"sigma must be positive and finite, got {self.sigma!r}")
        self.mean_ = X.mean(axis=0)
        scale = X.std(axis=0)
        self.scale_ = np.where(scale > 0, scale, 1.0)
        self.centres_ = (X - self.mean_) / self.scale_
        if self.loo_points is not None and (isinstance(self.loo_points, bool) or int(self.loo_points) < 3):
            raise ValueError(f"loo_points must be a whole number >= 3 or None, got {self.loo_points!r}")
        search = np.arange(X.shape[0])
        if self.loo_points is not None and X.shape[0] > self.loo_points:
            search = np.sort(np.random.default_rng(self.random_state).choice(X.shape[0], int(self.loo_points), replace=False))
        self.n_loo_ = int(search.size)
        self.targets_ = Y.astype(float)
        t0 = time.perf_counter()
        self.selection_ = []
        groups = [slice(j, j + 1) for j in range(Y.shape[1])] if self.per_output and Y.shape[1] > 1 else [slice(None)]
        rows, start = [], None
        with threadpool_limits(1, user_api="blas"):  # small products: threads only contend
            if self.per_output and len(groups) > 1 and self.select == "per_dimension" and X.shape[0] >= 3:
                # every output's search starts from the shared kernel's σ (one scan instead of one per output)
                start, _ = select_sigma(self.centres_[search], self.targets_[search], self.select, self.sigma_bounds, self.max_iter)
            for g in groups:
                if self.select == "none" or X.shape[0] < 3:
                    rows.append(sigma0)
                    continue
                s, info = select_sigma(self.centres_[search], self.targets_[search][:, g], self.select, self.sigma_bounds, self.max_iter,
                                       start=start)
                rows.append(s)
                self.selection_.append(info)
        self.sigma_ = np.vstack(rows)
        self.n_iter_ = max((int(i["iterations"]) for i in self.selection_), default=0)
        self.select_s_ = time.perf_counter() - t0
        return self

    def _standardise(self, X) -> np.ndarray:
        X = validate_data(self, X, reset=False, dtype=np.float64)
        return (X - self.mean_) / self.scale_

    def predict(self, X):
        """Predictions at ``X`` (m, d): shape (m,) for a 1-D target, else (m, n_outputs)."""
        check_is_fitted(self, "sigma_")
        out = self._predict_standardised(self._standardise(X))
        return out[:, 0] if self._y_ndim == 1 else out

    def _predict_standardised(self, Zq: np.ndarray) -> np.ndarray:
        if self.sigma_.shape[0] == 1:
            return nadaraya_watson(Zq, self.centres_, self.targets_, self.sigma_[0])
        return np.column_stack([nadaraya_watson(Zq, self.centres_, self.targets_[:, [j]], s)[:, 0]
                                for j, s in enumerate(self.sigma_)])

    def loo_predict(self) -> np.ndarray:
        """Leave-one-out predictions on the fitting data at the chosen σ, shape (n_samples, n_outputs)."""
        check_is_fitted(self, "sigma_")
        if self.sigma_.shape[0] == 1:
            return loo_predictions(self.centres_, self.targets_, self.sigma_[0])
        return np.column_stack([loo_predictions(self.centres_, self.targets_[:, [j]], s)[:, 0]
                                for j, s in enumerate(self.sigma_)])

    def sigma_raw(self) -> np.ndarray:
        """σ in the inputs' own units (``σ·scale``), shape of ``sigma_``."""
        check_is_fitted(self, "sigma_")
        return self.sigma_ * self.scale_
