"""The peer of the own-recordings benchmark: a plain numpy/scipy linear output-error model.

``x[k+1] = A x[k] + B w[k] + c`` (``x`` the measured states, ``w`` the inputs and
disturbances), started from the one-step least-squares (ARX) fit and fitted by
:func:`scipy.optimize.least_squares` on the free-run error over the whole fitting part, then
free-run over the test part from its first measured state. This is what an engineer writes by
hand in an afternoon; the template must match it without being told how.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares


def _simulate(theta, x0, W, n_x):
    n_w = W.shape[1]
    A = theta[: n_x * n_x].reshape(n_x, n_x)
    B = theta[n_x * n_x : n_x * (n_x + n_w)].reshape(n_x, n_w)
    c = theta[n_x * (n_x + n_w) :]
    X = np.empty((len(W), n_x))
    x = np.asarray(x0, float)
    for k in range(len(W)):
        X[k] = x
        x = A @ x + B @ W[k] + c
        if not np.all(np.isfinite(x)) or np.abs(x).max() > 1e8:
            X[k + 1 :] = 1e8
            break
    return X


def fit(X: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Fit on one contiguous record (states X (n, n_x), inputs W (n, n_w)); returns θ."""
    n_x = X.shape[1]
    Z = np.hstack([X[:-1], W[:-1], np.ones((len(X) - 1, 1))])
    sol = np.linalg.lstsq(Z, X[1:], rcond=None)[0]  # (n_x + n_w + 1, n_x)
    theta0 = np.concatenate([sol[:n_x].T.ravel(), sol[n_x:-1].T.ravel(), sol[-1]])
    scale = X.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)

    def resid(th):
        return ((_simulate(th, X[0], W, n_x) - X) / scale).ravel()

    return least_squares(resid, theta0, method="trf", x_scale="jac", max_nfev=200).x


def free_run_rmse(theta: np.ndarray, X: np.ndarray, W: np.ndarray) -> np.ndarray:
    """Per-state free-run RMSE over a record, started from its first measured state."""
    sim = _simulate(theta, X[0], W, X.shape[1])
    return np.sqrt(np.mean((sim - X) ** 2, axis=0))


def fit_and_test(X: np.ndarray, W: np.ndarray, fit_fraction: float = 0.7) -> np.ndarray:
    """Fit on the leading ``fit_fraction`` of one recording, test RMSE per state on the rest."""
    a = int(round(fit_fraction * len(X)))
    theta = fit(X[:a], W[:a])
    return free_run_rmse(theta, X[a:], W[a:])
