"""What the HETV MPC recipe builds on: fixed-window metrics, the closed loop's energy bookkeeping,
PI loops with a max selector and SIMC tuning, measured outputs fed forward as disturbances,
offset-free MPC, and a prediction model identified from step tests inside a closed-loop recipe."""

import numpy as np
import pytest

from tmscal.closedloop import Cycle, run_closed_loop
from tmscal.control.base import LoopSignals
from tmscal.control.estimate import StateEstimator
from tmscal.control.mpc import MPC
from tmscal.control.objective import Objective
from tmscal.control.pi_loops import Loop, PILoops, fopdt, simc
from tmscal.errors import ConfigError
from tmscal.loop_metrics import MetricSpec, evaluate
from tmscal.loop_recipe import ClosedLoopRecipe, LoopJob, run_job
from tmscal.models.linear import linear_model
from tmscal.models.protocol import Signal
from tmscal.models.simulate import simulate
from tmscal.plants.registry import plant_model


# --- metrics ---------------------------------------------------------------------------------------
def test_fluctuation_is_max_minus_min_over_the_fixed_window_ends_included():
    t = np.arange(2801.0)
    y = 90 + 2 * np.sin(t / 50)
    y[1899], y[2201] = 150.0, 10.0  # just outside the window: not counted
    y[1900], y[2200] = 95.0, 86.0  # on its ends: counted
    spec = MetricSpec(kind="range", output="T", from_s=1900, to_s=2200)
    assert evaluate(spec, t, {"T": y}, {}, {}, {}) == pytest.approx(95.0 - 86.0)
    # not a sliding window: the 300 s window one sample earlier sees the spike at 1899 s
    earlier = evaluate(MetricSpec(kind="range", output="T", from_s=1899, to_s=2199), t, {"T": y}, {}, {}, {})
    assert earlier == pytest.approx(150.0 - y[1899:2200].min())
    assert evaluate(MetricSpec(kind="range", output="T", from_s=3000, to_s=3300), t, {"T": y}, {}, {}, {}) is None


def test_sum_abs_du_over_several_inputs_in_shares_of_their_ranges_and_a_scale():
    t = np.arange(4.0)
    u = {"fan": np.array([0.0, 2500.0, 5000.0, 0.0]), "pump": np.array([1000.0, 1000.0, 3000.0, 3000.0])}
    bounds = {"fan": (0.0, 5000.0), "pump": (0.0, 4000.0)}
    spec = MetricSpec(kind="sum_abs_du", inputs=["fan", "pump"], normalised=True)
    assert evaluate(spec, t, {}, u, {}, bounds) == pytest.approx(2.0 + 0.5)
    spec = MetricSpec(kind="time_saturated", inputs=["fan"], scale=0.5)
    assert evaluate(spec, t, {}, u, {}, bounds) == pytest.approx(0.5 * 2.0)  # at a bound at t = 0, 2, 3; the last holds 0 s
    with pytest.raises(ValueError, match="needs input = NAME or inputs"):
        MetricSpec(kind="sum_abs_du", input="fan", inputs=["pump"])


def test_comparison_gives_differences_and_ratios_against_the_compared_controller():
    from types import SimpleNamespace

    from tmscal.validation import comparison

    recipe = SimpleNamespace(conditions={"hot": None}, controllers={"mpc": None, "base": None}, compare=["base"],
                             metrics={"E": None, "s": None})
    by = {"mpc": {"hot": {"cost": 2.0, "E": 9.0, "s": 0.0}}, "base": {"hot": {"cost": 4.0, "E": 10.0, "s": 0.0}}}
    out = comparison(recipe, by)
    assert out["hot"]["mpc"] == {"cost_ratio_base": 0.5, "E_minus_base": -1.0, "E_ratio_base": 0.9,
                                 "s_minus_base": 0.0, "s_ratio_base": None}  # no ratio to a zero
    assert out["hot"]["base"] == {}


HETV_D = {"T_amb": 45.0, "p_amb": 101.325, "v": 30.0, "T_eng": 900.0, "n_eng": 3800.0, "Q_mL": 5.0, "Q_mR": 5.0,
          "Q_gen": 10.0, "Q_ctl": 10.0}


