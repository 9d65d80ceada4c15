"""Nothing fails silently in identify: a diverging selection (of a channel that is not a
temperature), a failed refinement, a failed comparison and bad sampling each give a non-ok
status, a named warning and the documented exit code; the refit on train + validation; the
divergence bounds.
"""

import json

import numpy as np
import pandas as pd
import pytest

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.identify import evaluate as E
from tmscal.identify.pieces import Piece, Roles
from tmscal.identify.sindy.pipeline import identify
from tmscal.identify.sindy.recipe import SindyRecipe


def _save(root, name, t, columns: dict, units: dict, roles: dict, dt=1.0):
    table = pd.DataFrame({"case": np.zeros(len(t), dtype=np.int64), "t": t, **columns})
    channels = [Channel(n, units[n], role=roles[n]) for n in columns]
    store.save(Dataset(name, table, channels, dt=dt, cases=[{"label": name}]), store=root)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("failures")
    rng = np.random.default_rng(0)
    # a heat flux that climbs steadily (an integrator of a constant input): a model dq/dt = c·q
    # (no input, no constant) fits it with c > 0 and grows without end
    n = 3000
    t = np.arange(n, dtype=float)
    _save(root, "ramp", t, {"q": 1.0 + 0.01 * t + rng.normal(0, 0.01, n), "u": np.full(n, 0.01)},
          {"q": "W/m2", "u": "1"}, {"q": "state", "u": "input"})
    # a first-order lag x' = (2·u - x)/20 whose input is constant over the first half and steps
    # after it: the gain is identifiable only with the validation part
    u = np.r_[np.full(1500, 1.0), np.repeat(rng.uniform(0, 2, 38), 40)[:1500]]
    x = np.empty(len(u))
    x[0] = 2.0
    for k in range(len(u) - 1):
        x[k + 1] = 2 * u[k] + (x[k] - 2 * u[k]) * np.exp(-1 / 20)
    _save(root, "late", np.arange(len(u), dtype=float), {"x": x + rng.normal(0, 0.005, len(u)), "u": u},
          {"x": "degC", "u": "1"}, {"x": "state", "u": "input"})
    return root


RAMP_BAD = {
    "kind": "sindy", "dataset": "ramp", "channels": {"states": ["q"], "inputs": []},
    "derivatives": {"method": "central"}, "library": {"degree": 1, "include_bias": False},
    "optimizer": {"thresholds": [0.01, 0.1]}, "split": {"by": "time", "fractions": [0.2, 0.6, 0.2]},
    "refine": {"enabled": False},
}


def _recipe(tmp_path, spec: dict, name="r"):
    lines = []

    def emit(prefix, d):
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        if prefix:
            lines.append(f"[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {json.dumps(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", spec)
    path = tmp_path / f"{name}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _run(tmp_path, data, spec, extra=()):
    code = run(["identify", str(_recipe(tmp_path, spec)), "--out", str(tmp_path / "out"), "--store", str(data), "--quiet", *extra])
    summary = json.loads((tmp_path / "out" / "r" / "latest" / "summary.json").read_text())
    return code, summary


def test_a_heat_flux_that_blows_up_in_every_candidate_is_degraded_not_ok(tmp_path, data):
    code, s = _run(tmp_path, data, RAMP_BAD)
    assert code == 4 and s["status"] == "degraded"
    w = {x["code"]: x for x in s["warnings"]}
    assert "selected_model_diverged" in w and w["selected_model_diverged"]["degrades"]
    assert "every candidate diverged" in w["selected_model_diverged"]["message"]
    assert "'q'" in w["selected_model_diverged"]["message"] and "left its bounds" in w["selected_model_diverged"]["message"]
    m = s["metrics"]
    assert m["n_diverged_validation"] == 1
    lo, hi = m["states"]["q"]["divergence_bounds"]  # the fitted range 1..25 W/m² widened by its span
    assert lo == pytest.approx(1 - 24, abs=0.2) and hi == pytest.approx(25 + 24, abs=0.2)
    page = (tmp_path / "out" / "r" / "latest" / "index.html").read_text()
    assert page.index("selected_model_diverged") < page.index("Headline")


