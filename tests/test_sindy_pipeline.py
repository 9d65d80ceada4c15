"""``tmscal identify`` with ``kind = "sindy"`` end to end: Lorenz recovered through the whole
pipeline, the DaISy heating recipe through the CLI, bad inputs, a small BEV run, and no case
in two sets."""

import json
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from _lorenz import TRUE_COEF, lorenz_trajectory
from browser import assert_renders_cleanly
from tmscal.cli.main import run
from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.identify.sindy.pipeline import Option, headline, identify, pick
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.recipe import SindyRecipe
from tmscal.recipes import load_recipe

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
DAISY = RECIPES / "daisy-heating-sindy.toml"
BEV = RECIPES / "bev-sindy.toml"
POLY2 = RECIPES / "bev-sindy-poly2.toml"

# TRUE_COEF's rows are pysindy's PolynomialLibrary(degree=2) terms over x0, x1, x2, here named
# after the dataset's channels x1, x2, x3
PYSINDY_TERMS = ["1", "x1", "x2", "x3", "x1^2", "x1*x2", "x1*x3", "x2^2", "x2*x3", "x3^2"]


@pytest.fixture(scope="module")
def empty_store(tmp_path_factory):
    """A working store with nothing in it: datasets come from the shipped ones only."""
    return tmp_path_factory.mktemp("empty-store")


# --- a. Lorenz through the whole pipeline --------------------------------------------------
@pytest.fixture(scope="module")
def lorenz_store(tmp_path_factory):
    t, x = lorenz_trajectory()
    table = pd.DataFrame({"case": np.zeros(len(t), dtype=np.int64), "t": t, "x1": x[:, 0], "x2": x[:, 1], "x3": x[:, 2]})
    channels = [Channel(n, "1", role="state") for n in ("x1", "x2", "x3")]
    root = tmp_path_factory.mktemp("lorenz-store")
    store.save(Dataset("lorenz", table, channels, dt=0.002, cases=[{"label": "lorenz"}]), store=root)
    return root


@pytest.fixture(scope="module")
def lorenz(lorenz_store):
    # Thresholds are relative to each target's explained rms: on the training 60 % the weakest
    # true term, -x2 in x2', contributes 0.136 of x2''s rms. 1e-4 keeps spurious terms, 0.05
    # keeps exactly the true ones, 0.2 drops -x2. alpha: see test_lorenz (0.05 keeps 26 terms).
    recipe = SindyRecipe.model_validate({
        "kind": "sindy", "dataset": "lorenz",
        "filter": {"kind": "none"},
        "derivatives": {"method": "central"},
        "library": {"degree": 2},
        "optimizer": {"method": "stlsq", "alpha": 1e-8, "thresholds": [1e-4, 0.05, 0.2]},
        "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]},
        "refine": {"enabled": False},
    })
    return identify(recipe, store_dir=lorenz_store)


def test_lorenz_is_recovered_within_one_percent_through_the_pipeline(lorenz):
    names = lorenz.setup.library.names
    assert sorted(names) == sorted(PYSINDY_TERMS)
    coef = lorenz.selected.models[None].coef[[names.index(n) for n in PYSINDY_TERMS]].T
    np.testing.assert_array_equal(coef != 0, TRUE_COEF != 0)
    active = TRUE_COEF != 0
    worst = np.max(np.abs(coef[active] - TRUE_COEF[active]) / np.abs(TRUE_COEF[active]))
    assert worst < 0.01, worst


def test_lorenz_threshold_is_chosen_on_validation(lorenz):
    sel = lorenz.selected.options[None]
    assert (lorenz.selected.kind, sel.stage, sel.threshold) == ("global", "sparse", 0.05)
    active = {o.threshold: o.n_active for o in lorenz.sweep if o.stage == "sparse"}
    assert active[1e-4] > 7 and active[0.05] == 7 and active[0.2] == 6
    h = headline(lorenz)
    assert h["n_active_terms"] == 7 and h["n_diverged_test"] == 0 and h["n_diverged_validation"] == 0


# --- b. the DaISy heating recipe through the CLI ---------------------------------------------
@pytest.fixture(scope="module")
def daisy_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("daisy")
    code = run(["identify", str(DAISY), "--out", str(out / "reports"), "--store", str(out / "store"), "--quiet"])
    assert code == 0
    return out / "reports" / "daisy-heating-sindy" / "latest"


def test_daisy_summary_has_the_metrics_the_issue_names(daisy_run):
    summary = json.loads((daisy_run / "summary.json").read_text())
    assert summary["command"] == "identify" and summary["status"] == "ok"
    m = summary["metrics"]
    assert m["model_selected"] == "global"
    assert set(np.atleast_1d(m["lambda_selected"])) <= set(load_recipe(DAISY, "identify").optimizer.thresholds)
    assert m["n_active_terms"] >= 1
    rmse = m["states"]["y"]["test_sim_rmse"]
    # measured 3.00 K with the lamp's power u² (the linear output-error model: 8.44 K)
    assert math.isfinite(rmse) and 0 < rmse < 4
    assert m["refit"] == {"enabled": True, "fitted_on": "train + validation", "kept": {"global": "refit"}}
    assert m["states"]["y"]["divergence_bounds"][0] > -273.15 and m["states"]["y"]["test_sim_smape"] is not None
    assert m["n_diverged_test"] == 0
    oe = m["comparison"]["linear-oe"]
    assert oe["n_diverged_test"] == 0
    assert oe["delta_mean_test_sim_rmse_temperature"] > 0
    assert oe["delta_mean_test_sim_rmse_temperature"] == pytest.approx(oe["mean_test_sim_rmse_temperature"] - rmse)


