"""SindyModel: CasADi export against pysindy's predict, outputs, rescales, artifacts, equations."""

import json
import warnings

import numpy as np
import pysindy as ps
import pytest

from tmscal.errors import ArtifactError, ConfigError
from tmscal.identify.sindy.model import SindyModel, default_bounds
from tmscal.identify.sindy.terms import Library, advection, as_pysindy_library, inverse, joule, library, polynomial, ram_air
from tmscal.models.artifacts import load_model
from tmscal.models.protocol import Signal
from tmscal.signals.scaling import ChannelRescale

STATES = [Signal("T_1", "degC"), Signal("T_2", "degC"), Signal("T_3", "degC")]
INPUTS = [Signal("m_1", "l/min"), Signal("P_ED", "rpm")]
DIST = [Signal("T_amb", "degC"), Signal("v", "km/h"), Signal("I_bat", "A")]
VARS = [s.name for s in STATES + INPUTS + DIST]


def physics_library() -> Library:
    return library(
        VARS,
        polynomial(["T_1", "T_2", "T_3", "m_1", "P_ED", "T_amb"], 2),
        inverse(["T_1"], offset=273.15),
        advection(["m_1"], [("T_2", "T_1"), ("T_3", "T_2")]),
        ram_air(["T_3"], "T_amb", "v"),
        joule(["I_bat"]),
    )


def random_points(n, seed):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-10, 80, (n, 3))
    U = np.column_stack([rng.uniform(0, 20, n), rng.uniform(500, 4000, n)])
    D = np.column_stack([rng.uniform(-15, 40, n), rng.uniform(0, 130, n), rng.uniform(-150, 250, n)])
    return X, U, D


@pytest.fixture(scope="module")
def model():
    lib = physics_library()
    rng = np.random.default_rng(7)
    coef = rng.normal(size=(len(lib), 3)) * 10.0 ** rng.uniform(-6, -1, (len(lib), 3))
    coef[rng.uniform(size=coef.shape) < 0.6] = 0.0
    return SindyModel(terms=lib, coef=coef, states=STATES, inputs=INPUTS, disturbances=DIST)


