"""The HETV dataset makers, the ``kind = "grnn"`` recipe end to end, and the plant running on the fitted GRNN."""

import json
import re

import numpy as np
import pytest

from tmscal.cli.common import run_recipe
from tmscal.data import store
from tmscal.errors import ConfigError, NotFoundError
from tmscal.identify.grnn.model import load_grnn
from tmscal.models.simulate import simulate
from tmscal.plants import hetv
from tmscal.plants import hetv_bench as HB
from tmscal.plants.hetv_make import cycle_disturbances, make_hetv_bench, plant_params
from tmscal.plants.registry import make_dataset, plant_model
from tmscal.plants.cycles import load_cycle_table


def test_bench_campaign_is_a_dataset_of_points_with_one_percent_noise(tmp_path):
    ds = make_hetv_bench(seed=3, points=400)
    assert ds.n_cases == 400 and len(ds.table) == 400 and ds.dt is None
    assert (ds.table["t"] == 0).all() and ds.provenance["layout"] == "points"
    assert ds.names_by_role("input") == HB.INPUTS and ds.names_by_role("output") == HB.OUTPUTS
    E, Q = ds.table[HB.INPUTS].to_numpy(), ds.table[HB.OUTPUTS].to_numpy()
    truth = HB.noise_free(ds, E)
    sigma = np.array([ds.provenance["noise_sigma_kW"][k] for k in HB.OUTPUTS])
    np.testing.assert_allclose(sigma, 0.01 * (truth.max(axis=0) - truth.min(axis=0)), rtol=1e-12)
    np.testing.assert_allclose((Q - truth).std(axis=0) / sigma, 1.0, atol=0.12)
    assert E[:, 0].min() >= 0 and np.all(E[:, 0] <= HB.full_load_torque(E[:, 1], HB.nominal_bench()) + 1e-9)
    for k, (lo, hi) in HB.RANGES.items():
        if hi is not None:
            assert lo <= ds.table[k].min() and ds.table[k].max() <= hi
    store.save(ds, tmp_path)
    again = store.load(ds.name, tmp_path)
    assert again.n_cases == 400 and again.dt is None and again.content_sha256() == ds.content_sha256()
    # another seed is another campaign; a perturbed one another engine
    other = make_hetv_bench(seed=4, points=400, perturb=0.1)
    assert not np.allclose(other.table["Q_blk"], ds.table["Q_blk"])
    assert other.provenance["map_params"]["k_blk"]["value"] != HB.BENCH["k_blk"][0]


@pytest.fixture(scope="module")
def grnn_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("grnn")
    st, out = root / "store", root / "reports"
    store.save(make_hetv_bench(seed=11, points=500, name="bench-a"), st)
    store.save(make_hetv_bench(seed=12, points=200, name="bench-b"), st)
    recipe = root / "bench-grnn.toml"
    recipe.write_text('kind = "grnn"\ndataset = "bench-a"\nseed = 2\n[evaluate]\ndatasets = ["bench-b"]\n'
                      '[[compare]]\nname = "fixed"\nset = { "grnn.select" = "none" }\n'
                      '[acceptance]\n"outputs.Q_blk.r2_test" = ">= 0.98"\n')
    code = run_recipe("identify", recipe, store=st, out=out, quiet=True)
    run = out / "bench-grnn" / "latest"
    return code, json.loads((run / "summary.json").read_text()), run, st


def test_grnn_recipe_writes_its_metrics_and_a_reloadable_artifact(grnn_run):
    code, summary, run, st = grnn_run
    assert code == 0 and summary["status"] == "ok"
    m = summary["metrics"]
    for k in HB.OUTPUTS:
        assert m["outputs"][k]["r2_test"] > 0.98 and 0 < m["outputs"][k]["rmse_test_kW"] < 6.0
        assert m["outputs"][k]["r2_test"] > m["outputs"][k]["r2_test_linear"]  # beats the linear baseline
        assert m["outputs"][k]["rmse_vs_map_kW"] < m["outputs"][k]["rmse_test_kW"]  # the noise is in the test error
    assert set(m["sigma"]) == set(HB.INPUTS) and m["select_s"] > 0
    assert m["n_cases"] == {"train": 300, "validation": 100, "test": 100} and m["n_centres"] == 400
    assert m["comparison"]["fixed"]["min_r2_test"] < m["min_r2_test"]  # σ = 0.13 as given is worse than chosen
    # the artifact reloads and gives the [evaluate] figures again
    model = load_grnn(run / "artifacts" / "grnn.json")
    ds = store.load("bench-b", st)
    P = model.predict(ds.table[HB.INPUTS].to_numpy())
    Y = ds.table[HB.OUTPUTS].to_numpy()
    r2 = 1 - ((P - Y) ** 2).sum(axis=0) / ((Y - Y.mean(axis=0)) ** 2).sum(axis=0)
    np.testing.assert_allclose(r2, [m["evaluate"]["bench-b"]["outputs"][k]["r2"] for k in HB.OUTPUTS], rtol=1e-12)
    assert (run / "index.html").is_file()


