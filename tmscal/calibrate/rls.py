"""Recursive least squares for a linear parametric model ``z_k = φ_kᵀ θ + e_k`` (eqs. 44-45).

The recalibration of §VI writes the engine's heat-rejection coefficients ``a1..a3`` as the
parameters of such a model, with regressors built from closed-loop logs; this module is only the
estimator. With forgetting factor ``λ`` (1: none) and initial covariance ``P_0``::

    K_k = P_{k-1} φ_k / (λ + φ_kᵀ P_{k-1} φ_k)
    θ_k = θ_{k-1} + K_k (z_k - φ_kᵀ θ_{k-1})
    P_k = (P_{k-1} - K_k φ_kᵀ P_{k-1}) / λ

With ``λ = 1`` the estimate after ``n`` samples equals the regularised batch solution
``(Φᵀ Φ + P_0⁻¹)⁻¹ (Φᵀ z + P_0⁻¹ θ_0)`` exactly (up to rounding).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.errors import ConfigError, DataError


@dataclass
class RLSResult:
    """What a run of :class:`RecursiveLeastSquares` over a record gives.

    Attributes
    ----------
    theta : ndarray, shape (n_p,)
    history : ndarray, shape (n, n_p)
        The estimate after each sample.
    P : ndarray, shape (n_p, n_p)
    residual_rms : float
        RMS of the a-priori prediction errors over the last half of the record.
    std_error : ndarray, shape (n_p,)
        ``sqrt(diag(P) · σ²)`` with σ² the a-posteriori residual variance (λ = 1: the batch
        least-squares standard errors).
    n : int
    """

    theta: np.ndarray
    history: np.ndarray
    P: np.ndarray
    residual_rms: float
    std_error: np.ndarray
    n: int


class RecursiveLeastSquares:
    """RLS with exponential forgetting.

    Parameters
    ----------
    n_params : int
    forgetting : float
        λ in (0, 1].
    p0 : float
        Initial covariance ``P_0 = p0 · I`` (large: little trust in ``theta0``).
    theta0 : array_like, shape (n_params,), optional
        Initial estimate (zeros when None).
    """

    def __init__(self, n_params: int, forgetting: float = 1.0, p0: float = 1e6, theta0=None):
        if not 0 < forgetting <= 1:
            raise ConfigError(f"RLS forgetting factor must be in (0, 1], got {forgetting}")
        if not p0 > 0:
            raise ConfigError(f"RLS initial covariance p0 must be > 0, got {p0}")
        self.n_params = int(n_params)
        self.forgetting = float(forgetting)
        self.theta = np.zeros(self.n_params) if theta0 is None else np.asarray(theta0, dtype=float).reshape(self.n_params).copy()
        self.P = p0 * np.eye(self.n_params)

    def update(self, phi, z) -> float:
        """One sample: regressor ``phi`` (n_params,), measurement ``z``; returns the a-priori error."""
        phi = np.asarray(phi, dtype=float).reshape(self.n_params)
        e = float(z) - float(phi @ self.theta)
        Pphi = self.P @ phi
        k = Pphi / (self.forgetting + float(phi @ Pphi))
        self.theta = self.theta + k * e
        self.P = (self.P - np.outer(k, Pphi)) / self.forgetting
        self.P = 0.5 * (self.P + self.P.T)
        return e

    def run(self, Phi, z) -> RLSResult:
        """Update over a record: ``Phi`` (n, n_params), ``z`` (n,). Non-finite rows are errors."""
        Phi = np.asarray(Phi, dtype=float)
        z = np.asarray(z, dtype=float).reshape(-1)
        if Phi.ndim != 2 or Phi.shape != (len(z), self.n_params):
            raise DataError(f"RLS: regressors of shape {Phi.shape} for {len(z)} samples and {self.n_params} parameters")
        bad = ~(np.isfinite(Phi).all(axis=1) & np.isfinite(z))
        if bad.any():
            raise DataError(f"RLS: sample {int(np.flatnonzero(bad)[0])} has a non-finite regressor or measurement")
        history = np.empty_like(Phi)
        errors = np.empty(len(z))
        for k in range(len(z)):
            errors[k] = self.update(Phi[k], z[k])
            history[k] = self.theta
        post = z - Phi @ self.theta
        dof = max(len(z) - self.n_params, 1)
        sigma2 = float(post @ post) / dof
        half = errors[len(errors) // 2 :]
        return RLSResult(
            theta=self.theta.copy(), history=history, P=self.P.copy(),
            residual_rms=float(np.sqrt(np.mean(half**2))) if len(half) else float("nan"),
            std_error=np.sqrt(np.maximum(np.diag(self.P), 0.0) * sigma2), n=len(z),
        )
