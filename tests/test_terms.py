"""Candidate terms: numeric against CasADi evaluation, names, de-duplication, JSON, inverse rules, pysindy."""

import json

import casadi as ca
import numpy as np
import pysindy as ps
import pytest

from tmscal.errors import ArtifactError, ConfigError, DataError
from tmscal.identify.sindy.terms import (
    Diff,
    Exchange,
    Inverse,
    Library,
    Term,
    Var,
    advection,
    as_pysindy_library,
    combine,
    exchange,
    family_from_spec,
    inverse,
    joule,
    kelvin_offset,
    library,
    polynomial,
    products,
    ram_air,
    valve_advection,
)

TEMPS = [f"T_{i}" for i in range(1, 9)]
FLOWS = [f"m_{i}" for i in range(1, 9)]
INPUTS = ["V1", "V2", "V3", "P_ED", "P_Bat"]
DIST = ["T_amb", "v", "I_bat", "P_trac"]
VARS = TEMPS + FLOWS + INPUTS + DIST


def bev_data(n=500, seed=0):
    rng = np.random.default_rng(seed)
    return np.column_stack(
        [rng.uniform(-15, 90, (n, 8)), rng.uniform(0, 30, (n, 8)), rng.uniform(0, 1, (n, 3)),
         rng.uniform(500, 4000, (n, 2)), rng.uniform(-15, 45, n), rng.uniform(0, 130, n),
         rng.uniform(-200, 300, n), rng.uniform(-50, 120, n)]
    )


def bev_library() -> Library:
    pairs = [("T_2", "T_1"), ("T_3", "T_4"), ("T_5", "T_6")]
    return library(
        VARS,
        polynomial(TEMPS[:3] + ["V1", "P_ED", "T_amb"], degree=2, include_bias=True),
        inverse(TEMPS[:2], offset=273.15),
        inverse(["m_1"], floor=0.5),
        advection(["m_2", "m_3"], pairs),
        valve_advection(["V1"], ["m_2"], pairs),
        ram_air(["T_5", "T_6"], "T_amb", "v"),
        joule(["I_bat"]),
        products(["V2"], advection(["m_4"], pairs[:1])),
        products(exchange(["m_8"], [2.0, 8.0]), ["T_2"]),
    )


@pytest.mark.parametrize("sym", [ca.SX, ca.MX])
def test_numeric_and_casadi_evaluation_agree(sym):
    lib = bev_library()
    X = bev_data()
    theta = lib.evaluate(X)
    v = sym.sym("v", len(VARS))
    fn = ca.Function("theta", [v], [lib.casadi(v)])
    theta_ca = np.asarray(fn.map(len(X))(X.T)).T
    assert theta.shape == (500, len(lib)) == theta_ca.shape
    np.testing.assert_allclose(theta_ca, theta, rtol=1e-12, atol=0)
    # a few columns by hand
    col = {n: X[:, k] for k, n in enumerate(VARS)}
    hand = {
        "m_2*(T_2-T_1)": col["m_2"] * (col["T_2"] - col["T_1"]),
        "V1*m_2*(T_3-T_4)": col["V1"] * col["m_2"] * (col["T_3"] - col["T_4"]),
        "(T_5-T_amb)*v": (col["T_5"] - col["T_amb"]) * col["v"],
        "I_bat^2": col["I_bat"] ** 2,
        "1/(T_1+273.15)": 1 / (col["T_1"] + 273.15),
        "1/max(m_1,0.5)": 1 / np.maximum(col["m_1"], 0.5),
        "P_ED*T_amb": col["P_ED"] * col["T_amb"],
        "1": np.ones(500),
        "xchg(m_8,2)*T_2": -col["m_8"] * np.expm1(-2.0 / col["m_8"]) * col["T_2"],
    }
    for name, expected in hand.items():
        np.testing.assert_allclose(theta[:, lib.names.index(name)], expected, rtol=1e-15)


