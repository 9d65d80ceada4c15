"""`tmscal assess-ocp` end to end on a small exact model: metrics and statuses, the replay against
the oracle, the budget's skipped runs, failures counted, a missing run."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.data.dataset import Channel, Dataset
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.terms import library, polynomial
from tmscal.models.simulate import simulate
from tmscal.plants.thermal_mass import NOMINAL, thermal_mass_model

RECIPE = """
kind = "ocp"
[model]
run = "tm-sindy"
[plant]
name = "thermal_mass"
[cost]
track = { T = 1.0 }
reference = { T = 30.0 }
moves = { V = 1.0 }
[bounds]
limits = { T = [-20.0, 90.0] }
[sweep]
horizons = [20, 40]
interval_factors = [0.5, 1.0]
plots = [[40, 40]]
[replay]
horizon = 40
intervals = 40
[solver]
compile = false
"""


def exact_model() -> SindyModel:
    """The thermal-mass plant's own equation in SINDy terms: C dT/dt = Q − V k (T − T_cool) − UA (T − T_amb)."""
    lib = library(["T", "V", "Q", "T_cool", "T_amb"], polynomial(["T", "V", "Q", "T_cool", "T_amb"], 2))
    C, k, UA = NOMINAL["C"], NOMINAL["k_max"], NOMINAL["UA"]
    coef = np.zeros((len(lib), 1))
    for term, c in {"Q": 1 / C, "T*V": -k / C, "V*T_cool": k / C, "T": -UA / C, "T_amb": UA / C}.items():
        coef[lib.names.index(term), 0] = c
    return SindyModel(terms=lib, coef=coef, states=["T"], inputs=["V"], disturbances=["Q", "T_cool", "T_amb"])


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    root = tmp_path_factory.mktemp("assess")
    plant = thermal_mass_model()
    rng = np.random.default_rng(0)
    frames, cases = [], []
    t = np.arange(61, dtype=float)
    for i in range(6):
        hot = i % 2 == 0
        V = np.repeat(rng.uniform(0.2, 0.8, 7), 10)[:61]
        D = np.column_stack([np.full(61, 8.0 if hot else 2.0), np.full(61, 20.0), np.full(61, 35.0 if hot else -15.0)])
        sim = simulate(plant, t, [50.0 if hot else 10.0], V[:, None], D)
        frames.append(pd.DataFrame({"case": i, "t": t, "T": sim.x[:, 0], "V": V, "Q": D[:, 0], "T_cool": D[:, 1],
                                    "T_amb": D[:, 2]}))
        cases.append({"label": f"c{i}", "climate": "hot" if hot else "cold", "configuration": "only"})
    ds = Dataset("tm", pd.concat(frames, ignore_index=True),
                 [Channel("T", "degC", "state"), Channel("V", "1", "input"), Channel("Q", "kW", "disturbance"),
                  Channel("T_cool", "degC", "disturbance"), Channel("T_amb", "degC", "disturbance")], dt=1.0, cases=cases)
    store.save(ds, store=root / "store")
    run_dir = root / "reports" / "tm-sindy" / "20260101T000000Z"
    (run_dir / "artifacts").mkdir(parents=True)
    exact_model().save(run_dir / "artifacts" / "model.json")
    (run_dir / "summary.json").write_text(json.dumps({
        "status": "ok", "command": "identify", "recipe": {"name": "tm-sindy"}, "metrics": {"model_selected": "global"},
        "dataset": {"name": "tm", "sha256": ds.content_sha256()},
        "recipe_resolved": {"seed": 0, "split": {"by": "case", "fractions": [0.6, 0.2, 0.2], "stratify": ["climate"]}}}))
    (run_dir.parent / "latest").symlink_to(run_dir.name)
    recipe = root / "tm-ocp.toml"
    recipe.write_text(RECIPE)
    return root, recipe


def assess(tree, *sets):
    root, recipe = tree
    code = run(["assess-ocp", str(recipe), "--out", str(root / "reports"), "--store", str(root / "store"), "--quiet",
                *[a for s in sets for a in ("--set", s)]])
    summary = json.loads((root / "reports" / "tm-ocp" / "latest" / "summary.json").read_text())
    return code, summary