def test_hetv_plant_runs_on_the_fitted_grnn(grnn_run):
    _, _, run, _ = grnn_run
    path = str(run / "artifacts" / "grnn.json")
    bench = plant_model("hetv")
    on_grnn = plant_model("hetv", options={"heat_map": {"run": str(run)}})
    assert on_grnn.name == "hetv_grnn" and on_grnn.meta["symbolic"] == "MX"
    assert plant_model("hetv", options={"heat_map": {"artifact": path}}).name == "hetv_grnn"
    c = load_cycle_table("hetv_tracked")
    plant, vehicle = plant_params(0, 0.0)
    n = 400
    d, _ = cycle_disturbances(c.columns, plant, vehicle, 45.0)
    u = np.tile([hetv.N_FAN_MAX, 0.8 * hetv.N_PUMP_MAX, 0.8 * hetv.N_PUMP_MAX], (n, 1))
    runs = {}
    for name, m in (("bench", bench), ("grnn", on_grnn)):
        res = simulate(m, c.t[:n], hetv.initial_state(m, 45.0, u[0]), u, d[:n], method="rk4", substeps=hetv.SUBSTEPS)
        assert res.success, res.message
        runs[name] = dict(zip(m.output_names, res.y.T))
    assert np.max(np.abs(runs["grnn"]["T_high_in"] - runs["bench"]["T_high_in"])) < 2.0
    assert np.max(np.abs(runs["grnn"]["Q_blk"] - runs["bench"]["Q_blk"])) < 15.0


def test_grnn_recipe_is_the_shared_identify_recipe_without_what_only_time_series_have(tmp_path):
    from tmscal.identify.grnn.recipe import GRNNRecipe
    from tmscal.identify.grnn.runner import _split
    from tmscal.recipes import load_recipe

    path = tmp_path / "g.toml"
    base = 'kind = "grnn"\ndataset = "bench"\n'
    for extra, named in (('[filter]\nkind = "forward"\nwindow = 3\n', "[filter]"), ('[split]\nby = "time"\n', 'split.by = "time"'),
                         ('[[ladder]]\nname = "a"\nset = {}\n', "[[ladder]]"), ('[split]\nrefit = false\n', "split.refit")):
        path.write_text(base + extra)
        with pytest.raises(ConfigError, match=f"g.toml: .*takes no {re.escape(named)}"):
            load_recipe(path, "identify")
    path.write_text(base + '[[compare]]\nname = "bad"\nset = { "grnn.select" = "all" }\n')
    with pytest.raises(ConfigError, match="'bad' sets an invalid recipe: grnn.select"):
        load_recipe(path, "identify")
    # a variant is the shared layer's: the whole recipe with its overrides, named <recipe>:<variant>,
    # without comparisons, evaluation datasets or acceptance of its own
    path.write_text(base + '[evaluate]\ndatasets = ["other"]\n[[compare]]\nname = "fixed"\nset = { "grnn.select" = "none" }\n'
                    '[acceptance]\n"min_r2_test" = ">= 0.9"\n')
    r = load_recipe(path, "identify")
    v = r.compared(r.compare[0])
    assert isinstance(v, GRNNRecipe) and v.name == "g:fixed" and v.grnn.select == "none"
    assert (v.compare, v.evaluate.datasets, v.acceptance) == ([], [], {}) and r.grnn.select == "per_dimension"
    # split.subset: that many cases, dealt over the three sets
    ds = make_hetv_bench(seed=3, points=60, name="bench")
    sets = _split(GRNNRecipe.model_validate({"kind": "grnn", "split": {"subset": 20}}), ds)
    dealt = sorted(sum(sets.values(), []))
    assert len(dealt) == len(set(dealt)) == 20 and [len(sets[s]) for s in ("train", "validation", "test")] == [12, 4, 4]
    whole = _split(GRNNRecipe.model_validate({"kind": "grnn"}), ds)
    assert sorted(sum(whole.values(), [])) == list(range(60))


def test_plant_options_are_checked():
    with pytest.raises(ConfigError, match="does not take the options"):
        plant_model("bev", options={"heat_map": "bench"})
    with pytest.raises(ConfigError, match="heat_map"):
        plant_model("hetv", options={"heat_map": {"dataset": "x"}})
    with pytest.raises(NotFoundError, match="heat_map.run = 'no-such-run'"):
        plant_model("hetv", options={"heat_map": {"run": "no-such-run"}})


def test_excitation_dataset_closes_its_heat_balance():
    made = make_dataset("hetv", name="hetv-mini", cases=2, duration=120, ambients="25,45")
    ds = made.dataset
    assert ds.n_cases == 2 and len(ds.table) == 2 * 120 and ds.dt == 1.0
    assert [c["T_amb"] for c in ds.cases] == [25.0, 45.0]
    assert all(c.passed for c in made.checks) and made.metrics["heat_balance_max_residual_pct"] < 1e-3
    assert set(ds.names_by_role("state")) == set(hetv.TEMPERATURES)
    assert ds.names_by_role("input") == hetv.ACTUATORS
    assert ds.provenance["command_line"].startswith("tmscal datasets make hetv --cases 2 --seed 0")
    u = ds.table[hetv.ACTUATORS].to_numpy()
    assert u[:, 0].min() >= 0.4 * hetv.N_FAN_MAX and u[:, 1].min() >= 0.35 * hetv.N_PUMP_MAX


def test_reports_render_in_a_browser(grnn_run, tmp_path):
    from browser import assert_renders_cleanly

    from tmscal.cli.main import run

    _, _, grnn_dir, _ = grnn_run
    page = assert_renders_cleanly(grnn_dir / "index.html")
    assert page.n_svg >= 2 and "Fig. S3(b)" in page.text  # the scatter and the LOO scan
    for plant, extra in (("hetv-bench", ["--points", "200"]), ("hetv", ["--cases", "1", "--duration", "120"])):
        code = run(["datasets", "make", plant, *extra, "--dataset", f"{plant}-mini", "--store", str(tmp_path / "store"),
                    "--out", str(tmp_path / "reports"), "--quiet"])
        assert code == 0
        page = assert_renders_cleanly(tmp_path / "reports" / f"datasets-make-{plant}-mini" / "latest" / "index.html")
        assert page.n_svg >= 2
    assert "Fig. S7" in page.text and "Table S6" in page.text
