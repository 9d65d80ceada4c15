"""kind = "closed_loop": several controllers × conditions through `tmscal validate`, metrics, warnings."""

import json

import numpy as np
import pytest

from tmscal.cli.main import run as main
from tmscal.errors import ConfigError
from tmscal.recipes import load_recipe

RECIPE = """
kind = "closed_loop"
seed = 3
compare = ["thermostat"]

[plant]
name = "thermal_mass"
x0 = { T = 30.0 }
u0 = { V = 0.0 }

[cycle]
kind = "schedule"
duration_s = 300
dt = 1.0
disturbances = { Q = [[0, 10.0], [150, 16.0]], T_cool = 30.0, T_amb = 25.0 }

[references]
T = [[0, 60.0], [200, 55.0]]

[conditions.nominal]

[conditions.heavy]
cycle = { disturbances = { Q = 18.0, T_cool = 30.0, T_amb = 25.0 } }
x0 = { T = 50.0 }

[model]
plant = "thermal_mass"

[cost]
track = { T = 1.0 }

[noise]
T = 0.05

[controllers.pi]
type = "pi"
output = "T"
input = "V"
kp = 0.15
ti = 60.0
direction = "cooling"

[controllers.thermostat]
type = "thermostat"
switches = [{ input = "V", signal = "T", on = 61.0, off = 59.0, why = "a two-point valve around 60 degC" }]

[controllers.mpc]
type = "mpc"
prediction_steps = 30
control_steps = 5
move_weight = 0.1
relinearise_s = 5    # the valve has no effect where T = T_cool: a held linearisation there would never act

[controllers.nmpc]
type = "nmpc"
horizon_s = 20
intervals = 10
move_weight = 0.1
jit = false

[metrics.rmse_T]
kind = "rmse"
output = "T"

[metrics.rmse_after_warmup]
kind = "rmse"
output = "T"
from_s = 150

[metrics.s_above_62]
kind = "time_above"
output = "T"
limit = 62.0
from_s = 60

[metrics.valve_travel]
kind = "sum_abs_du"
input = "V"

[acceptance]
"controllers.nmpc.nominal.n_failed" = "== 0"
"""


@pytest.fixture(scope="module")
def run_(tmp_path_factory):
    root = tmp_path_factory.mktemp("cl")
    path = root / "cl-demo.toml"
    path.write_text(RECIPE)
    code = main(["validate", str(path), "--out", str(root / "runs"), "--quiet", "--jobs", "2"])
    return code, json.loads((root / "runs" / "cl-demo" / "latest" / "summary.json").read_text()), root


def test_every_controller_runs_every_condition_with_its_metrics(run_):
    code, s, _ = run_
    assert code == 0 and s["status"] == "ok", s["message"]
    ctrls = s["metrics"]["controllers"]
    assert set(ctrls) == {"pi", "thermostat", "mpc", "nmpc"}
    for name, by_cond in ctrls.items():
        assert set(by_cond) == {"nominal", "heavy"}
        for m in by_cond.values():
            assert m["loop_status"] == "ok" and m["n_steps"] == 301 and m["n_failed"] == 0
            assert sum(m["status_counts"].values()) == 301
            assert m["solve_ms_p99"] >= m["solve_ms_median"] > 0
            assert m["cost"] == pytest.approx(m["cost_tracking"] + m["cost_energy"])
            assert {"rmse_T", "s_above_62", "valve_travel"} <= set(m)
    assert ctrls["nmpc"]["nominal"]["status_counts"] == {"Solve_Succeeded": 301}
    assert ctrls["mpc"]["heavy"]["status_counts"] == {"solved": 301}
    # once warm (the valve only cools: nobody heats faster), model-based control tracks far better than the two-point valve
    two_point = ctrls["thermostat"]["nominal"]["rmse_after_warmup"]
    assert ctrls["pi"]["nominal"]["rmse_after_warmup"] < two_point
    for c in ("mpc", "nmpc"):
        assert ctrls[c]["nominal"]["rmse_after_warmup"] < 0.5 * two_point, c
    comp = s["metrics"]["comparison"]["nominal"]["nmpc"]
    assert comp["cost_ratio_thermostat"] == pytest.approx(ctrls["nmpc"]["nominal"]["cost"] / ctrls["thermostat"]["nominal"]["cost"])
    assert comp["rmse_T_minus_thermostat"] < 0


