"""The GRNN of (S15): a hand-computed Nadaraya-Watson value, LOO against refits, scikit-learn's checks, artifacts."""

import casadi as ca
import numpy as np
import pytest
from sklearn.utils.estimator_checks import check_estimator

from tmscal.errors import ArtifactError
from tmscal.identify.grnn.estimator import GRNNRegressor, LooProblem, loo_predictions, nadaraya_watson, select_sigma
from tmscal.identify.grnn.model import GRNNModel, load_grnn


def test_prediction_is_the_hand_computed_nadaraya_watson_value():
    s = np.sqrt(1.5)
    X = np.array([[-s], [0.0], [s]])  # mean 0, standard deviation 1: standardising changes nothing
    y = np.array([1.0, 2.0, 4.0])
    m = GRNNRegressor(sigma=1.0, select="none").fit(X, y)
    w = np.exp(-np.array([(0.5 + s) ** 2, 0.5**2, (0.5 - s) ** 2]) / 2)
    assert w.round(4).tolist() == [0.226, 0.8825, 0.769]
    assert m.predict([[0.5]])[0] == pytest.approx((w @ y) / w.sum(), rel=1e-14)
    assert m.predict([[0.5]])[0] == pytest.approx(2.69885, abs=1e-5)
    # σ in the input's own units follows the standardisation
    m2 = GRNNRegressor(sigma=1.0, select="none").fit(10 * X + 3, y)
    assert m2.predict([[8.0]])[0] == pytest.approx(m.predict([[0.5]])[0], rel=1e-12)
    assert m2.sigma_raw()[0, 0] == pytest.approx(10.0)


def test_far_queries_get_the_nearest_points_not_nan():
    m = GRNNRegressor(sigma=0.01, select="none").fit([[0.0], [1.0]], [1.0, 3.0])
    assert m.predict([[50.0], [-50.0]]).tolist() == [3.0, 1.0]


def test_leave_one_out_equals_explicit_refits():
    rng = np.random.default_rng(3)
    Z = rng.normal(size=(12, 2))
    Y = np.c_[np.sin(Z[:, 0]), Z[:, 1] ** 2]
    sigma = np.array([0.7, 1.3])
    loo = loo_predictions(Z, Y, sigma)
    for i in range(12):
        keep = np.arange(12) != i
        refit = nadaraya_watson(Z[i : i + 1], Z[keep], Y[keep], sigma)
        np.testing.assert_allclose(loo[i], refit[0], rtol=1e-12)
    ys = Y.std(axis=0)
    loss, _ = LooProblem(Z, Y)(np.log(sigma))
    assert loss == pytest.approx(np.mean(((loo - Y) / ys) ** 2), rel=1e-12)


def test_loo_gradient_matches_finite_differences():
    rng = np.random.default_rng(4)
    Z = rng.normal(size=(30, 3))
    Y = np.c_[np.tanh(Z[:, 0]) + 0.1 * Z[:, 1], Z[:, 2] ** 2]
    problem = LooProblem(Z, Y)
    ls = np.log([0.5, 0.9, 1.4])
    _, g = problem(ls)
    h = 1e-6
    fd = [(problem(ls + h * e)[0] - problem(ls - h * e)[0]) / (2 * h) for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-10)


def test_one_sigma_search_finds_the_grid_minimum_of_explicit_loo():
    rng = np.random.default_rng(5)
    Z = rng.uniform(-1.7, 1.7, size=(40, 1))
    Y = (np.sin(2 * Z[:, 0]) + 0.05 * rng.standard_normal(40))[:, None]
    sigma, info = select_sigma(Z, Y, "one")
    grid = np.exp(np.linspace(np.log(0.02), np.log(2.0), 400))
    brute = [np.mean((loo_predictions(Z, Y, np.array([s])) - Y) ** 2) / Y.var() for s in grid]
    assert info["loo_mse"] <= min(brute) + 1e-6
    assert sigma[0] == pytest.approx(grid[int(np.argmin(brute))], rel=0.05)


def test_per_dimension_sigma_widens_on_an_input_that_does_not_matter():
    rng = np.random.default_rng(6)
    X = rng.uniform(size=(300, 2))
    y = np.sin(6 * X[:, 0]) + 0.01 * rng.standard_normal(300)
    m = GRNNRegressor().fit(X, y)
    assert m.sigma_[0, 1] > 10 * m.sigma_[0, 0]
    assert m.selection_[0]["loo_mse"] < m.selection_[0]["loo_mse_one"]
    Xt = rng.uniform(size=(200, 2))
    err = m.predict(Xt) - np.sin(6 * Xt[:, 0])
    assert np.sqrt(np.mean(err**2)) < 0.05


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.SkipTestWarning")
@pytest.mark.parametrize("params", [{}, {"select": "one"}, {"per_output": True}])
def test_passes_scikit_learns_estimator_checks(params):
    results = check_estimator(GRNNRegressor(**params), on_fail=None)
    failed = [(r["check_name"], str(r["exception"])[:200]) for r in results if r["status"] == "failed"]
    assert failed == []
    assert sum(r["status"] == "passed" for r in results) >= 45