def test_names_of_each_family():
    assert advection(["m_3"], [("T_2", "T_1")])[0].name == "m_3*(T_2-T_1)"
    assert [t.name for t in valve_advection(["V1"], ["m_2"], ["T_3-T_4"])] == ["V1*m_2*(T_3-T_4)"]
    assert [t.name for t in ram_air(["T_5"], "T_amb", "v")] == ["(T_5-T_amb)*v"]
    assert [t.name for t in joule(["I_bat"])] == ["I_bat^2"]
    assert [t.name for t in inverse(["T_1", "T_2"], offset=273.15)] == ["1/(T_1+273.15)", "1/(T_2+273.15)"]
    assert [t.name for t in inverse(["T_K"], offset=0)] == ["1/T_K"]
    assert [t.name for t in inverse(["m_1"], floor=0.5)] == ["1/max(m_1,0.5)"]
    assert [t.name for t in inverse(["m_1"], offset=-1, floor=0.5)] == ["1/max(m_1-1,0.5)"]
    assert Term.of(Inverse("T_1", 273.15), Inverse("T_1", 273.15)).name == "1/(T_1+273.15)^2"
    assert Term.of(Diff("T_1", "T_2"), Diff("T_1", "T_2")).name == "(T_1-T_2)^2"
    assert [t.name for t in polynomial(["x", "y", "z"], 2)] == [
        "1", "x", "y", "z", "x^2", "x*y", "x*z", "y^2", "y*z", "z^2"
    ]
    assert [t.name for t in products(["V1", "V2"], ["T_1", "T_2"])] == ["V1*T_1", "V1*T_2", "V2*T_1", "V2*T_2"]


def test_exchange_is_the_eps_ntu_flow_of_an_exchanger_against_a_sink():
    # C*(1-exp(-UA/C)) with C = c*m and a = UA/c: m at low flow, a at high flow, 0 for no flow
    lib = Library(exchange(["m"], [4.0]), ["m"])
    m = np.array([0.0, -1.0, 1e-6, 0.04, 4.0, 400.0, 4e6])
    got = lib.evaluate(m[:, None])[:, 0]
    np.testing.assert_allclose(got[:2], 0.0, atol=1e-11)
    np.testing.assert_allclose(got[2:4], m[2:4], rtol=1e-12)  # exp(-100) is below rounding
    assert got[4] == pytest.approx(4.0 * (1 - np.exp(-1.0)), rel=1e-15)
    assert got[5] == pytest.approx(4.0 * (1 - 0.5 * 4 / 400 + (4 / 400) ** 2 / 6), rel=1e-6)
    assert got[6] == pytest.approx(4.0, rel=1e-6)
    assert lib.names == ["xchg(m,4)"]
    with pytest.raises(ConfigError, match="scale must be finite and > 0"):
        Exchange("m", 0.0)
    with pytest.raises(ConfigError, match="distinct"):
        exchange(["m"], [1.0, 1.0])
    assert family_from_spec({"kind": "exchange", "flows": ["m"], "scales": [4]}) == list(lib.terms)


def test_polynomial_matches_pysindy_order_and_values():
    X = bev_data(200)[:, :5]
    names = VARS[:5]
    ref = ps.PolynomialLibrary(degree=2).fit(X)
    lib = Library(polynomial(names, 2, include_bias=True), names)
    assert lib.names == [n.replace(" ", "*") for n in ref.get_feature_names(names)]
    np.testing.assert_allclose(lib.evaluate(X), ref.transform(X), rtol=1e-15)
    assert len(polynomial(VARS[:24], 2)) == 325  # 18 states + 6 inputs, the benchmark size