def test_loops_are_saved_and_reproducible_whatever_the_jobs(run_, tmp_path):
    _, s, root = run_
    arrays = np.load(root / "runs" / "cl-demo" / "latest" / "artifacts" / "loops.npz")
    assert arrays["nmpc__heavy__y__T"].shape == (301,)
    path = root / "cl-demo.toml"
    assert main(["validate", str(path), "--out", str(tmp_path), "--quiet", "--set", "controllers={pi = " +
                 '{type = "pi", output = "T", input = "V", kp = 0.15, ti = 60.0, direction = "cooling"}}',
                 "--set", "compare=[]", "--set", "acceptance={}"]) == 0
    again = json.loads((tmp_path / "cl-demo" / "latest" / "summary.json").read_text())["metrics"]["controllers"]["pi"]
    for cond in ("nominal", "heavy"):
        assert again[cond]["rmse_T"] == s["metrics"]["controllers"]["pi"][cond]["rmse_T"]  # serial = 2 jobs, to the bit


def test_bad_controller_tables_are_config_errors(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(RECIPE.replace('type = "thermostat"', 'type = "bang_bang"'))
    with pytest.raises(ConfigError, match="controllers.thermostat: type 'bang_bang' is not one of pi, thermostat, mpc, nmpc"):
        load_recipe(p, "validate")
    p.write_text(RECIPE.replace("prediction_steps = 30", "prediction_steps = 30\nhorizon = 4"))
    with pytest.raises(ConfigError, match=r"\[controllers\.mpc\]: unknown key 'horizon' \(allowed there: type, "):
        load_recipe(p, "validate")


def test_an_unknown_drive_cycle_is_refused_when_the_recipe_loads_not_inside_a_loop(tmp_path):
    p = tmp_path / "bad.toml"
    drive = RECIPE.replace('kind = "schedule"\nduration_s = 300\ndt = 1.0\n', 'kind = "drive"\nname = "nedc"\nambient = 25.0\n')
    p.write_text(drive.replace("disturbances = { Q = [[0, 10.0], [150, 16.0]], T_cool = 30.0, T_amb = 25.0 }\n", ""))
    with pytest.raises(ConfigError, match="unknown drive cycle 'nedc'; shipped cycles: wltc_class3b, hetv_tracked"):
        load_recipe(p, "validate")
    p.write_text(RECIPE.replace("cycle = { disturbances", 'cycle = { kind = "drive", name = "ftp75", ambient = 25.0, disturbances'))
    with pytest.raises(ConfigError, match=r"\[conditions\.heavy\.cycle\]: .*unknown drive cycle 'ftp75'"):
        load_recipe(p, "validate")


def test_a_cost_on_an_output_the_model_lacks_is_an_error_naming_it(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text(RECIPE.replace("track = { T = 1.0 }", "track = { T = 1.0 }\nenergy = { P_pump = 1.0 }"))
    assert main(["validate", str(p), "--out", str(tmp_path), "--quiet"]) == 2


@pytest.mark.parametrize("stem", ["bev-nmpc", "bev-nmpc-quick"])
def test_the_shipped_bev_nmpc_recipes_price_the_chiller_as_the_plant_does(stem):
    """The priced chiller power of ``[model.derived]`` is the plant's law on the coolant-side heat,
    and never negative: the chiller cannot make electricity (a smooth max, within 1e-3 kW of 0). (Unclamped, the NMPC's tail once
    extrapolated a coolant warmer after the chiller than before it and priced it at −105 kW.)"""
    import casadi as ca
    import tomllib
    from pathlib import Path

    from tmscal.models.derived import formula
    from tmscal.plants.bev import chiller_cop

    table = tomllib.loads((Path(__file__).parents[1] / "recipes" / f"{stem}.toml").read_text())["model"]["derived"]
    names = {n: ca.SX.sym(n) for n in ("m_8", "T_2", "T_3", "T_amb")}
    q = formula(table["Q_chil"]["expr"], names, stem)
    pel = formula(table["Pel_chil"]["expr"], {**names, "Q_chil": q}, stem)
    f = ca.Function("pel", list(names.values()), [pel])
    for T_amb in (35.0, -15.0):
        cop = chiller_cop(-12.0 + 0.5 * T_amb, T_amb)
        # a smooth max(Q, 0) (0.5·(Q + sqrt(Q² + 0.1²)): IPOPT needs a twice-differentiable price;
        # fmax's kink made the quick loop 5x slower), within 1e-4 of the law at 5.9 kW of cooling
        assert float(f(10.0, 30.0, 20.0, T_amb)) == pytest.approx(0.0588 * 10.0 * 10.0 / cop, rel=1e-4)
        assert 0.0 < float(f(10.0, 20.0, 30.0, T_amb)) < 1e-3
