"""Latent states: a known two-state linear system recovered from its first state alone, the
artifact reloaded in a fresh process, and the ladder taking the rung only when it wins."""

import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.identify.sindy import latent as LT
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.pipeline import SINDY, headline, identify
from tmscal.identify.sindy.recipe import SindyRecipe
from tmscal.models.artifacts import load_model
from tmscal.models.simulate import simulate

# x' = -0.05 x + 0.02 u + 0.08 z (measured), z' = (u - z)/40 (not): eigenvalues -0.05 and -0.025
A_TRUE = np.array([[-0.05, 0.08], [0.0, -1 / 40.0]])
B_TRUE = np.array([[0.02], [1 / 40.0]])


def _dataset(root, name, a, b, seed, noise=0.005):
    rng = np.random.default_rng(seed)
    n = 3000
    u = np.repeat(rng.uniform(0, 10, n // 60), 60)
    Phi, Gam = LT.discrete(a, b, 1.0)
    s = LT.rest(a, b, u[:1])
    x = np.empty(n)
    for k in range(n):
        x[k] = s[0]
        s = Phi @ s + Gam[:, 0] * u[k]
    x += rng.normal(0, noise, n)
    table = pd.DataFrame({"case": np.zeros(n, dtype=np.int64), "t": np.arange(n, dtype=float), "x": x, "u": u})
    channels = [Channel("x", "degC", role="state"), Channel("u", "%", role="input")]
    store.save(Dataset(name, table, channels, dt=1.0, cases=[{"label": name}]), store=root)


@pytest.fixture(scope="module")
def stores(tmp_path_factory):
    root = tmp_path_factory.mktemp("latent-store")
    _dataset(root, "hidden", A_TRUE, B_TRUE, 3)
    _dataset(root, "plain", A_TRUE[:1, :1], B_TRUE[:1], 4, 0.05)  # x' = -0.05 x + 0.02 u: nothing hidden
    return root


def _recipe(dataset):
    return SindyRecipe.model_validate({
        "kind": "sindy", "dataset": dataset, "derivatives": {"method": "central"}, "library": {"degree": 1},
        "optimizer": {"thresholds": [0.01]}, "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]},
        "refine": {"segment_s": [1700.0], "n_segments": [1], "max_iter": 30},
        "ladder": [{"name": "linear"}, {"name": "+1 latent", "set": {"latent.n_states": 1}}]})


@pytest.fixture(scope="module")
def hidden(stores):
    return identify(_recipe("hidden"), store_dir=stores)


def test_the_hidden_state_is_recovered_from_the_first_state_alone(hidden):
    res = hidden
    assert [r.get("selected") for r in res.ladder] == [False, True]
    m = res.final[None]
    lat = m.meta["latent"]
    coef = dict(zip(m.terms.names, m.coef[:, 0]))
    K, A, B = coef[lat["states"][0]], lat["A"][0][0], lat["B"][0][0]
    full = np.array([[coef["x"], K], [0.0, A]])
    # the realisation is one of several (which mode the measured state keeps is free): its
    # eigenvalues and its transfer function x/u = (c·s + c·λ_z + K·B) / ((s - λ_x)(s - λ_z)) are not
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(full).real), [-0.05, -0.025], rtol=0.03)
    assert coef["u"] == pytest.approx(0.02, rel=0.03)
    assert coef["u"] * -A + K * B == pytest.approx(0.02 * 0.025 + 0.08 / 40, rel=0.03)
    assert abs(coef.get("1", 0.0)) < 0.01
    lin = next(r for r in res.ladder if r["name"] == "linear")
    # measured 0.0063 K (the noise is 0.005 K) against 0.43 K for the linear rung on validation
    assert res.ladder[1]["validation_sim_rmse"]["x"] < 0.01 < lin["validation_sim_rmse"]["x"] / 20
    assert res.sets["test"].rmse["x"] < 0.01
    _, _, notes = SINDY.describe(res, headline(res))
    assert any(n.startswith("Latent states latent1: z' = A z + B u over u, time constants ") for n in notes)


def test_the_latent_model_reloads_in_a_fresh_process(hidden, tmp_path):
    m = hidden.final[None]
    again = SindyModel.load(m.save(tmp_path / "own.json"))
    assert again.meta["latent"] == json.loads(json.dumps(m.meta["latent"]))
    # the run's own artifact through load_model: fitted (the series an input) or on the commands (a state)
    assert load_model(tmp_path / "own.json").input_names == ["u", "latent1"]
    assert load_model(tmp_path / "own.json", commands=True).state_names == ["x", "latent1"]
    path = m.save_model(tmp_path / "model.json", "hidden")
    cmd = m.to_model("commands", commands=True)
    assert cmd.state_names == ["x", m.meta["latent"]["states"][0]] and cmd.input_names == ["u"]
    u = np.repeat([[2.0], [9.0], [5.0]], 100, axis=0)
    A, B = np.array(m.meta["latent"]["A"]), np.array(m.meta["latent"]["B"])
    x0 = np.array([3.0, *LT.rest(A, B, u[0])])
    t = np.arange(300.0)
    here = simulate(cmd, t, x0, u, np.zeros((300, 0))).x
    code = ("import json, sys, numpy as np; from tmscal.models.artifacts import load_model; from tmscal.models.simulate import simulate; "
            f"m = load_model({str(path)!r}); u = np.repeat([[2.0], [9.0], [5.0]], 100, axis=0); "
            f"r = simulate(m, np.arange(300.0), np.array({x0.tolist()}), u, np.zeros((300, 0))); print(json.dumps(r.x.tolist()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    np.testing.assert_allclose(np.array(json.loads(out)), here, rtol=1e-12, atol=1e-12)
    # the commands' model against the fitted one reading the latent series as an input
    piece = LT.apply_latent([hidden.pieces["test"][0]], m)[0]
    z = LT.latent_series(piece, A, B, 1, held=True)
    np.testing.assert_allclose(piece.u[:, -1], z[:, 0])
    bare = type(piece)("p", {}, t, np.zeros((300, 1)), u, np.zeros((300, 0)), np.zeros((300, 0)))
    np.testing.assert_allclose(LT.latent_series(bare, A, B, 1)[0], x0[1:])  # from rest at the first command
    fitted = simulate(m.to_model("fitted"), t, x0[:1], np.hstack([u, LT.latent_series(bare, A, B, 1, held=True)]),
                      np.zeros((300, 0))).x
    assert np.max(np.abs(fitted[:, 0] - here[:, 0])) < 0.02  # the column holds each step's mean


def test_the_ladder_keeps_the_smaller_rung_when_nothing_is_hidden(stores):
    res = identify(_recipe("plain"), store_dir=stores)
    rows = {r["name"]: r for r in res.ladder}
    assert rows["linear"]["selected"] and not rows["+1 latent"]["selected"]
    assert rows["+1 latent"]["validation_score"] >= rows["linear"]["validation_score"] * (1 - 0.05)
    assert "latent" not in res.final[None].meta
