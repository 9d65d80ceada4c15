"""Recursive least squares against the batch solution and on a drifting parameter."""

import numpy as np
import pytest

from tmscal.calibrate.rls import RecursiveLeastSquares
from tmscal.errors import ConfigError, DataError


def test_rls_equals_regularised_batch_least_squares():
    rng = np.random.default_rng(0)
    theta = np.array([0.12, 0.3, 2.1e-3])
    Phi = rng.normal(size=(400, 3)) * [100.0, 10.0, 1000.0]
    z = Phi @ theta + rng.normal(scale=0.05, size=400)
    p0, th0 = 1e3, np.array([0.1, 0.2, 0.0])
    res = RecursiveLeastSquares(3, p0=p0, theta0=th0).run(Phi, z)
    batch = np.linalg.solve(Phi.T @ Phi + np.eye(3) / p0, Phi.T @ z + th0 / p0)
    np.testing.assert_allclose(res.theta, batch, rtol=1e-8)
    np.testing.assert_allclose(res.theta, theta, rtol=2e-2)
    # with lambda = 1 the standard errors are the batch ones
    sigma2 = np.sum((z - Phi @ res.theta) ** 2) / (400 - 3)
    np.testing.assert_allclose(res.std_error, np.sqrt(np.diag(np.linalg.inv(Phi.T @ Phi + np.eye(3) / p0)) * sigma2), rtol=1e-6)
    assert res.history.shape == (400, 3) and res.residual_rms == pytest.approx(0.05, rel=0.2)


def test_forgetting_tracks_a_step_in_the_parameters():
    rng = np.random.default_rng(1)
    n = 2000
    Phi = np.c_[np.ones(n), rng.normal(size=n)]
    theta = np.where(np.arange(n)[:, None] < n // 2, [1.0, 2.0], [1.0, 2.6])
    z = np.sum(Phi * theta, axis=1) + rng.normal(scale=0.01, size=n)
    fixed = RecursiveLeastSquares(2).run(Phi, z)
    forget = RecursiveLeastSquares(2, forgetting=0.98).run(Phi, z)
    assert abs(forget.theta[1] - 2.6) < 0.01 < abs(fixed.theta[1] - 2.6)


def test_rls_errors():
    with pytest.raises(ConfigError):
        RecursiveLeastSquares(2, forgetting=0.0)
    with pytest.raises(DataError, match="sample 1"):
        RecursiveLeastSquares(1).run([[1.0], [np.nan]], [1.0, 2.0])
    with pytest.raises(DataError, match="shape"):
        RecursiveLeastSquares(2).run([[1.0], [2.0]], [1.0, 2.0])
