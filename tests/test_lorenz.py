"""pysindy's Lorenz example recovered within 1 % through tmscal's derivatives and Gram STLSQ.

sigma = 10, rho = 28, beta = 8/3, x0 = (-8, 8, 27), dt = 0.002, t in [0, 10], noise-free,
degree-2 polynomial library. The threshold is in normalised units (coefficient times the
term's norm, which grows with sqrt(N)): the smallest true term here, -x1 in x1', is 635 in those
units and the largest spurious least-squares term about 4, so lambda = 50 separates them. The ridge
alpha must be small against the normalised Gram's smallest eigenvalue (its condition number
is about 1e4): pysindy's default alpha = 0.05 keeps 26 terms instead of 7 on these data.
"""

import numpy as np
import pysindy as ps
import pytest

from _lorenz import TRUE_COEF, lorenz_trajectory
from tmscal.identify.sindy.gram import GramSTLSQ, fit_gram, gram_from_library
from tmscal.signals.derivatives import differentiate

LAMBDA, ALPHA = 50.0, 1e-8


@pytest.fixture(scope="module")
def trajectory():
    return lorenz_trajectory()


def assert_recovered(coef, tol=0.01):
    np.testing.assert_array_equal(coef != 0, TRUE_COEF != 0)
    active = TRUE_COEF != 0
    worst = np.max(np.abs(coef[active] - TRUE_COEF[active]) / np.abs(TRUE_COEF[active]))
    assert worst < tol, worst


@pytest.mark.parametrize("method,options", [("central", {}), ("spline", {"s": 1e-6}), ("smoothed_fd", {})])
def test_lorenz_recovered_through_the_streamed_gram(trajectory, method, options):
    t, x = trajectory
    x_dot = differentiate(x, t, method, **options)
    gram = gram_from_library(ps.PolynomialLibrary(degree=2), x, x_dot, chunk_rows=1000)
    fit = fit_gram(gram.G, gram.b, gram.n_samples, LAMBDA, ALPHA)
    assert fit.status == "converged"
    assert_recovered(fit.coef)


def test_lorenz_recovered_by_pysindy_with_the_gram_optimizer(trajectory):
    t, x = trajectory
    model = ps.SINDy(feature_library=ps.PolynomialLibrary(degree=2), optimizer=GramSTLSQ(threshold=LAMBDA, alpha=ALPHA))
    model.fit(x, t=t, x_dot=differentiate(x, t, "central"))
    assert_recovered(model.coefficients())
    assert model.optimizer.result_.success


def test_pysindys_default_ridge_is_too_strong_on_normalised_lorenz_terms(trajectory):
    t, x = trajectory
    gram = gram_from_library(ps.PolynomialLibrary(degree=2), x, differentiate(x, t, "central"))
    assert fit_gram(gram.G, gram.b, gram.n_samples, LAMBDA, alpha=0.05).n_active > 20
