"""Contraction constraints: the least-squares solver with inequalities against hand answers and
SLSQP, the log norm by hand, the cutting planes' projection, the term Jacobian against finite
differences, and a noisy two-mass system whose plain degree-2 fit is expansive and whose
constrained fit is not (and tracks the test cases better)."""

import numpy as np
import pandas as pd
import pytest
from scipy import optimize

from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.identify.sindy import terms as T
from tmscal.identify.sindy.pipeline import headline, identify
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.recipe import SindyRecipe
from tmscal.identify.sindy.stability import constrain_row, log_norm, lsi, row_log_norm
from tmscal.signals.scaling import ChannelRescale


def test_lsi_hand_answer_and_infeasible():
    # nearest point to (2, 2) with x1 + x2 <= 2 is (1, 1)
    xi = lsi(np.eye(2), np.array([2.0, 2.0]), np.array([[1.0, 1.0]]), np.array([2.0]))
    np.testing.assert_allclose(xi, [1.0, 1.0], atol=1e-12)
    # an inactive constraint leaves the free minimiser
    np.testing.assert_allclose(lsi(np.eye(2), np.array([2.0, 2.0]), np.array([[1.0, 1.0]]), np.array([5.0])), [2.0, 2.0])
    # x1 <= -1 and x1 >= 1 together admit nothing
    assert lsi(np.eye(2), np.zeros(2), np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0])) is None


def test_lsi_agrees_with_slsqp():
    rng = np.random.default_rng(1)
    for _ in range(3):
        X = rng.normal(size=(50, 6))
        A, g = X.T @ X, 10 * rng.normal(size=6)
        C = rng.normal(size=(10, 6))
        h = C @ rng.normal(size=6) + rng.uniform(0, 1, 10)  # feasible: some x meets all ten
        ref = optimize.minimize(lambda x: x @ A @ x - 2 * g @ x, np.zeros(6), jac=lambda x: 2 * A @ x - 2 * g,
                                constraints=[{"type": "ineq", "fun": lambda x: h - C @ x, "jac": lambda x: -C}],
                                method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
        xi = lsi(A, g, C, h)

        def obj(x):
            return x @ A @ x - 2 * g @ x

        assert (C @ xi - h).max() < 1e-10
        assert obj(xi) <= obj(ref.x) + 1e-9 * abs(obj(ref.x))  # SLSQP stops within ~1e-6 of the optimum
        np.testing.assert_allclose(xi, ref.x, atol=1e-5)


def test_log_norm_by_hand():
    J = np.array([[[-3.0, 1.0], [2.0, -1.0]]])
    np.testing.assert_allclose(row_log_norm(J[:, 0, :], 0, np.ones(2)), [-2.0])
    np.testing.assert_allclose(row_log_norm(J[:, 1, :], 1, np.ones(2)), [1.0])
    np.testing.assert_allclose(log_norm(J, np.ones(2)), [1.0])
    # in the norm max(|x1|/1, |x2|/4): row 0 is -3 + 4·1, row 1 is -1 + 2/4
    np.testing.assert_allclose(log_norm(J, np.array([1.0, 4.0])), [1.0])
    np.testing.assert_allclose(row_log_norm(J[:, 1, :], 1, np.array([0.25, 1.0])), [-0.5])


def test_constrain_row_projects_onto_the_cone():
    # x0' = a·x0 + b·x1 with (a, b) = (0.5, 1) fitted; a + |b| <= 0 is nearest at (-0.25, 0.25)
    D = np.tile(np.eye(2), (3, 1, 1))  # the Jacobian row is (a, b) at every point
    row = constrain_row(np.eye(2), np.array([0.5, 1.0]), np.array([0.5, 1.0]), D, 0, np.ones(2))
    assert row.status == "constrained" and row.success
    np.testing.assert_allclose(row.coef, [-0.25, 0.25], atol=1e-9)
    assert row.max_violation_before == pytest.approx(1.5) and row.max_violation <= 1e-7
    # already inside: unchanged, status "feasible"
    ok = constrain_row(np.eye(2), np.array([-1.0, 0.5]), np.array([-1.0, 0.5]), D, 0, np.ones(2))
    assert ok.status == "feasible" and ok.iterations == 0
    np.testing.assert_allclose(ok.coef, [-1.0, 0.5])
    # a contraction rate: a + |b| <= -1, nearest at the cone's apex (-1, 0)
    fast = constrain_row(np.eye(2), np.array([0.5, 1.0]), np.array([0.5, 1.0]), D, 0, np.ones(2), margin=-1.0)
    np.testing.assert_allclose(fast.coef, [-1.0, 0.0], atol=1e-9)
    # with a fixed part of the row, J0 = (0, -2): a + |b - 2| <= 0, nearest at (-0.25, 1.75)
    J0 = np.tile([0.0, -2.0], (3, 1))
    off = constrain_row(np.eye(2), np.array([0.5, 1.0]), np.array([0.5, 1.0]), D, 0, np.ones(2), J0=J0)
    np.testing.assert_allclose(off.coef, [-0.25, 1.75], atol=1e-9)


def test_term_jacobian_matches_finite_differences_of_rhs():
    lib = T.Library(T.combine(T.polynomial(["x1", "x2", "u", "y"], 2)), ["x1", "x2", "u", "y"])
    out_lib = T.Library(T.polynomial(["x1", "u"], 2), ["x1", "x2", "u"])
    rng = np.random.default_rng(0)
    m = SindyModel(terms=lib, coef=rng.normal(size=(len(lib), 2)), states=["x1", "x2"], inputs=["u"], outputs=["y"],
                   output_terms=out_lib, output_coef=rng.normal(size=(len(out_lib), 1)),
                   rescales=[ChannelRescale("x1", 0.5, 1.0, "z"), ChannelRescale("x2", 2.0, -1.0, "z")])
    X, U = rng.normal(size=(5, 2)), rng.normal(size=(5, 1))
    Dt = m.term_jacobian(X, U, np.zeros((5, 0)))
    assert Dt.shape == (5, len(lib), 2)
    factor = np.array([0.5, 2.0])
    J = np.einsum("pkj,ki->pij", Dt, m.coef) / factor[None, :, None]
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        fd = (m.rhs(X + e, U) - m.rhs(X - e, U)) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], fd, rtol=1e-6, atol=1e-8)


