"""The trivial end-to-end: `tmscal validate recipes/demo-pi.toml` and its report."""

import json

import pytest

from browser import assert_renders_cleanly
from tmscal.cli.main import run
from tmscal.paths import shipped_recipes

DEMO = shipped_recipes() / "demo-pi.toml"


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("reports")
    code = run(["validate", str(DEMO), "--out", str(out), "--quiet"])
    return code, out / "demo-pi" / "latest"


def test_demo_runs_and_passes_acceptance(demo_run):
    code, run_dir = demo_run
    assert code == 0
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["command"] == "validate" and s["status"] == "ok" and s["recipe"]["name"] == "demo-pi"
    pi = s["metrics"]["controllers"]["pi"]
    assert pi["status"] == "ok" and pi["n_samples"] == 1801 and pi["n_solver_failures"] == 0
    # warm-up from 25 degC with the valve shut takes (60-25) K * 40 kJ/K / 10 kW ≈ 140 s, plus the
    # 60 -> 75 step ≈ 60 s, so at least ~200 s outside ±1 K; a working loop adds little to that
    assert 200 < pi["T"]["time_outside_band_s"] <= 420
    assert [a["passed"] for a in s["acceptance"]] == [True, True]


def test_demo_reaches_the_hand_computed_steady_state(demo_run):
    _, run_dir = demo_run
    doc = json.loads((run_dir / "artifacts" / "report.json").read_text())
    assert doc["sections"][0]["title"] == "Closed loop"
    # End: r = 55 degC, Q = 16 kW, T_cool = 30, T_amb = 25 -> V = (16 - 0.02*30) / (0.8*25) = 0.77
    import numpy as np
    arrays = np.load(run_dir / "artifacts" / "figures.npz")
    fig = doc["sections"][0]["figures"][0]
    v = arrays[fig["panels"][1]["series"][0]["y"]]
    assert np.mean(v[-100:]) == pytest.approx(0.77, abs=0.01)


def test_acceptance_failure_exits_1_after_writing_the_report(tmp_path):
    code = run(["validate", str(DEMO), "--out", str(tmp_path), "--quiet",
                "--set", 'acceptance={"controllers.pi.T.rmse" = "<= 0.01"}'])
    assert code == 1
    s = json.loads((tmp_path / "demo-pi" / "latest" / "summary.json").read_text())
    assert s["status"] == "acceptance_failed" and (tmp_path / "demo-pi" / "latest" / "index.html").is_file()


def test_acceptance_on_a_metric_the_run_lacks_is_exit_2(tmp_path, capsys):
    code = run(["validate", str(DEMO), "--out", str(tmp_path), "--quiet",
                "--set", 'acceptance={"controllers.pi.T.nope" = "<= 1"}'])
    assert code == 2
    assert "which this run does not produce" in capsys.readouterr().err


def test_recipe_kind_for_another_command_is_exit_2(tmp_path, capsys):
    assert run(["identify", str(DEMO), "--out", str(tmp_path)]) == 2
    assert "is a recipe for `tmscal validate`" in capsys.readouterr().err


def test_report_renders_in_chromium_and_rerenders(demo_run):
    _, run_dir = demo_run
    page = assert_renders_cleanly(run_dir / "index.html")
    assert "Closed-loop response" in page.text
    before = (run_dir / "index.html").read_text()
    assert run(["report", str(run_dir)]) == 0
    assert (run_dir / "index.html").read_text() == before