def test_combine_drops_duplicates_keeping_the_first():
    terms = combine(
        polynomial(["a", "b"], 2),  # 1 a b a^2 a*b b^2
        products(["b"], ["a"]),  # b*a = a*b
        products(["a"], ["a"]),  # a*a = a^2
        advection(["m"], [("T_1", "T_2"), ("T_2", "T_1")]),  # equal up to sign
        [Term.of("m", Diff("T_1", "T_2"))],  # the same factors in another order
        joule(["a"]),  # a^2 again
    )
    assert [t.name for t in terms] == ["1", "a", "b", "a^2", "a*b", "b^2", "m*(T_1-T_2)"]
    with pytest.raises(ConfigError, match=r"b\*a duplicates a\*b"):
        Library([Term.of("a", "b"), Term.of("b", "a")], ["a", "b"])
    with pytest.raises(ConfigError, match="reads c"):
        Library([Term.of("a", "c")], ["a", "b"])
    with pytest.raises(ConfigError, match="itself"):
        Diff("T_1", "T_1")


def test_json_round_trip():
    lib = bev_library()
    text = json.dumps(lib.to_dict())
    back = Library.from_dict(json.loads(text))
    assert back == lib and back.names == lib.names
    X = bev_data(50, seed=3)
    np.testing.assert_array_equal(back.evaluate(X), lib.evaluate(X))
    bad = json.loads(text)
    bad["terms"][3]["name"] = "T_9"
    with pytest.raises(ArtifactError, match="T_9"):
        Library.from_dict(bad)
    bad = json.loads(text)
    bad["terms"][3]["factors"][0]["kind"] = "sin"
    with pytest.raises(ArtifactError, match="kind"):
        Library.from_dict(bad)


def test_inverse_only_where_declared_positive():
    with pytest.raises(ConfigError, match="stay positive"):
        inverse(["V1"])
    with pytest.raises(ConfigError, match="floor"):
        inverse(["m_1"], floor=0.0)
    lib = Library(inverse(["T_1"], offset=kelvin_offset("degC")) + inverse(["m_1"], floor=0.5), ["T_1", "m_1"])
    theta = lib.evaluate(np.array([[26.85, 0.0], [-273.15 + 100, 2.0]]))
    np.testing.assert_allclose(theta, [[1 / 300.0, 2.0], [1 / 100.0, 0.5]], rtol=1e-14)
    with pytest.raises(DataError, match=r"T_1\+273.15 = -6.85 at sample 1") as err:
        lib.evaluate(np.array([[20.0, 1.0], [-280.0, 1.0]]))
    assert err.value.column == "T_1"
    assert kelvin_offset("K") == 0.0 and kelvin_offset("degC") == 273.15
    with pytest.raises(ConfigError):
        kelvin_offset("l/min")


def test_family_from_spec_equals_direct_calls():
    spec = {"kind": "products", "a": ["V1"], "b": {"kind": "advection", "flows": ["m_2"], "pairs": [["T_3", "T_4"]]}}
    assert family_from_spec(spec) == valve_advection(["V1"], ["m_2"], [("T_3", "T_4")])
    assert family_from_spec({"kind": "ram_air", "temps": ["T_5"], "ambient": "T_amb", "speed": "v"}) == ram_air(
        ["T_5"], "T_amb", "v"
    )
    assert family_from_spec({"kind": "polynomial", "vars": ["a"], "degree": 1}) == [Term(), Term.of(Var("a"))]
    with pytest.raises(ConfigError, match="unknown keys \\['deg'\\]"):
        family_from_spec({"kind": "polynomial", "vars": ["a"], "deg": 1})
    with pytest.raises(ConfigError, match="kind 'fourier'"):
        family_from_spec({"kind": "fourier"})
    with pytest.raises(ConfigError, match="degree"):
        polynomial(["a"], 3)


def test_pysindy_adapter_gives_the_same_theta_and_names():
    lib = bev_library()
    X = bev_data(300, seed=5)
    ps_lib = as_pysindy_library(lib).fit(X)
    np.testing.assert_array_equal(np.asarray(ps_lib.transform(X)), lib.evaluate(X))
    assert ps_lib.get_feature_names(VARS) == lib.names
    assert ps_lib.n_output_features_ == len(lib)
    with pytest.raises(ValueError, match="columns"):
        as_pysindy_library(lib).fit(X[:, :5])
