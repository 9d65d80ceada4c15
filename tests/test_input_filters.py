"""Filtered input copies: a known two-state linear system with one unmeasured state recovered,
its artifact reloaded and free-run on the commands, and the automatic time constants."""

import numpy as np
import pandas as pd
import pytest

from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.errors import ConfigError
from tmscal.identify import scales as SC
from tmscal.identify.sindy.input_filters import copy_name, filter_plan
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.pipeline import identify
from tmscal.identify.sindy.recipe import SindyRecipe
from tmscal.models.simulate import simulate
from tmscal.signals.lags import first_order_lag

TAU_Z, A, B = 40.0, 0.05, 0.08  # z' = (u - z)/40 unmeasured; x' = -0.05 x + 0.08 z


@pytest.fixture(scope="module")
def hidden_store(tmp_path_factory):
    rng = np.random.default_rng(7)
    n = 4000
    u = np.repeat(rng.uniform(0, 10, n // 100), 100)
    z = first_order_lag(u[:, None], [TAU_Z], 1.0)[:, 0]  # exact for the held command
    x = np.empty(n)
    x[0] = B / A * z[0]
    for k in range(n - 1):  # z moves within a step: Euler on 20 sub-steps of z's exact path
        xk = x[k]
        for j in range(20):
            zk = u[k] + (z[k] - u[k]) * np.exp(-(j + 0.5) / 20 / TAU_Z)
            xk += (-A * xk + B * zk) / 20
        x[k + 1] = xk
    table = pd.DataFrame({"case": np.zeros(n, dtype=np.int64), "t": np.arange(n, dtype=float), "x": x, "u": u})
    channels = [Channel("x", "degC", role="state"), Channel("u", "%", role="input")]
    root = tmp_path_factory.mktemp("hidden-store")
    store.save(Dataset("hidden", table, channels, dt=1.0, cases=[{"label": "hidden"}]), store=root)
    return root


SPEC = {"kind": "sindy", "dataset": "hidden", "derivatives": {"method": "central"}, "library": {"degree": 1},
        "optimizer": {"thresholds": [0.01]}, "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]},
        "refine": {"enabled": False}, "input_filters": {"channels": ["u"], "tau_s": [TAU_Z]}}


def test_a_hidden_filtered_state_is_recovered_as_a_copy(hidden_store, tmp_path):
    res = identify(SindyRecipe.model_validate(SPEC), store_dir=hidden_store)
    plain = identify(SindyRecipe.model_validate({**SPEC, "input_filters": {}}), store_dir=hidden_store)
    name = copy_name("u", TAU_Z)
    assert name == "u_lp40s"
    m = res.final[None]
    terms = m.terms.names
    coef = dict(zip(terms, m.coef[:, 0]))
    # the exact equations: x' = -0.05 x + 0.08 z (central differences bias them by ~(A dt)^2/6)
    assert coef["x"] == pytest.approx(-A, rel=2e-3)
    assert coef[name] == pytest.approx(B, rel=2e-3)
    assert abs(coef.get("u", 0.0)) < 1e-3 and abs(coef.get("1", 0.0)) < 1e-2
    # the test piece's copy starts from the inputs logged before it: the free run is near exact
    rmse = res.sets["test"].rmse["x"]
    # measured 0.032 against 0.96 without the copy (what is left: the free run holds z over each step)
    assert rmse < 0.05 and rmse < plain.sets["test"].rmse["x"] / 15
    piece = res.pieces["test"][0]
    assert piece.u[0, 1] != pytest.approx(piece.u[0, 0], abs=0.1)  # not at rest: where the lead-in left it
    # saved and reloaded (JSON + npz), the model of the commands carries the copy as a state
    loaded = SindyModel.load(m.save(tmp_path / "model.json"))
    assert loaded.meta["input_filters"] == {name: ["u", TAU_Z]}
    cmd = loaded.to_model("commands", commands=True)
    assert cmd.state_names == ["x", name] and cmd.input_names == ["u"]
    t = np.arange(400.0)
    u = np.repeat([[2.0], [9.0], [5.0], [7.0]], 100, axis=0)
    z = first_order_lag(u, [TAU_Z], 1.0)
    a = simulate(cmd, t, np.array([B / A * 2.0, 2.0]), u, np.zeros((400, 0)))
    b = simulate(loaded.to_model("copies"), t, np.array([B / A * 2.0]), np.hstack([u, z]), np.zeros((400, 0)))
    np.testing.assert_allclose(a.x[:, 1], z[:, 0], atol=0.02)  # RK4 of the copy against the exact recursion
    # measured 0.071: the free run on the sampled copy holds it over each step, the state moves it within
    assert 1e-3 < np.max(np.abs(a.x[:, 0] - b.x[:, 0])) < 0.1


def test_plan_and_auto_time_constants():
    assert filter_plan(["a", "b"], ["b"], [10.0, 100.0]) == {"b_lp10s": ("b", 10.0), "b_lp100s": ("b", 100.0)}
    assert copy_name("T", 2.5) == "T_lp2p5s"
    with pytest.raises(ConfigError, match=r"input_filters.channels \['c'\] are not inputs"):
        filter_plan(["a"], ["c"], [1.0])
    sc = SC.Scales(10.0, 1000, 1000, 1000)
    sc.tau_slow = 40.0  # an eighth to twice the slowest time constant
    assert SC.filter_bank(sc) == [20.0, 40.0, 80.0]
    sc.tau_slow = 800.0  # at most a tenth of the shortest piece (9990 s)
    assert SC.filter_bank(sc) == [100.0, 316.1, 999.0]
    sc.tau_slow = 1e5  # all of them
    assert SC.filter_bank(sc) == [999.0]
    with pytest.raises(Exception, match="input_filters.tau_s must be"):
        SindyRecipe.model_validate({**SPEC, "input_filters": {"channels": ["u"], "tau_s": [0.0]}})