def test_sweep_solves_and_the_exact_model_replays_as_the_oracle(tree):
    code, s = assess(tree)
    m = s["metrics"]
    assert code == 0 and s["status"] == "ok", s["message"]
    assert set(m["runs"]) == {"20_10_hot", "20_20_hot", "40_20_hot", "40_40_hot", "20_10_cold", "20_20_cold",
                              "40_20_cold", "40_40_cold"}
    for key, r in m["runs"].items():
        assert r["status"] == "Solve_Succeeded" and r["iterations"] > 0 and r["solve_s"] > 0, key
        assert set(r) >= {"status", "iterations", "solve_s", "objective", "input_std_frac", "input_move_frac", "T_bat_end",
                          "T_bat_end_constant_inputs"}
        assert r["input_move_frac"] >= r["input_std_frac"] and r["input_move_frac"] > 0, key  # max |u - u_held| >= std
    assert m["solved_fraction"] == 1.0 and m["acceptable_fraction"] == 0.0 and m["skipped"] == 0
    # continuation: each horizon's finer mesh starts from its coarser optimum, primal and dual
    assert m["runs"]["40_20_hot"]["guess"] == "simulation" and m["runs"]["40_40_hot"]["guess"] == "40_20_hot (primal-dual)"
    assert m["solver"] == {"hessian": "exact", "continuation": True} and m["runs"]["40_40_cold"]["hessian"] == "exact"
    # hot: 50 °C with 8 kW cooled towards 30 °C: the OCP ends nearer than the case's first input held
    hot = m["runs"]["40_40_hot"]
    assert abs(hot["T_bat_end"] - 30) < abs(hot["T_bat_end_constant_inputs"] - 30)
    # the model is the plant's own equation: its optimum replayed on the plant is the oracle's
    for box in ("trusted", "plant"):
        for case in ("hot", "cold"):
            assert m["replay"][box][case]["ratio"] == pytest.approx(1.0, abs=1e-5), (box, case)
    assert m["bounds"]["trusted"]["V"][1] <= 0.8 + 0.05 * 0.6 + 1e-9  # the training range of V, widened by 5 %
    assert m["bounds"]["plant"]["V"] == [0.0, 1.0]


def test_report_renders_cleanly(tree):
    from browser import assert_renders_cleanly

    root, _ = tree
    page = assert_renders_cleanly(root / "reports" / "tm-ocp" / "latest" / "index.html")
    assert page.n_svg >= 4 and "Replay on the plant" in page.text and "Solve_Succeeded" in page.text


def test_the_replay_replays_the_mesh_it_is_given(tree):
    code, s = assess(tree, "replay.intervals=20")
    m = s["metrics"]
    assert code == 0 and s["status"] == "ok", s["message"]
    for box in ("trusted", "plant"):
        for case in ("hot", "cold"):
            row = m["replay"][box][case]
            assert (row["horizon_s"], row["intervals"], row["dt_s"]) == (40.0, 20, 2.0), (box, case)
            assert row["ratio"] == pytest.approx(1.0, abs=1e-5), (box, case)
    # the sweep's T = 40 s, N = 20 run is the trusted box's model optimum, not solved again
    assert m["replay"]["trusted"]["hot"]["model_key"] == "40_20_hot"
    assert m["replay"]["plant"]["hot"]["model_key"] == "model:plant:hot"


def test_a_chain_starts_from_the_best_of_its_coarse_presolves(tree):
    code, s = assess(tree, "solver.presolve_dt_s=4", "replay.full_box=false")
    m = s["metrics"]
    assert code == 0 and s["status"] == "ok", s["message"]
    pre = m["presolves"]
    # T = 40 s: N = 10 at 4 s (under the chain's first N = 20), from each start; T = 20 s: 5 intervals, none;
    # the oracle's chains: none
    assert set(pre) == {f"presolve:{head}:10:{start}" for head in ("40_20_hot", "40_20_cold") for start in ("case", "midpoint")}
    assert all(v["status"] == "Solve_Succeeded" and v["intervals"] == 10 and v["iterations"] > 0 for v in pre.values())
    for c in ("hot", "cold"):
        best = min(("case", "midpoint"), key=lambda st: pre[f"presolve:40_20_{c}:10:{st}"]["objective"])
        assert m["runs"][f"40_20_{c}"]["guess"] == f"presolve:40_20_{c}:10:{best} (primal-dual)"
        assert m["runs"][f"40_40_{c}"]["guess"] == f"40_20_{c} (primal-dual)" and m["runs"][f"20_10_{c}"]["guess"] == "simulation"
        # the chain's time from nothing: both presolves, N = 20, then N = 40
        runs = m["runs"]
        pre_s = sum(pre[f"presolve:40_20_{c}:10:{st}"]["solve_s"] for st in ("case", "midpoint"))
        assert runs[f"40_20_{c}"]["chain_s"] == pytest.approx(pre_s + runs[f"40_20_{c}"]["solve_s"])
        assert runs[f"40_40_{c}"]["chain_s"] == pytest.approx(runs[f"40_20_{c}"]["chain_s"] + runs[f"40_40_{c}"]["solve_s"])
        assert runs[f"20_10_{c}"]["chain_s"] == pytest.approx(runs[f"20_10_{c}"]["solve_s"])
    assert m["solved_fraction"] == 1.0 and m["replay"]["trusted"]["hot"]["ratio"] == pytest.approx(1.0, abs=1e-5)