def hetv_recipe(fixed, duration=120.0):
    return {
        "kind": "closed_loop", "name": "energy-test",
        "plant": {"name": "hetv", "u0": {k: min(v, 5000.0) for k, v in fixed.items()}},
        "cycle": {"kind": "schedule", "duration_s": duration, "dt": 1.0, "disturbances": HETV_D},
        "conditions": {"hot": {"ambient": 45.0}},
        "controllers": {"fixed": {"type": "thermostat", "fixed": fixed}},
        "metrics": {"fan_pump_energy_kWh": {"kind": "energy", "outputs": ["P_fan", "P_pump_ht", "P_pump_lt"],
                                            "scale": 1 / 3600}},
    }


def test_closed_loop_energy_is_the_applied_inputs_power_held_per_sample():
    """The energy metric integrates the plant's own fan and pump powers of what the loop applied
    (saturated to the plant's box), each sample held over its interval; the last sample holds none."""
    fixed = {"fan": 4000.0, "pump_ht": 3000.0, "pump_lt": 2500.0}
    data = ClosedLoopRecipe.model_validate(hetv_recipe(fixed)).model_dump(mode="json")
    o = run_job(LoopJob(data, "energy-test", "fixed", "hot"))
    P = o.y_true["P_fan"] + o.y_true["P_pump_ht"] + o.y_true["P_pump_lt"]
    assert o.metrics["fan_pump_energy_kWh"] == pytest.approx(np.sum(P[:-1]) * 1.0 / 3600, rel=1e-12)
    # independently: the plant simulated open loop from the same start with the same inputs
    plant = plant_model("hetv")
    x0 = np.r_[np.full(12, 45.0), [4000.0, 3000.0, 2500.0]]
    d = np.tile([HETV_D[n] for n in plant.disturbance_names], (121, 1))
    sim = simulate(plant, np.arange(121.0), x0, np.tile([4000.0, 3000.0, 2500.0], (121, 1)), d, method="rk4",
                   substeps=2)
    y = dict(zip(plant.output_names, sim.y.T))
    expect = np.sum((y["P_fan"] + y["P_pump_ht"] + y["P_pump_lt"])[:-1]) / 3600
    assert o.metrics["fan_pump_energy_kWh"] == pytest.approx(expect, rel=1e-4)
    # a command beyond the fan's 5000 r/min is saturated before it is applied: the energy is that of 5000
    over = ClosedLoopRecipe.model_validate(hetv_recipe({**fixed, "fan": 6500.0})).model_dump(mode="json")
    top = ClosedLoopRecipe.model_validate(hetv_recipe({**fixed, "fan": 5000.0})).model_dump(mode="json")
    o_over, o_top = (run_job(LoopJob(r, "energy-test", "fixed", "hot")) for r in (over, top))
    assert o_over.metrics["loop_status"] == o_top.metrics["loop_status"] == "ok"
    np.testing.assert_array_equal(o_over.u["fan"], 5000.0)
    e_over, e_top = o_over.metrics["fan_pump_energy_kWh"], o_top.metrics["fan_pump_energy_kWh"]
    assert e_over == pytest.approx(e_top, rel=1e-12) and e_top > o.metrics["fan_pump_energy_kWh"]


# --- PI loops --------------------------------------------------------------------------------------
def lag_model(K=-0.01, tau=80.0):
    """dT/dt = (−(T − 60) + K (u − 2000) + 0.3 Q) / τ: one temperature, a fan-like input."""
    return linear_model("lag", [Signal("T", "degC", -50, 300)], [Signal("u", "rpm", 0, 5000)], [Signal("Q", "kW", 0, 500)],
                        [[-1 / tau]], [[K / tau]], [[0.3 / tau]], [0.0], [60.0], [2000.0], [0.0])


def test_fopdt_of_a_first_order_lag_and_the_simc_rule():
    m = lag_model()
    K, tau, theta = fopdt(m, np.array([1.0]), "u", [60.0], [2000.0], [0.0])
    assert K == pytest.approx(-0.01, rel=1e-9)
    assert tau == pytest.approx(80.0, abs=1.5) and theta == pytest.approx(0.0, abs=1.5)  # 1 s sampling of t28, t63
    kp, ti = simc(-0.01, 80.0, 0.0, 40.0)
    assert kp == pytest.approx(80.0 / (-0.01 * 40.0)) and ti == pytest.approx(80.0)


