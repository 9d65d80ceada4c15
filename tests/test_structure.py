"""Structure findings: fixed flow relations (thesis eq. 3.1), correlations, state reduction."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from tmscal.errors import ConfigError, DataError
from tmscal.identify.sindy.structure import (
    LinearRelation,
    correlation_matrix,
    find_linear_relations,
    independent_channels,
    reduce_states,
)

NAMES = ["m_1", "m_2", "m_3", "m_4", "m_5"]
TRUTH = {"m_2": {"m_1": 0.48}, "m_3": {"m_1": 0.52}, "m_5": {"m_1": 1.0, "m_4": -1.0}}


def flows(noise: float, n: int = 5000, seed: int = 0) -> np.ndarray:
    """Five flows in l/min, m_1 over 1-60 and m_4 a random share of it, with multiplicative noise."""
    rng = np.random.default_rng(seed)
    m1 = rng.uniform(1.0, 60.0, n)
    m4 = rng.uniform(0.1, 0.9, n) * m1
    Y = np.column_stack([m1, 0.48 * m1, 0.52 * m1, m4, m1 - m4])
    return Y * (1.0 + noise * rng.standard_normal(Y.shape))


# With 1 % noise on every channel, m_5 = m_1 - m_4 shows R² ≈ 0.9986 here (module docstring),
# below the default 0.999: the noisy cases use 0.995.
@pytest.mark.parametrize("noise, min_r2, tol", [(0.01, 0.995, 1e-2), (0.0, 0.999, 1e-10)])
def test_flow_relations_found(noise, min_r2, tol):
    Y = flows(noise)
    rel = find_linear_relations(Y, NAMES, min_r2=min_r2)
    assert [r.target for r in rel] == ["m_2", "m_3", "m_5"]
    for r in rel:
        truth = TRUTH[r.target]
        assert set(r.coefs) == set(truth)
        for p, c in truth.items():
            assert abs(r.coefs[p] - c) <= tol
        assert r.r2 >= min_r2
    assert independent_channels(NAMES, rel) == ["m_1", "m_4"]
    cols = dict(zip(NAMES, Y.T))
    for r in rel:
        err = r.reconstruct(cols) - cols[r.target]
        assert np.isclose(np.sqrt(np.mean(err**2)), r.rmse)
        assert np.isclose(np.max(np.abs(err)), r.max_abs_error)


def test_noisy_channel_is_not_a_relation():
    Y = flows(0.01)
    rng = np.random.default_rng(1)
    Y[:, 1] = 0.48 * Y[:, 0] * (1.0 + 0.2 * rng.standard_normal(len(Y)))
    rel = find_linear_relations(Y, NAMES, min_r2=0.995)
    assert "m_2" not in [r.target for r in rel]
    assert "m_2" in independent_channels(NAMES, rel)


def test_constant_channel_skipped():
    Y = flows(0.0)
    Y = np.column_stack([Y, np.full(len(Y), 3.0)])
    rel = find_linear_relations(Y, NAMES + ["c"])
    assert "c" not in [r.target for r in rel]
    assert all("c" not in r.coefs for r in rel)


def test_relation_text_and_dict():
    r = LinearRelation("m_5", {"m_1": 1.0, "m_4": -1.0}, r2=0.9999, rmse=0.1, max_abs_error=0.4)
    assert r.text() == "m_5 = 1·m_1 − 1·m_4"
    assert LinearRelation("m_2", {"m_1": 0.48}, 1.0, 0.0, 0.0).text() == "m_2 = 0.48·m_1"
    assert LinearRelation("m_2", {"m_1": -0.48123}, 1.0, 0.0, 0.0).text(2) == "m_2 = −0.48·m_1"
    d = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    assert d == {"target": "m_5", "coefs": {"m_1": 1.0, "m_4": -1.0}, "r2": 0.9999, "rmse": 0.1,
                 "max_abs_error": 0.4}


def test_correlation_matrix_matches_numpy():
    rng = np.random.default_rng(2)
    X = rng.standard_normal((200, 4)) @ rng.standard_normal((4, 4)) + 300.0
    R, names = correlation_matrix(X, list("abcd"))
    assert names == list("abcd")
    np.testing.assert_allclose(R, np.corrcoef(X, rowvar=False), atol=1e-12)


def test_correlation_constant_column_is_nan_without_warning():
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.standard_normal(50), np.full(50, 0.1), rng.standard_normal(50)])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        R, _ = correlation_matrix(X, ["a", "c", "b"])
    assert np.isnan(R[1]).all() and np.isnan(R[:, 1]).all()
    np.testing.assert_allclose(R[np.ix_([0, 2], [0, 2])], np.corrcoef(X[:, [0, 2]], rowvar=False), atol=1e-12)


def test_reduce_states_drops_affine_copy():
    rng = np.random.default_rng(4)
    n = 2000
    T_a = 300.0 + np.cumsum(rng.standard_normal(n)) * 0.1
    T_c = 290.0 + rng.standard_normal(n)
    T_b = 2.0 * T_a + 1.0 + 1e-4 * rng.standard_normal(n)
    X = np.column_stack([T_a, T_b, T_c])
    red = reduce_states(X[:1500], ["T_a", "T_b", "T_c"], X_eval=X[1500:])
    assert red.kept == ["T_a", "T_c"] and red.dropped == ["T_b"]
    rec = red.reconstruction["T_b"]
    assert rec["from"] == ["T_a", "T_c"] and rec["correlated_with"] == "T_a"
    assert abs(rec["coef"][0] - 2.0) < 1e-4 and abs(rec["coef"][1]) < 1e-4
    assert abs(rec["intercept"] - 1.0) < 1e-2
    assert rec["r2"] > 0.9999 and rec["rmse"] < 2e-4
    json.dumps(red.to_dict(), allow_nan=False)


def test_errors_name_the_problem():
    Y = flows(0.01, n=10)
    Y[4, 3] = np.nan
    with pytest.raises(DataError, match=r"column 'm_4'.*sample 4"):
        find_linear_relations(Y, NAMES)
    with pytest.raises(DataError, match="5 columns but 4 channel names"):
        correlation_matrix(flows(0.0, n=10), NAMES[:4])
    with pytest.raises(DataError, match="2 samples, at least 3"):
        reduce_states(flows(0.0, n=2), NAMES)
    with pytest.raises(DataError, match="2-D"):
        find_linear_relations(np.ones(5), ["a"])
    with pytest.raises(DataError, match="X_eval has 4 columns"):
        reduce_states(flows(0.0, n=10), NAMES, X_eval=np.ones((10, 4)))
    with pytest.raises(DataError, match="'m_1' given twice"):
        correlation_matrix(flows(0.0, n=10), ["m_1"] * 5)
    with pytest.raises(ConfigError, match="max_predictors"):
        find_linear_relations(flows(0.0, n=10), NAMES, max_predictors=0)
    with pytest.raises(DataError, match="needs channel"):
        LinearRelation("m_2", {"m_1": 0.48}, 1.0, 0.0, 0.0).reconstruct({"m_3": np.ones(3)})