def _two_masses(n_cases=10, seed=0, n=1201, noise=0.05) -> Dataset:
    """Two thermal masses in series, heated at the first, losing heat to the ambient from the
    second (C 50 and 20 J/K, conductances 2 and 1 W/K), noise ``noise`` K."""
    rng = np.random.default_rng(seed)
    rows = []
    C1, C2, k1, k2 = 50.0, 20.0, 2.0, 1.0
    for c in range(n_cases):
        Ta = rng.uniform(10, 30)
        x = np.array([Ta, Ta]) + rng.uniform(0, 5, 2)
        P = np.repeat(rng.uniform(0, 40, n // 100 + 1), 100)[:n]
        X = np.empty((n, 2))
        for k in range(n):
            X[k] = x
            for _ in range(10):
                x = x + 0.1 * np.array([(P[k] - k1 * (x[0] - x[1])) / C1, (k1 * (x[0] - x[1]) - k2 * (x[1] - Ta)) / C2])
        X = X + noise * rng.normal(size=X.shape)
        rows.append(pd.DataFrame({"case": c, "t": np.arange(n, dtype=float), "T_a": X[:, 0], "T_b": X[:, 1], "P": P, "T_env": Ta}))
    channels = [Channel("T_a", "degC", role="state"), Channel("T_b", "degC", role="state"),
                Channel("P", "W", role="input"), Channel("T_env", "degC", role="disturbance")]
    return Dataset("two-masses", pd.concat(rows, ignore_index=True), channels, dt=1.0,
                   cases=[{"label": f"c{c}"} for c in range(n_cases)])


@pytest.fixture(scope="module")
def two_masses(tmp_path_factory):
    root = tmp_path_factory.mktemp("two-masses")
    store.save(_two_masses(), store=root)
    runs = {}
    for on in (False, True):
        recipe = SindyRecipe.model_validate({
            "kind": "sindy", "dataset": "two-masses", "filter": {"kind": "centred", "window": 5},
            "derivatives": {"method": "smoothed_fd"}, "library": {"degree": 2},
            "optimizer": {"thresholds": [0.0005, 0.01]}, "split": {"by": "case", "stratify": []},
            "refine": {"enabled": False}, "stability": {"contraction": on, "points": 100_000},
        })
        runs[on] = identify(recipe, store_dir=root)
    return runs


def _max_log_norm(res) -> float:
    m = res.selected.models[None]
    X, U, D = (np.vstack([getattr(p, k) for p in res.pieces["train"]]) for k in ("x", "u", "d"))
    J = np.einsum("pkj,ki->pij", m.term_jacobian(X, U, D), m.coef)
    return float(log_norm(J, np.ones(2)).max())


def test_contraction_makes_a_noisy_degree2_fit_non_expansive(two_masses):
    plain, constrained = two_masses[False], two_masses[True]
    # measured: plain 0.174 1/s at worst (it could amplify an error e-fold in 6 s), constrained 0
    assert _max_log_norm(plain) > 0.05
    assert _max_log_norm(constrained) < 1e-9
    rows = constrained.selected.models[None].meta["optimizer"]["constraints"]
    assert [r["status"] for r in rows] == ["constrained", "feasible"]  # T_b's fit needed no change
    # measured: 0.300 K plain, 0.200 K constrained on the test cases
    a, b = headline(plain)["mean_test_sim_rmse_temperature"], headline(constrained)["mean_test_sim_rmse_temperature"]
    assert b < 0.25 < a


def test_report_tables_the_constraints(two_masses):
    from tmscal.identify.runner import document
    from tmscal.identify.sindy.pipeline import SINDY

    sections = {s.title: s for s in document(SINDY, two_masses[True]).sections}
    table = sections["Contraction constraints"].tables[0]
    assert table.columns[3:5] == ["T_a", "T_b"]
    row = next(r for r in table.rows if r[1] == "0.0005")
    before, after = (float(v) for v in row[3].split(" → "))
    assert before == pytest.approx(0.174, abs=5e-4) and after < 1e-9  # T_a's row: 0.174 1/s before
    assert row[6] == "constrained, feasible"
    assert "Contraction constraints" not in {s.title for s in document(SINDY, two_masses[False]).sections}