def test_max_selector_lets_the_loop_wanting_more_win_and_the_loser_does_not_wind_up():
    m = lag_model()
    loops = [Loop("u", "T", 70.0, kp=-400.0, ti=80.0), Loop("u", "T", 90.0, kp=-400.0, ti=80.0)]
    ctrl = PILoops(loops)
    n = 1500
    cyc = Cycle("c", np.arange(n) * 1.0, np.full((n, 1), 40.0), np.zeros((n, 0)), [])
    res = run_closed_loop(m, ctrl, cyc, [60.0], [2000.0])
    # the 70 degC loop asks for more cooling: it holds the temperature; the 90 degC loop has lost all along
    assert res.x[-1, 0] == pytest.approx(70.0, abs=0.05)
    assert ctrl.u_loop_[1] <= res.u[-1, 0] + 1.0  # the loser's output tracks the applied input (no wind-up)
    # a load the full fan cannot hold: saturated for 600 s; when it drops, the fan leaves its bound as soon
    # as the error allows (back-calculation: the integrators followed the applied 5000 r/min), much sooner
    # than with the tracking switched off (tt = 1e9 s: wind-up)
    Q = np.r_[np.full(600, 200.0), np.full(900, 40.0)][:, None]
    cyc2 = Cycle("c", np.arange(1500) * 1.0, Q, np.zeros((1500, 0)), [])
    res2 = run_closed_loop(m, PILoops(loops), cyc2, [60.0], [2000.0])
    assert np.all(res2.u[300:600, 0] == 5000.0) and res2.x[599, 0] > 75.0
    wound = [Loop("u", "T", 70.0, kp=-400.0, ti=80.0, tt=1e9), Loop("u", "T", 90.0, kp=-400.0, ti=80.0, tt=1e9)]
    res3 = run_closed_loop(m, PILoops(wound), cyc2, [60.0], [2000.0])
    left, left_wound = (np.flatnonzero(r.u[600:, 0] < 4900.0)[0] for r in (res2, res3))
    assert left < 60 and left_wound > 3 * left
    assert res2.x[-1, 0] == pytest.approx(70.0, abs=0.1)


def test_a_loop_setpoint_naming_a_cycle_reference_follows_it():
    """The HETV recipe's ambient-scheduled LT target: a condition's reference, followed by the PI loop."""
    m = lag_model()
    n = 1600
    r = np.r_[np.full(800, 70.0), np.full(800, 80.0)][:, None]
    cyc = Cycle("c", np.arange(n) * 1.0, np.full((n, 1), 40.0), r, ["T"])
    res = run_closed_loop(m, PILoops([Loop("u", "T", "T", kp=-400.0, ti=80.0)]), cyc, [60.0], [2000.0])
    assert res.x[799, 0] == pytest.approx(70.0, abs=0.05) and res.x[-1, 0] == pytest.approx(80.0, abs=0.05)
    with pytest.raises(ConfigError, match="setpoints \\['T_ref'\\] name no reference"):
        PILoops([Loop("u", "T", "T_ref", kp=-400.0, ti=80.0)]).reset(m, 1.0, np.array([2000.0]), LoopSignals.of_plant(m, ["T"]))


def test_pi_loops_need_every_input_driven_or_fixed():
    with pytest.raises(ConfigError, match="neither for \\['u'\\]"):
        PILoops([]).reset(lag_model(), 1.0, np.array([2000.0]), LoopSignals.of_plant(lag_model(), []))