def test_a_start_after_a_failed_presolve_is_not_tried_and_its_chain_starts_from_a_simulation(tree):
    code, s = assess(tree, "solver.presolve_dt_s=4", "solver.presolve_max_iter=1", "replay.full_box=false")
    m = s["metrics"]
    pre = m["presolves"]
    for c in ("hot", "cold"):
        assert pre[f"presolve:40_20_{c}:10:case"]["status"] == "Maximum_Iterations_Exceeded"
        assert pre[f"presolve:40_20_{c}:10:midpoint"]["status"] == "not_tried"
        assert pre[f"presolve:40_20_{c}:10:midpoint"]["iterations"] == 0
        assert m["runs"][f"40_20_{c}"]["guess"] == "simulation"
    # a failed presolve costs time only: every run solves, the run is ok, the presolves are warned
    assert code == 0 and s["status"] == "ok" and m["solved_fraction"] == 1.0, s["message"]
    w = [x for x in s["warnings"] if x["code"] == "ocp_presolve_failed"]
    assert len(w) == 1 and not w[0]["degrades"]
    assert "2 of 4 coarse presolves did not solve" in w[0]["message"]
    assert "2 not tried after an earlier start of their chain failed" in w[0]["message"]


@pytest.mark.parametrize("value", ["0", "-900", "900.5", "900.0", "true", '"900"'])
def test_a_replay_mesh_that_is_no_whole_number_of_intervals_exits_2(tree, capsys, value):
    root, recipe = tree
    latest = (root / "reports" / "tm-ocp" / "latest").resolve()
    code = run(["assess-ocp", str(recipe), "--out", str(root / "reports"), "--store", str(root / "store"), "--quiet",
                "--set", f"replay.intervals={value}"])
    err = capsys.readouterr().err
    assert code == 2 and "replay.intervals" in err and "an integer >= 1" in err, err
    assert (root / "reports" / "tm-ocp" / "latest").resolve() == latest  # no run was made


def test_runs_beyond_the_budget_are_skipped_counted_and_warned(tree):
    code, s = assess(tree, "sweep.budget_s=1e-9")
    m = s["metrics"]
    assert code == 4 and s["status"] == "degraded"
    assert m["skipped"] == m["n_runs"] == 8 and m["solved_fraction"] == 0.0
    assert all(r["status"] == "skipped" and r["iterations"] is None for r in m["runs"].values())
    codes = {w["code"] for w in s["warnings"]}
    assert {"ocp_skipped", "replay_solve_failed"} <= codes


def test_failures_are_raw_statuses_counted_apart(tree):
    code, s = assess(tree, "solver.ipopt={max_iter = 1}", "replay.enabled=false")
    m = s["metrics"]
    assert code == 4 and s["status"] == "degraded"
    assert m["status_counts"] == {"Maximum_Iterations_Exceeded": 8} and m["solved_fraction"] == 0.0
    assert any(w["code"] == "ocp_failed" and "8 of 8" in w["message"] for w in s["warnings"])


def test_a_missing_model_run_names_the_command_that_makes_it(tree, capsys):
    root, recipe = tree
    code = run(["assess-ocp", str(recipe), "--out", str(root / "elsewhere"), "--store", str(root / "store"), "--quiet"])
    assert code == 2
    assert "make it with `tmscal identify tm-sindy.toml --out" in capsys.readouterr().err