def test_casadi_f_agrees_with_pysindy_predict(model):
    X, U, D = random_points(400, seed=1)
    sindy = ps.SINDy(feature_library=as_pysindy_library(model.terms), optimizer=ps.STLSQ(threshold=0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sindy.fit(X, t=1.0, u=np.hstack([U, D]), feature_names=VARS)  # only to initialise its shapes
    sindy.optimizer.coef_ = model.coef.T.copy()  # pysindy's layout: (n_targets, n_terms)
    assert sindy.get_feature_names() == model.terms.names
    Xr, Ur, Dr = random_points(200, seed=2)
    expected = sindy.predict(Xr, u=np.hstack([Ur, Dr]))
    f = model.to_model("bev3").f
    got = np.array([np.asarray(f(Xr[k], Ur[k], Dr[k], [])).ravel() for k in range(len(Xr))])
    scale = np.abs(expected).max(axis=0)
    assert np.all(np.abs(got - expected) <= 1e-9 * scale)
    np.testing.assert_allclose(model.rhs(Xr, Ur, Dr), expected, rtol=0, atol=1e-12 * scale.max())
    # with theta as parameters, the same function of p
    fp = model.to_model("bev3p", parametric=True)
    assert fp.p.shape == (int(model.active.sum()),) and fp.params[0].name.startswith("T_1:")
    np.testing.assert_allclose(fp.rhs(Xr[0], Ur[0], Dr[0]), got[0], rtol=1e-13)
    np.testing.assert_allclose(fp.rhs(Xr[0], Ur[0], Dr[0], p=2 * fp.p), 2 * got[0], rtol=1e-13)


def test_theta_round_trip_and_masks(model):
    theta = model.theta
    assert theta.size == model.active.sum() == model.n_active
    again = model.with_theta(theta * 3)
    np.testing.assert_array_equal(again.coef, 3 * model.coef)
    np.testing.assert_array_equal(again.active, model.active)
    assert len(model.theta_names) == theta.size
    coef = model.coef.copy()
    coef[~model.active] = 1.0
    with pytest.raises(ConfigError, match="outside its active mask"):
        SindyModel(terms=model.terms, coef=coef, active=model.active, states=STATES, inputs=INPUTS, disturbances=DIST)


def test_algebraic_outputs_and_rescales_by_hand():
    """dT_1/dt = a·m·(T_2 - T_1) + b·I², dT_2/dt = c·(T_2 - T_amb)·v' with v' = v/3.6 (m/s),
    and the flow an output m = (e + g·P') / 60 in l/min, P' = P/1000 (the regression saw l/s)."""
    a, b, c, e, g = 0.05, 2e-4, -1e-3, 0.02, 0.1
    names = ["T_1", "T_2", "P", "T_amb", "v", "I", "m"]
    terms = Library(advection(["m"], [("T_2", "T_1")]) + joule(["I"]) + ram_air(["T_2"], "T_amb", "v"), names)
    out_terms = Library(polynomial(["P"], 1), names[:-1])
    sm = SindyModel(
        terms=terms, coef=[[a, 0], [b, 0], [0, c]],
        states=[Signal("T_1", "degC"), Signal("T_2", "degC")], inputs=[Signal("P", "rpm")],
        disturbances=[Signal("T_amb", "degC"), Signal("v", "km/h"), Signal("I", "A")],
        outputs=[Signal("m", "l/min")], output_terms=out_terms, output_coef=[[e], [g]],
        rescales=[ChannelRescale("m", 1 / 60, 0, "l/s"), ChannelRescale("P", 1e-3, 0, "rpm/1000"),
                  ChannelRescale("v", 1 / 3.6, 0, "m/s")],
    )
    X = np.array([[20.0, 50.0], [35.0, 30.0]])
    U = np.array([[2000.0], [3000.0]])
    D = np.array([[10.0, 72.0, 100.0], [-5.0, 36.0, -50.0]])
    m = (e + g * U[:, 0] / 1000) * 60
    m_seen = m / 60
    expected = np.column_stack([a * m_seen * (X[:, 1] - X[:, 0]) + b * D[:, 2] ** 2,
                                c * (X[:, 1] - D[:, 0]) * D[:, 1] / 3.6])
    np.testing.assert_allclose(sm.algebraic(X, U, D)[:, 0], m, rtol=1e-14)
    np.testing.assert_allclose(sm.rhs(X, U, D), expected, rtol=1e-14)
    mod = sm.to_model("out")
    assert mod.output_names == ["T_1", "T_2", "m"]
    for k in range(2):
        np.testing.assert_allclose(mod.rhs(X[k], U[k], D[k]), expected[k], rtol=1e-14)
        np.testing.assert_allclose(mod.output(X[k], U[k], D[k]), [*X[k], m[k]], rtol=1e-14)
    assert sm.equations() == [
        "dT_1/dt = 0.05*m*(T_2-T_1) + 0.0002*I^2",
        "dT_2/dt = -0.001*(T_2-T_amb)*v",
        "0.01667*m = 0.02 + 0.1*P",
    ]
    with pytest.raises(ConfigError, match="output terms may read only"):
        SindyModel(terms=terms, coef=np.zeros((3, 2)), states=["T_1", "T_2"], inputs=["P"], disturbances=["T_amb", "v", "I"],
                   outputs=["m"], output_terms=Library(polynomial(["m"], 1), names), output_coef=[[0.0], [1.0]])


def test_artifact_round_trip(model, tmp_path):
    path = model.save(tmp_path / "sindy")
    doc = json.loads(path.read_text())
    assert doc["schema"] == "tmscal.sindy-model" and doc["schema_version"] == 1
    assert doc["payload"]["equations"] == model.equations()
    back = SindyModel.load(path)
    X, U, D = random_points(50, seed=4)
    np.testing.assert_array_equal(back.rhs(X, U, D), model.rhs(X, U, D))
    assert back.states == model.states and back.terms == model.terms and back.equations() == model.equations()
    # the generic model loader rebuilds it from a tmscal.model artifact
    generic = load_model(model.save_model(tmp_path / "generic", "bev3", parametric=True))
    assert generic.meta["kind"] == "sindy" and generic.p.shape == model.theta.shape
    np.testing.assert_allclose(generic.rhs(X[0], U[0], D[0]), model.rhs(X[:1], U[:1], D[:1])[0], rtol=1e-13)
    # tampering is caught
    doc["schema_version"] = 2
    (tmp_path / "newer.json").write_text(json.dumps(doc))
    (tmp_path / "newer.npz").write_bytes((tmp_path / "sindy.npz").read_bytes())
    with pytest.raises(ArtifactError, match="newer"):
        SindyModel.load(tmp_path / "newer.json")
    doc["schema_version"] = 1
    doc["payload"]["library"]["terms"][2]["name"] = "T_9"
    (tmp_path / "bad.json").write_text(json.dumps(doc))
    (tmp_path / "bad.npz").write_bytes((tmp_path / "sindy.npz").read_bytes())
    with pytest.raises(ArtifactError, match="T_9"):
        SindyModel.load(tmp_path / "bad.json")


def test_equations_and_bounds():
    lib = Library(polynomial(["T_1", "u"], 1) + inverse(["T_1"], offset=273.15), ["T_1", "u"])
    sm = SindyModel(terms=lib, coef=[[1.5], [-0.012345], [0.0], [-2.0]], states=[Signal("T_1", "degC")], inputs=["u"])
    assert sm.equations() == ["dT_1/dt = 1.5 - 0.01235*T_1 - 2/(T_1+273.15)"]
    assert sm.equations(precision=2) == ["dT_1/dt = 1.5 - 0.012*T_1 - 2/(T_1+273.15)"]
    assert sm.n_active == 3
    assert sm.states[0].lower == -60.0 and sm.states[0].upper == 200.0
    assert default_bounds("K") == pytest.approx((213.15, 473.15))
    assert default_bounds("l/min") == (-np.inf, np.inf)
    own = SindyModel(terms=lib, coef=np.zeros((4, 1)), states=[Signal("T_1", "degC", -10, 50)], inputs=["u"])
    assert own.to_model("own").bounds("states") == (np.array([-10.0]), np.array([50.0]))