def test_daisy_model_artifact_reloads_to_the_pipeline_model(daisy_run, empty_store):
    loaded = SindyModel.load(daisy_run / "artifacts" / "model.json")
    res = identify(load_recipe(DAISY, "identify"), compare=False, store_dir=empty_store)
    model = res.final[None]
    assert loaded.state_names == ["y"] and loaded.input_names == ["u"]
    np.testing.assert_array_equal(loaded.coef, model.coef)
    for p in res.pieces["test"]:
        np.testing.assert_allclose(loaded.rhs(p.x_raw, p.u, p.d), model.rhs(p.x_raw, p.u, p.d), rtol=1e-12, atol=1e-12)


def test_daisy_report_renders_cleanly(daisy_run):
    page = assert_renders_cleanly(daisy_run / "index.html")
    assert "linear-oe" in page.text
    assert page.n_svg >= 1


# --- c. bad inputs exit 2 with a message naming the problem ------------------------------------
@pytest.mark.parametrize(
    "command,sets,message",
    [
        ("identify", ['channels.states=["nope"]'], "channels ['nope'] are not in dataset 'daisy-heating'; it has ['u', 'y']"),
        ("identify", ["optimizer.bogus=1"], "unknown key 'optimizer.bogus'"),
        ("identify", ['models.candidates=["per_configuration"]'], "per_configuration, but case 'daisy-99-001-heating-system:train' has no attribute 'configuration'"),
        ("identify", ['models.candidates=["switched"]'], "'switched' needs 'global' and 'per_configuration' listed too"),
        ("identify", ["split.by=case"], "split by case needs at least 3 cases, the dataset has 1"),
        ("identify", ["optimizer.thresholds=[0.01, -1]"], "thresholds must be a non-empty list of positive numbers"),
        ("validate", [], "kind 'sindy' is a recipe for `tmscal identify`, not `tmscal validate`"),
    ],
)
def test_bad_inputs_exit_2_naming_the_problem(tmp_path, capsys, command, sets, message):
    argv = [command, str(DAISY), "--out", str(tmp_path), "--quiet"]
    if command == "identify":
        argv += ["--store", str(tmp_path / "store")]
    for s in sets:
        argv += ["--set", s]
    assert run(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err, err
    assert "Traceback" not in err


def test_pick_takes_the_refined_model_only_when_it_diverges_no_more_than_the_best():
    def opt(stage, div, score, n=10):
        return Option(None, 0.1, stage, None, [], div, score, n)

    sparse, refined = opt("sparse", 0, 0.010), opt("refined", 0, 0.012)
    assert pick([sparse, refined]) is sparse  # validation decides
    assert pick([sparse, refined], "refined") is refined  # the output-error fit is preferred
    diverging = opt("refined", 1, 0.001)
    assert pick([sparse, diverging]) is sparse and pick([sparse, diverging], "refined") is sparse
    assert pick([opt("sparse", 0, 0.01, n=12), opt("sparse", 0, 0.01, n=8)]).n_active == 8  # fewer terms on a tie


# --- d. and e. a small BEV run ---------------------------------------------------------------
@pytest.fixture(scope="module")
def bev(empty_store):
    recipe = load_recipe(BEV, "identify", overrides=[
        'models.candidates=["global"]', "refine.enabled=false", "evaluate.datasets=[]", "compare=[]", "acceptance={}",
    ])
    return identify(recipe, store_dir=empty_store)


def test_small_bev_run_does_not_diverge_and_tracks_temperatures(bev):
    h = headline(bev)
    assert h["model_selected"] == "global"
    assert h["n_diverged_validation"] == 0 and h["n_diverged_test"] == 0
    # measured 0.577 K mean, 0.973 K worst, 0.97 % flow SMAPE (seed 0, shipped dataset, no refinement,
    # contraction constraints; 0.584 / 0.987 K without them; 1.78 % flows before the inputs were lagged)
    assert h["mean_test_sim_rmse_temperature"] < 1.0
    assert h["max_test_sim_rmse_temperature"] < 2.0
    assert h["mean_test_sim_smape_flow"] < 1.3
    assert bev.input_lags == {"V1": 2.5, "V2": 3.0, "V3": 3.0, "P_ED": 1.5, "P_Bat": 2.0}  # the plant's + 0.5 s (filtered flows)


def test_no_case_is_in_two_sets(bev):
    names = {s: [p.name for p in bev.pieces[s]] for s in ("train", "validation", "test")}
    labels = [a["label"] for a in bev.dataset.cases]
    assert sorted(n for v in names.values() for n in v) == sorted(labels)
    for a, b in (("train", "validation"), ("train", "test"), ("validation", "test")):
        assert not set(names[a]) & set(names[b]), (a, b)
    # each set's free-run errors are over exactly its own pieces, and whole cases
    for s, v in names.items():
        assert bev.sets[s].names == v
    assert all(p.n == 1801 for v in bev.pieces.values() for p in v)


@pytest.mark.slow
def test_poly2_recipe_passes_its_gate_on_the_shipped_dataset(empty_store):
    # measured: 0 / 0 divergences, 0.356 K mean and 0.984 K worst test temperature RMSE (4.5 min on 2 cores)
    recipe = load_recipe(POLY2, "identify", overrides=["compare=[]", "evaluate.datasets=[]"])
    h = headline(identify(recipe, store_dir=empty_store))
    assert h["n_diverged_validation"] == 0 and h["n_diverged_test"] == 0
    assert h["mean_test_sim_rmse_temperature"] <= 0.5