def test_chains_put_the_long_horizons_first_and_refine_within_a_horizon():
    from tmscal.ocp_assessment import SolveJob, _chains

    def job(key, role, case, box, T, N):
        return SolveJob(key, role, case, box, None, T, N, *[None] * 10)

    jobs = [job(f"{T:g}_{N}_{c}", "sweep", c, "trusted", T, N) for T in (30.0, 1800.0) for N in (int(T / 2), int(T))
            for c in ("hot", "cold")]
    jobs += [job(f"{r}:{b}:hot", r, "hot", b, 1800.0, 1800) for r in ("model", "oracle") for b in ("plant", "trusted")
             if (r, b) != ("model", "trusted")]
    chains = _chains(jobs, continuation=True)
    keys = [[j.key for j in c] for c in chains]
    # the costliest first, then from the cheapest up: neither the long nor the short runs are starved
    assert keys == [["1800_900_hot", "1800_1800_hot"], ["30_15_hot", "30_30_hot"], ["30_15_cold", "30_30_cold"],
                    ["1800_900_cold", "1800_1800_cold"], ["oracle:trusted:hot", "oracle:plant:hot"], ["model:plant:hot"]]
    by = {j.key: j for j in jobs}
    assert by["1800_1800_hot"].source == "1800_900_hot" and by["1800_900_hot"].source is None
    assert by["oracle:plant:hot"].source == "oracle:trusted:hot" and by["model:plant:hot"].source is None
    for j in jobs:
        j.source = None
    flat = _chains(jobs, continuation=False)
    assert all(len(c) == 1 and c[0].source is None for c in flat) and flat[0][0].key == "1800_1800_hot"
    assert sorted(j.key for c in flat for j in c) == sorted(by)  # nothing dropped


def test_the_plant_is_integrated_with_its_own_substeps_where_one_rk4_step_leaves_its_domain():
    from tmscal.control.ocp import Bounds, choose_ocp_substeps, operating_points
    from tmscal.plants.registry import plant_model

    plant = plant_model("bev", None)
    x0 = np.r_[np.full(8, 35.0), 0.08, 0.26, 0.52, 2286.0, 3482.0]  # the hot case's start
    d = np.array([[35.0, 60.0, 40.0, 10.0]] * 2)
    u = np.array([[0.08, 0.26, 0.52, 0.0, 3482.0]] * 2)  # the ED pump commanded off: the full box's lower bound
    # one RK4 step of 2 s is inside the stability region (the lag's λ = -1/1.5 s), but its last stage
    # evaluates the pump at 2286 - 2·2286/1.5·(1 - ...) < 0 rpm, where the plant's flows are NaN
    assert simulate(plant, np.array([0.0, 2.0]), x0, u, d, method="rk4", substeps=1).status != "ok"
    choice = choose_ocp_substeps(plant, 2.0, operating_points(plant, x0, d[0], Bounds.of_model(plant)))
    m = choice.substeps
    assert m == 4 and "own 2 RK4 steps per second" in choice.reason  # the plant's own 2 per 1 s sample
    sim = simulate(plant, np.array([0.0, 2.0]), x0, u, d, method="rk4", substeps=m)
    assert sim.status == "ok" and np.all(np.isfinite(sim.x))


def test_an_optimum_held_at_a_bound_has_a_small_std_and_a_large_move_from_the_held_inputs():
    from tmscal.ocp_assessment import input_move_frac, input_std_frac

    # two inputs of ranges 1 and 6000 over 300 intervals: the first steps from 0.28 to its bound 0 after one
    # interval, the second from its held 1345 to 6000 at once and stays (the --perturb 0.1 model's hot optima)
    u = np.zeros((300, 2))
    u[0, 0] = 0.28
    u[:, 1] = 6000.0
    scale, held = np.array([1.0, 6000.0]), np.array([0.28, 1345.0])
    assert input_std_frac(u, scale) == pytest.approx(0.28 * np.sqrt(299) / 300)  # 1.6 %: the std misses it
    assert input_move_frac(u, held, scale) == pytest.approx((6000.0 - 1345.0) / 6000.0)
    assert input_move_frac(np.repeat(held[None, :], 300, 0), held, scale) == 0.0
