"""The Gram-matrix STLSQ and LASSO against pysindy's STLSQ and scikit-learn's Lasso."""

import json
import warnings

import numpy as np
import pysindy as ps
import pytest
from sklearn.exceptions import ConvergenceWarning
from sklearn.linear_model import Lasso

from _lorenz import lorenz_trajectory
from tmscal.errors import ConfigError, DataError
from tmscal.identify.sindy.gram import (
    Gram,
    GramSTLSQ,
    accumulate_gram,
    fit_gram,
    gram_from_library,
    lasso_gram,
    polynomial_terms,
    stlsq_sweep,
    theta_chunks,
)
from tmscal.signals.derivatives import differentiate


def rel(a, b):
    return np.abs(np.asarray(a) - b).max() / np.abs(b).max()


def assert_same_sums(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-13 * np.abs(b).max())


def pysindy_stlsq(x, y, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ps.STLSQ(normalize_columns=True, **kw).fit(x, y)


@pytest.fixture(scope="module")
def random_problem():
    """Correlated columns of mixed scales and coefficients over three decades: STLSQ needs
    several iterations to settle, so the iterations themselves are compared."""
    rng = np.random.default_rng(1)
    n, p, t = 3000, 40, 6
    x = rng.normal(size=(n, p)) @ (0.3 * rng.normal(size=(p, p)) + np.eye(p)) * rng.uniform(0.1, 10.0, p)
    coef = rng.normal(size=(t, p)) * 10 ** rng.uniform(-3, 0, size=(t, p))
    y = x @ coef.T + 0.05 * rng.normal(size=(n, t))
    return x, y


@pytest.mark.parametrize(
    "threshold,alpha,unbias",
    [(0.5, 0.05, True), (8.42, 0.05, True), (13.56, 0.05, True), (27.71, 0.0, True), (44.62, 1.0, True), (20.0, 0.05, False), (0.0, 0.05, True)],
)
def test_gram_stlsq_equals_pysindy_stlsq(random_problem, threshold, alpha, unbias):
    x, y = random_problem
    ref = pysindy_stlsq(x, y, threshold=threshold, alpha=alpha, unbias=unbias)
    ours = GramSTLSQ(threshold=threshold, alpha=alpha, unbias=unbias).fit(x, y)
    np.testing.assert_array_equal(ours.ind_, ref.ind_)
    assert rel(ours.coef_, ref.coef_) < 1e-8
    assert len(ours.history_) == len(ref.history_)
    for h, h_ref in zip(ours.history_, ref.history_):
        assert rel(h, h_ref) < 1e-8
    assert ours.result_.status == "converged" and ours.iters == len(ref.history_) - 1
    # the streaming path on the same sums
    fit = fit_gram(x.T @ x, x.T @ y, len(x), threshold, alpha, unbias=unbias)
    np.testing.assert_array_equal(fit.support, ref.ind_)
    assert rel(fit.coef, ref.coef_) < 1e-8


def test_several_iterations_are_exercised(random_problem):
    x, y = random_problem
    iterations = [fit_gram(x.T @ x, x.T @ y, len(x), lam).iterations for lam in (8.42, 13.56, 27.71)]
    assert iterations == [5, 6, 6]


def test_sample_weights_and_unnormalised_columns_match_pysindy(random_problem):
    x, y = random_problem
    w = np.random.default_rng(5).uniform(0.5, 2.0, len(x))
    ref = pysindy_stlsq(x, y, threshold=2.0, alpha=0.05)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref_w = ps.STLSQ(threshold=2.0, alpha=0.05, normalize_columns=True).fit(x, y, sample_weight=w)
        ref_raw = ps.STLSQ(threshold=0.05, alpha=0.05).fit(x, y)
    ours_w = GramSTLSQ(threshold=2.0, alpha=0.05).fit(x, y, sample_weight=w)
    np.testing.assert_array_equal(ours_w.ind_, ref_w.ind_)
    assert rel(ours_w.coef_, ref_w.coef_) < 1e-8
    assert not np.array_equal(ref_w.ind_, ref.ind_) or rel(ref_w.coef_, ref.coef_) > 1e-6  # weights mattered
    ours_raw = GramSTLSQ(threshold=0.05, alpha=0.05, normalize_columns=False).fit(x, y)
    np.testing.assert_array_equal(ours_raw.ind_, ref_raw.ind_)
    assert rel(ours_raw.coef_, ref_raw.coef_) < 1e-8


def test_max_iter_and_total_elimination_are_reported(random_problem):
    x, y = random_problem
    with pytest.warns(ConvergenceWarning):
        ps.STLSQ(threshold=13.56, alpha=0.05, normalize_columns=True, max_iter=2).fit(x, y)
    fit = fit_gram(x.T @ x, x.T @ y, len(x), 13.56, max_iter=2)
    assert (fit.status, fit.success, fit.iterations) == ("max_iter", False, 2)
    ref = pysindy_stlsq(x, y, threshold=13.56, alpha=0.05, max_iter=2)
    np.testing.assert_array_equal(fit.support, ref.ind_)
    assert rel(fit.coef, ref.coef_) < 1e-8
    gone = fit_gram(x.T @ x, x.T @ y, len(x), 1e9)
    assert gone.status == "converged" and gone.n_active == 0 and "eliminated" in gone.message
    assert not gone.coef.any()


def test_stlsq_sweep_equals_single_fits(random_problem):
    x, y = random_problem
    G, b = x.T @ x, x.T @ y
    lams = [0.5, 2.0, 8.0, 30.0]
    sweep = stlsq_sweep(G, b, len(x), lams)
    for lam, fit in zip(lams, sweep):
        single = fit_gram(G, b, len(x), lam)
        assert fit.threshold == lam
        np.testing.assert_array_equal(fit.coef, single.coef)
    assert [f.n_active for f in sweep] == sorted([f.n_active for f in sweep], reverse=True)
    assert sweep[-1].n_active < sweep[0].n_active
    json.dumps(sweep[0].to_dict(), allow_nan=False)  # plain JSON for summary.json
    # a λ that drops every term solves no system: no condition number, and still plain JSON
    empty = stlsq_sweep(G, b, len(x), [1e9])[0]
    assert empty.n_active == 0 and empty.to_dict()["max_condition"] is None
    json.dumps(empty.to_dict(), allow_nan=False)


def test_polynomial_terms_are_pysindys_terms_in_pysindys_order():
    z = np.random.default_rng(2).normal(size=(50, 4))
    for degree in (0, 1, 2):
        for bias in (True, False):
            if degree == 0 and not bias:
                continue
            lib = ps.PolynomialLibrary(degree=degree, include_bias=bias).fit(z)
            np.testing.assert_array_equal(polynomial_terms(z, degree, bias), np.asarray(lib.transform(z)))


def test_theta_chunks_of_any_library_equal_its_whole_transform():
    z = np.random.default_rng(3).uniform(1.0, 2.0, size=(1000, 3))
    libs = [ps.PolynomialLibrary(degree=2), ps.PolynomialLibrary(degree=3), ps.PolynomialLibrary(2) + ps.FourierLibrary()]
    for lib in libs:
        whole = np.asarray(lib.fit(z).transform(z))
        chunked = np.vstack(list(theta_chunks(lib, z, chunk_rows=333)))
        np.testing.assert_allclose(chunked, whole, rtol=1e-15, atol=0)


def test_streamed_gram_equals_in_memory_and_drops_nan_rows():
    rng = np.random.default_rng(4)
    z = rng.normal(size=(2500, 5))
    theta = np.asarray(ps.PolynomialLibrary(degree=2).fit(z).transform(z))
    y = theta[:, [1, 7, 20]] @ np.array([[1.0, 0.0, 2.0], [0.5, -1.0, 0.0], [0.0, 0.0, 3.0]]) + 0.01 * rng.normal(size=(2500, 3))
    g = gram_from_library(ps.PolynomialLibrary(degree=2), z, y, chunk_rows=600)
    assert_same_sums(g.G, theta.T @ theta)
    assert_same_sums(g.b, theta.T @ y)
    assert g.n_samples == 2500
    ref = pysindy_stlsq(theta, y, threshold=1.0, alpha=0.0)
    fit = fit_gram(g.G, g.b, g.n_samples, 1.0, 0.0)
    np.testing.assert_array_equal(fit.support, ref.ind_)
    assert rel(fit.coef, ref.coef_) < 1e-8
    np.testing.assert_allclose(g.residual_ss(fit.coef), ((y - theta @ fit.coef.T) ** 2).sum(axis=0), rtol=1e-6)
    halves = accumulate_gram([(theta[:1000], y[:1000])]) + accumulate_gram([(theta[1000:], y[1000:])])
    assert_same_sums(halves.G, g.G)
    y_nan = y.copy()
    y_nan[[0, 10, 2499]] = np.nan  # as a finite difference that drops its endpoints
    g_nan = accumulate_gram([(theta[:1500], y_nan[:1500]), (theta[1500:], y_nan[1500:])])
    keep = np.ones(2500, bool)
    keep[[0, 10, 2499]] = False
    assert g_nan.n_samples == 2497
    assert_same_sums(g_nan.G, theta[keep].T @ theta[keep])


def test_gram_stlsq_equals_pysindy_on_lorenz():
    t, x = lorenz_trajectory()
    x_dot = differentiate(x, t, "central")
    models = [
        ps.SINDy(feature_library=ps.PolynomialLibrary(degree=2), optimizer=opt).fit(x, t=t, x_dot=x_dot)
        for opt in (ps.STLSQ(threshold=50.0, alpha=1e-8, normalize_columns=True), GramSTLSQ(threshold=50.0, alpha=1e-8))
    ]
    ref, ours = (m.optimizer for m in models)
    np.testing.assert_array_equal(ours.ind_, ref.ind_)
    assert ours.ind_.sum() == 7
    assert rel(ours.coef_, ref.coef_) < 1e-8
    np.testing.assert_allclose(models[1].predict(x[:5]), models[0].predict(x[:5]), rtol=1e-8)


@pytest.mark.parametrize("normalize", [True, False])
def test_lasso_on_the_gram_equals_sklearn_lasso(random_problem, normalize):
    x, y = random_problem
    x, y = x[:, :15], y
    norms = np.linalg.norm(x, axis=0) if normalize else np.ones(x.shape[1])
    alpha = 0.05 if normalize else 0.5
    sk = Lasso(alpha=alpha, fit_intercept=False, tol=1e-12, max_iter=100_000).fit(x / norms, y)
    fit = lasso_gram(x.T @ x, x.T @ y, len(x), alpha, normalize_columns=normalize)
    assert fit.status == "converged"
    expected = sk.coef_ / norms
    assert rel(fit.coef, expected) < 1e-6
    np.testing.assert_array_equal(fit.support, np.abs(sk.coef_) > 1e-14)
    assert 0 < fit.n_active < fit.coef.size  # the l1 term did select
    unbiased = lasso_gram(x.T @ x, x.T @ y, len(x), alpha, normalize_columns=normalize, unbias=True)
    i = 0
    cols = fit.support[i]
    ls = np.linalg.lstsq(x[:, cols], y[:, i], rcond=None)[0]
    assert rel(unbiased.coef[i, cols], ls) < 1e-8


def test_bad_inputs_are_refused():
    theta = np.c_[np.ones(10), np.zeros(10), np.arange(10.0)]
    y = np.arange(10.0)
    g = accumulate_gram([(theta, y)])
    with pytest.raises(DataError, match=r"term\(s\) \[1\] are zero"):
        fit_gram(g.G, g.b, g.n_samples, 0.1)
    with pytest.raises(ConfigError, match="thresholds"):
        fit_gram(g.G, g.b, g.n_samples, -1.0)
    with pytest.raises(ConfigError, match="alpha"):
        GramSTLSQ(alpha=-1.0).fit(theta[:, [0, 2]], y)
    theta_inf = theta.copy()
    theta_inf[4, 2] = np.inf
    with pytest.raises(DataError, match="sample 4: library term 2 is inf"):
        accumulate_gram([(theta_inf, y)])
    with pytest.raises(DataError, match="no finite samples"):
        accumulate_gram([(theta, np.full(10, np.nan))])
    assert isinstance(g, Gram)