# --- measured outputs as disturbances, offset-free MPC --------------------------------------------------
def test_a_model_disturbance_measured_as_a_plant_output_is_read_from_the_measurement_and_held():
    plant = plant_model("hetv")
    model = linear_model("m", [Signal("T_high_out", "degC")], [Signal("fan", "rpm", 0, 5000)],
                         [Signal("Q_high", "kW"), Signal("v", "km/h")], [[-0.01]], [[0.0]], [[0.0, 0.0]], [0.0],
                         [90.0], [0.0], [0.0, 0.0])
    sig = LoopSignals.of_plant(plant, [])
    est = StateEstimator(model, 1.0, sig)
    y = np.arange(plant.ny, dtype=float)
    d = np.tile(np.arange(plant.nd, dtype=float), (5, 1))
    got = est.d_of(d, y)
    assert got.shape == (5, 2)
    np.testing.assert_array_equal(got[:, 0], y[plant.output_names.index("Q_high")])
    np.testing.assert_array_equal(got[:, 1], d[:, plant.disturbance_names.index("v")])
    bad = linear_model("b", [Signal("T_high_out", "degC")], [Signal("fan", "rpm", 0, 5000)], [Signal("Q_sky", "kW")],
                       [[-0.01]], [[0.0]], [[0.0]], [0.0], [90.0], [0.0], [0.0])
    with pytest.raises(ConfigError, match="neither measured disturbances"):
        StateEstimator(bad, 1.0, sig)


@pytest.mark.parametrize("offset_free_s, tolerance", [(0.0, None), (20.0, 1e-6)])
def test_offset_free_mpc_removes_the_steady_error_of_a_biased_model(offset_free_s, tolerance):
    """The plant is the thermal-mass demo; the MPC's model has the right dynamics but a wrong heat load."""
    plant = plant_model("thermal_mass")
    # linearised at T = 50, V = 0.5, Q = 10, T_cool = 30, T_amb = 25 (dT/dt there ≈ −0.1 / 40); the model's
    # affine term claims 6 kW more load than the plant has
    C, k, UA = 40.0, 0.8, 0.02
    A = -(0.5 * k + UA) / C
    B = -k * (50.0 - 30.0) / C
    E = [[1 / C, 0.5 * k / C, UA / C]]
    c0 = (10.0 - 0.5 * k * 20.0 - UA * 25.0) / C + 6.0 / C
    model = linear_model("biased", [Signal("T", "degC", -60, 250)], [Signal("V", "1", 0, 1)],
                         [Signal("Q", "kW"), Signal("T_cool", "degC"), Signal("T_amb", "degC")],
                         [[A]], [[B]], E, [c0], [50.0], [0.5], [10.0, 30.0, 25.0])
    from tmscal.control.predictive import Mode

    mpc = MPC(Objective({"T": 1.0}), 30, 5, [Mode.of_model(model)], move_weight=0.1, offset_free_s=offset_free_s)
    n = 900
    cyc = Cycle("c", np.arange(n) * 1.0, np.tile([10.0, 30.0, 25.0], (n, 1)), np.full((n, 1), 55.0), ["T"])
    res = run_closed_loop(plant, mpc, cyc, [50.0], [0.5], model=model)
    offset = abs(res.x[-1, 0] - 55.0)
    if tolerance is None:
        assert offset > 0.15  # the biased model leaves a steady error (0.22 K)
    else:
        assert offset < tolerance
        assert mpc.info()["offset_free_s"] == offset_free_s


# --- the prediction model from step tests, in a recipe ----------------------------------------------------
def test_closed_loop_recipe_identifies_its_mpc_model_from_step_tests_on_its_plant():
    data = {
        "kind": "closed_loop", "name": "steps",
        "plant": {"name": "thermal_mass", "u0": {"V": 0.5}},
        "cycle": {"kind": "schedule", "duration_s": 1200, "dt": 1.0,
                  "disturbances": {"Q": [[0, 10.0], [300, 14.0]], "T_cool": 30.0, "T_amb": 25.0}},
        "references": {"T": 55.0},
        "conditions": {"nominal": {"x0": {"T": 50.0}}},
        "model": {"step_test": {"states": ["T"], "disturbances": ["Q", "T_cool", "T_amb"], "u0": {"V": 0.5},
                                "steps": {"V": 0.1, "Q": 1.0}, "hold_s": 300, "settle_s": 1000}},
        "cost": {"track": {"T": 1.0}},
        "controllers": {"mpc": {"type": "mpc", "prediction_steps": 30, "control_steps": 5, "move_weight": 0.1,
                                "offset_free_s": 20.0},
                        "pi": {"type": "pi_loops", "tune": "simc", "model": {"step_test": {
                            "states": ["T"], "disturbances": ["Q"], "u0": {"V": 0.5}, "steps": {"V": 0.1}, "hold_s": 300}},
                               "loops": [{"input": "V", "signal": "T", "setpoint": 55.0, "tau_c": 60.0}]}},
    }
    rec = ClosedLoopRecipe.model_validate(data).model_dump(mode="json")
    o = run_job(LoopJob(rec, "steps", "mpc", "nominal"))
    prov = o.model["provenance"][0]
    assert prov["source"] == "step_test" and prov["excited"] == ["V", "Q"]
    assert prov["fit"]["rmse"]["T"] < 0.2 * prov["fit"]["rmse_hold"]["T"]
    assert abs(o.y_true["T"][-1] - 55.0) < 0.1 and o.metrics["n_failed"] == 0
    pi = run_job(LoopJob(rec, "steps", "pi", "nominal"))
    (facts,) = pi.info["tuning"]
    assert facts["K"] < 0 and facts["kp"] < 0 and facts["ti_s"] == pytest.approx(min(facts["tau_s"], 4 * (60 + facts["theta_s"])))
    assert abs(pi.y_true["T"][-1] - 55.0) < 0.3


