"""`tmscal identify` with kind = "greybox": the shipped recipes end to end (summary, engine store, report)."""

import json

import pytest

from browser import assert_renders_cleanly
from tmscal import engines
from tmscal.cli.main import run
from tmscal.models.artifacts import load_model
from tmscal.paths import repo_root

RECIPES = repo_root() / "recipes"


def _summary(out, name):
    return json.loads((out / name / "latest" / "summary.json").read_text())


def test_daisy_exchanger_structure_beats_the_linear_output_error_model(tmp_path):
    out = tmp_path / "r"
    assert run(["identify", str(RECIPES / "daisy-exchanger-greybox.toml"), "--out", str(out), "-q"]) == 0
    s = _summary(out, "daisy-exchanger-greybox")
    m = s["metrics"]
    assert s["status"] == "ok" and m["structure"] == "steam_exchanger"
    assert m["test_sim_rmse_K"] < m["baseline"]["test_sim_rmse_K"] < 1.0  # measured: 0.55 against 0.66 K
    assert m["parameters"]["T_s"]["value"] > 100.0  # the steam side above every outlet temperature
    assert m["error_vs_input_changes"]["significant"]  # what a first-order structure cannot capture
    page = assert_renders_cleanly(out / "daisy-exchanger-greybox" / "latest" / "index.html")
    assert page.n_svg >= 1 and "non-minimum-phase" in page.text


def test_dyno_quick_recipe_identifies_validates_and_reports(tmp_path):
    out, st = tmp_path / "r", tmp_path / "s"
    code = run(["identify", str(RECIPES / "dyno-greybox-quick.toml"), "--out", str(out), "--store", str(st), "-q",
                "--set", "engine_store.save=true", "--set", "engine_store.name=quick"])
    s = _summary(out, "dyno-greybox-quick")
    assert code == {"ok": 0, "degraded": 4}[s["status"]]
    m = s["metrics"]
    assert m["validation_rmse_coolant_K"] < 3.0 and m["validation_rmse_oil_K"] < 4.0
    # the shared simple baselines: holding the first value is the pooled RMSE the headline quotes
    b = m["baselines"]["T_eng_out_c"]
    assert set(b) == {"hold", "mean", "static"} and b["hold"] == m["baseline_rmse_coolant_K"]
    assert m["validation_rmse_coolant_K"] < min(b.values())
    assert m["n_steady_points"] >= 20 and m["steps"]["engine steady state"]["status"] == "ok"
    # the coolant's fluid is too fast for 1 Hz samples of a noisy inlet: said, and it does not degrade the run
    (notice,) = [w for w in s["warnings"] if w["code"] == "engine_mass_inlet_noise"]
    assert "m_eng_c" in notice["message"] and notice["degrades"] is False
    p = m["parameters"]["kA_hot_c"]
    assert set(p) == {"value", "ci95", "true", "rel_error", "identifiable"} and p["true"] == 0.03
    # registered in the engine store, and the model reloads to the same parameters
    entry = engines.latest("quick", "model", st)
    assert entry.version == 1 and m["engine"]["version"] == 1
    model = load_model(entry.file)
    assert model.name == "dyno_greybox" and model.nx == 12
    assert model.p[[q.name for q in model.params].index("kA_hot_c")] == pytest.approx(p["value"])
    page = assert_renders_cleanly(out / "dyno-greybox-quick" / "latest" / "index.html")
    assert "Validation" in page.text and page.n_svg >= 3


@pytest.mark.slow
def test_dyno_recipe_meets_its_targets(tmp_path):
    out = tmp_path / "r"
    run(["identify", str(RECIPES / "dyno-greybox.toml"), "--out", str(out), "--store", str(tmp_path / "s"), "-q"])
    m = _summary(out, "dyno-greybox")["metrics"]
    assert m["validation_rmse_coolant_K"] <= 1.2 and m["validation_rmse_oil_K"] <= 2.2


@pytest.mark.slow
def test_ideal_campaign_recovers_every_identifiable_parameter_within_2_percent(tmp_path):
    # noise-free grey-box plant: the noise-derived slope limits fall to their floor and keep only settled holds
    st, out = tmp_path / "s", tmp_path / "r"
    assert run(["datasets", "make", "dyno", "--ideal", "--noise", "0", "--dataset", "dyno-ideal", "--store", str(st)]) in (0, 1)
    run(["identify", str(RECIPES / "dyno-greybox-quick.toml"), "--dataset", "dyno-ideal", "--store", str(st),
         "--out", str(out), "-q"])
    m = _summary(out, "dyno-greybox-quick")["metrics"]
    assert m["steady_state"]["slope_limits"]["T_eng_out_c"] == 1e-6 and m["n_steady_points"] >= 12
    errs = {k: abs(p["rel_error"]) for k, p in m["parameters"].items() if p["identifiable"] and p["rel_error"] is not None}
    assert len(errs) >= 35 and max(errs.values()) <= 0.02, sorted(errs.items(), key=lambda kv: -kv[1])[:3]