def test_a_refinement_that_cannot_run_degrades_the_run_and_names_the_key(tmp_path, data):
    spec = {**RAMP_BAD, "library": {"degree": 1}, "channels": {"states": ["q"], "inputs": ["u"]},
            "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]}, "refine": {"segment_s": 5000, "prefer": "refined"}}
    code, s = _run(tmp_path, data, spec)
    assert code == 4 and s["status"] == "degraded"
    w = [x for x in s["warnings"] if x["code"] == "refine_failed"]
    assert w and "no case has 5001 samples for one segment (the longest has 1800)" in w[0]["message"]
    assert "refine.segment_s" in w[0]["message"]


def test_a_failing_comparison_degrades_the_run(tmp_path, data):
    spec = {**RAMP_BAD, "library": {"degree": 1}, "channels": {"states": ["q"], "inputs": ["u"]},
            "split": {"by": "time", "fractions": [0.6, 0.2, 0.2]}, "refine": {"enabled": False}}
    path = _recipe(tmp_path, spec)
    path.write_text(path.read_text() + '[[compare]]\nname = "long-window"\nset = { "derivatives.method" = "smoothed_fd", '
                    '"derivatives.options" = { window_length = 2001 } }\n')
    code = run(["identify", str(path), "--out", str(tmp_path / "out"), "--store", str(data), "--quiet"])
    s = json.loads((tmp_path / "out" / "r" / "latest" / "summary.json").read_text())
    assert code == 4 and s["status"] == "degraded"
    w = [x for x in s["warnings"] if x["code"] == "comparison_failed"]
    assert w and "long-window" in w[0]["message"] and "derivatives.options.window_length" in w[0]["message"]
    assert s["metrics"]["comparison"]["long-window"]["status"] == "failed"


def test_the_refit_on_train_and_validation_learns_what_only_validation_shows(data):
    spec = {"kind": "sindy", "dataset": "late", "derivatives": {"method": "central"}, "library": {"degree": 1},
            "optimizer": {"thresholds": [0.001]}, "split": {"by": "time", "fractions": [0.5, 0.2, 0.3]},
            "refine": {"enabled": False}}
    with_refit = identify(SindyRecipe.model_validate(spec), store_dir=data)
    without = identify(SindyRecipe.model_validate({**spec, "split": {**spec["split"], "refit": False}}), store_dir=data)
    assert with_refit.refit["fitted_on"] == "train + validation" and without.refit["fitted_on"] == "train"
    # training holds u = 1 only, so the gain on u and the constant cannot be told apart there
    model = with_refit.final[None]
    names = model.terms.names
    np.testing.assert_allclose(model.coef[names.index("u"), 0], 0.1, rtol=0.1)  # 2/20 (central differences of held steps: 0.095)
    np.testing.assert_allclose(model.coef[names.index("x"), 0], -0.05, rtol=0.1)
    assert with_refit.sets["test"].rmse["x"] < 0.05 < without.sets["test"].rmse["x"]
    # validation is the selection's (fitted on train only) in both
    assert with_refit.sets["validation"].rmse == without.sets["validation"].rmse


def test_unevenly_sampled_data_is_refused_naming_the_ingest_option(tmp_path, data):
    t = np.cumsum(np.r_[0.0, np.tile([0.5, 1.5], 200)])
    table = pd.DataFrame({"case": np.zeros(len(t), dtype=np.int64), "t": t, "x": np.sin(t / 50)})
    store.save(Dataset("uneven", table, [Channel("x", "degC", role="state")], dt=None, cases=[{"label": "uneven"}]),
               store=tmp_path)
    spec = {"kind": "sindy", "dataset": "uneven", "split": {"by": "time"}}
    with pytest.raises(Exception, match=r"not uniform \(steps from 0.5 to 1.5 s\).*--resample STEP"):
        identify(SindyRecipe.model_validate(spec), store_dir=tmp_path)


def test_bounds_come_from_the_fitted_range_within_physical_limits():
    p = Piece("p", {}, np.arange(3.0), np.array([[-200.0, 1.0], [-100.0, 3.0], [-190.0, 2.0]]), np.zeros((3, 0)),
              np.zeros((3, 0)), np.array([[0.0], [10.0], [5.0]]))
    b = E.divergence_bounds([p], Roles(["T", "x"], [], [], ["q"]), {"T": "degC", "x": "1", "q": "W/m2"})
    assert (b["T"].lower, b["T"].upper) == (-273.15, 0.0)  # -300 would pass absolute zero
    assert (b["x"].lower, b["x"].upper) == (-1.0, 5.0)
    assert (b["q"].lower, b["q"].upper) == (-10.0, 20.0)
    # judged on a piece whose measurements reach 30, the bounds widen to hold them by a span
    assert b["q"].widened(np.array([0.0, 30.0])) == (-10.0, 40.0)


def test_free_runs_start_from_the_filtered_or_the_raw_first_sample(data):
    spec = {"kind": "sindy", "dataset": "late", "derivatives": {"method": "central"}, "library": {"degree": 1},
            "filter": {"kind": "forward", "window": 5}, "optimizer": {"thresholds": [0.001]},
            "split": {"by": "time", "fractions": [0.5, 0.2, 0.3]}, "refine": {"enabled": False}}
    res = identify(SindyRecipe.model_validate(spec), store_dir=data)
    p = res.pieces["test"][0]
    assert p.x[0, 0] != p.x_raw[0, 0]
    for initial, start in (("filtered", p.x[0, 0]), ("raw", p.x_raw[0, 0])):
        judge = E.Judge(res.judge.roles, res.judge.units, res.judge.bounds, initial)
        assert E.free_run(res.final[None], p, judge).x[0, 0] == start


def _simulated(name: str, plant: str, seed: int, perturb: float, UA: float) -> Dataset:
    table = pd.DataFrame({"case": [0, 0], "t": [0.0, 1.0], "x": [1.0, 2.0]})
    prov = {"plant": plant, "seed": seed, "perturb": perturb, "plant_params": {"UA": {"value": UA, "unit": "W/K"}},
            "command_line": f"tmscal datasets make {plant} --cases 4 --seed {seed} --perturb {perturb:g} --dataset {name}"}
    return Dataset(name, table, [Channel("x", "degC", role="state")], dt=1.0, cases=[{"label": name}], provenance=prov)


def test_an_evaluate_dataset_from_another_plant_is_named_with_the_command_that_makes_it_from_the_training_one():
    from tmscal.identify.runner import other_plant

    trained = _simulated("bev-p11", "bev", 11, 0.1, 361.4)
    msg = other_plant(trained, _simulated("bev-ambients", "bev", 1, 0.0, 400.0))
    assert "'bev-ambients' was simulated from another plant than the training data 'bev-p11'" in msg
    assert "(bev perturb 0.0 seed 1 against bev perturb 0.1 seed 11; 1 parameters differ)" in msg
    assert msg.endswith("make it from the training plant: tmscal datasets make bev --cases 4 --seed 11 --perturb 0.1 "
                        "--dataset bev-ambients")
    # another seed of the nominal plant (perturb 0) is the same plant; a recording is no simulation
    assert other_plant(_simulated("a", "bev", 0, 0.0, 400.0), _simulated("b", "bev", 1, 0.0, 400.0)) is None
    recording = Dataset("rig", trained.table, trained.channels, dt=1.0, cases=[{"label": "rig"}])
    assert other_plant(trained, recording) is None
    # a hand-edited provenance is compared, not trusted: a parameter missing or malformed differs
    odd = _simulated("odd", "bev", 11, 0.1, 361.4)
    odd.provenance["plant_params"] = {"UA": "junk", "C": {"value": 1.0}}
    assert "2 parameters differ" in other_plant(trained, odd)
    odd.provenance["plant_params"] = "junk"
    assert other_plant(trained, odd) is None