def test_save_and_load_give_identical_predictions(tmp_path):
    rng = np.random.default_rng(7)
    X = rng.uniform(size=(80, 3))
    Y = np.c_[X[:, 0] * X[:, 1], np.exp(X[:, 2])]
    for per_output in (False, True):
        est = GRNNRegressor(per_output=per_output).fit(X, Y)
        model = GRNNModel(["a", "b", "c"], ["p", "q"], ["1", "1", "degC"], ["kW", "kW"], est, {"note": "test"})
        path = model.save(tmp_path / f"grnn-{per_output}")
        again = load_grnn(path)
        Xq = rng.uniform(size=(50, 3))
        assert np.array_equal(model.predict(Xq), again.predict(Xq))
        assert again.output_names == ["p", "q"] and again.meta == {"note": "test"}
    # a damaged arrays file is refused, not half-read
    path.with_suffix(".npz").write_bytes(b"not an npz")
    with pytest.raises(ArtifactError, match="does not match the sha256"):
        load_grnn(path)


def test_casadi_function_gives_the_predictions():
    rng = np.random.default_rng(8)
    X = rng.uniform(size=(60, 3))
    Y = np.c_[X.sum(axis=1), X[:, 0] ** 2]
    est = GRNNRegressor(per_output=True).fit(X, Y)
    model = GRNNModel(["a", "b", "c"], ["p", "q"], ["1"] * 3, ["1"] * 2, est)
    f = model.casadi_function(["q", "p"])
    Eq = rng.uniform(size=(3, 2))  # one input column per requested output
    out = np.asarray(f(Eq)).ravel()
    expected = [model.predict(Eq[:, 0:1].T)[0, 1], model.predict(Eq[:, 1:2].T)[0, 0]]
    np.testing.assert_allclose(out, expected, rtol=1e-12)
    E = ca.MX.sym("E", 3, 2)
    J = np.asarray(ca.Function("J", [E], [ca.jacobian(f(E), E)])(Eq))  # the plant's linearisation needs it
    h = 1e-6
    step = np.zeros((3, 2))
    step[1, 0] = h
    fd = (np.asarray(f(Eq + step)) - np.asarray(f(Eq - step))).ravel() / (2 * h)
    np.testing.assert_allclose(J[:, 1], fd, rtol=1e-5, atol=1e-9)  # column-major: E[1, 0] is entry 1


def test_loo_in_row_blocks_equals_one_block(monkeypatch):
    from tmscal.identify.grnn import estimator

    rng = np.random.default_rng(9)
    Z = rng.normal(size=(50, 3))
    Y = np.c_[np.sin(Z[:, 0]), Z[:, 1] * Z[:, 2]]
    ls = np.log([0.6, 0.8, 1.1])
    whole = LooProblem(Z, Y)(ls)
    whole_pred = loo_predictions(Z, Y, np.exp(ls))
    monkeypatch.setattr(estimator, "LOO_BLOCK", 7 * 50)  # blocks of 7 rows
    blocks = LooProblem(Z, Y)(ls)
    assert blocks[0] == pytest.approx(whole[0], rel=1e-12)
    np.testing.assert_allclose(blocks[1], whole[1], rtol=1e-10)
    monkeypatch.setattr(estimator, "CHUNK", 8)
    np.testing.assert_allclose(loo_predictions(Z, Y, np.exp(ls)), whole_pred, rtol=1e-12)


def test_sigma_on_a_subsample_keeps_every_point_a_centre():
    rng = np.random.default_rng(10)
    X = rng.uniform(size=(400, 2))
    y = np.sin(5 * X[:, 0]) + 0.01 * rng.standard_normal(400)
    full = GRNNRegressor().fit(X, y)
    sub = GRNNRegressor(loo_points=150, random_state=1).fit(X, y)
    assert sub.n_loo_ == 150 and full.n_loo_ == 400 and sub.centres_.shape == (400, 2)
    Xt = rng.uniform(size=(200, 2))
    truth = np.sin(5 * Xt[:, 0])
    rmse = [np.sqrt(np.mean((m.predict(Xt) - truth) ** 2)) for m in (full, sub)]
    assert rmse[1] < 0.05 and rmse[1] < 3 * rmse[0]  # a σ from fewer points is wider, and still serves all the centres
    with pytest.raises(ValueError, match="loo_points"):
        GRNNRegressor(loo_points=2).fit(X, y)