def test_preview_gains_of_a_measured_heat_from_step_tests_and_their_use_over_a_preview():
    """The LT circuit's heat Q_low holds the generator's heat one to one (the plant adds it): the step
    tests find that gain; the estimator then moves the measured Q_low with the previewed Q_gen."""
    from tmscal.identify.step_tests import StepTestSpec, identify_from_steps

    plant = plant_model("hetv")
    spec = StepTestSpec(states=["T_low_in", "T_low_out"], inputs=["fan", "pump_ht", "pump_lt"], disturbances=["Q_low"],
                        u0={"fan": 3000.0, "pump_ht": 2400.0, "pump_lt": 2400.0},
                        d0={**HETV_D, "T_amb": 25.0}, steps={"fan": 500.0, "Q_gen": 8.0}, previews={"Q_low": ["Q_gen"]},
                        hold_s=100, settle_s=600)
    fit, tests = identify_from_steps(plant, spec, np.r_[np.full(12, 25.0), 3000.0, 2400.0, 2400.0], None, 1.0)
    gain = fit.model.meta["disturbance_preview"]["Q_low"]["Q_gen"]
    assert gain == pytest.approx(1.0, abs=0.01)  # the oil cooler and IC2 heats move a little with the LT temperatures
    est = StateEstimator(fit.model, 1.0, LoopSignals.of_plant(plant, []))
    d = np.tile([HETV_D[n] for n in plant.disturbance_names], (4, 1))
    d[:, plant.disturbance_names.index("Q_gen")] = [10.0, 10.0, 14.0, 6.0]
    y = np.zeros(plant.ny)
    y[plant.output_names.index("Q_low")] = 100.0
    np.testing.assert_allclose(est.d_of(d, y)[:, 0], 100.0 + gain * np.array([0.0, 0.0, 4.0, -4.0]))
    np.testing.assert_allclose(est.d_of(d[0], y), [100.0])  # no preview: the measurement now
    with pytest.raises(ConfigError, match="not stepped plant disturbances"):
        identify_from_steps(plant, spec.model_copy(update={"previews": {"Q_low": ["Q_ctl"]}}),
                            np.r_[np.full(12, 25.0), 3000.0, 2400.0, 2400.0], None, 1.0)


@pytest.mark.slow
@pytest.mark.parametrize("condition", ["25C", "45C"])
def test_the_recipes_lt_targets_are_the_plants_steady_states_with_the_other_targets_met(condition):
    """hetv-mpc's LT outlet targets (57.5 / 69.4 degC) follow its stated rule at the cycle's mean loads."""
    from tmscal.loop_recipe import build_cycle, build_plant
    from tmscal.plants.hetv_targets import consistent_lt_target
    from tmscal.recipes import load_recipe

    r = load_recipe("recipes/hetv-mpc.toml", "validate")
    plant = build_plant(r.plant)
    d = build_cycle(r, condition, plant).d.mean(axis=0)
    T = consistent_lt_target(plant.model, d, T_high_out=95.0, io_high=7.0, io_low=12.0)
    assert T == pytest.approx(r.conditions[condition].references["T_low_out"], abs=0.05)
    # the fixed 65 degC of before is over-cooled at 25 degC and unreachable at 45 degC
    assert (T < 60.0) if condition == "25C" else (T > 68.0)
