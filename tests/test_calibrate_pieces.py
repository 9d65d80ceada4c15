"""Pieces of tmscal calibrate: features, the calibration artifact, proof cycles, the engine block
and the recalibration's RLS on the dyno model, recipe errors."""

import json

import numpy as np
import pytest

from tests._loops import two_lag_loop
from tmscal.calibrate.calibration import Calibration, LoopCalibrationData
from tmscal.calibrate.feedback import PILag
from tmscal.calibrate.feedforward import FeatureMap, SVMFeedforward
from tmscal.calibrate.proof import build_cycle, schedule
from tmscal.calibrate.recipe import CalibrateRecipe
from tmscal.calibrate.setup import feature_map
from tmscal.closedloop import Cycle, run_closed_loop
from tmscal.errors import ConfigError
from tmscal.plants import dyno as D

LOOP = {"name": "coolant", "output": "T_eng_out_c", "valve": "gamma_c", "heater": "Q_ht_c", "water_flow": "W_cw_c",
        "flow": "W_c", "setpoint": 90.0, "setpoint_range": [80.0, 100.0],
        "heat": {"a0": "a0_1", "a1": "a1_1", "a2": "a2_1", "a3": "a3_1"}, "flow_per_speed": "k_W_c"}


def recipe(**extra):
    return CalibrateRecipe.model_validate({"kind": "fitness-svm", "model": {"plant": "dyno_greybox"}, "loops": [LOOP], **extra})


def test_heat_flow_features_are_the_engine_law():
    m = D.greybox_model()
    fm = feature_map(m, recipe(svm={"features": "heat_flow"}), recipe().loops[0])
    p = D.nominal_params(D.Effects.none())
    d = np.array([3000.0, 100.0, 18.0, 0.7, 1.1])
    q = p["a0_1"] + p["a1_1"] * 3000 + p["a2_1"] * 100 + p["a3_1"] * 3000 * 100
    np.testing.assert_allclose(fm(d, 95.0)[0], [q, p["k_W_c"] * 3000, 0.7, 95.0 - 18.0], rtol=1e-12)
    assert fm.names == ["heat", "flow", "W_cw_c", "setpoint_margin"]
    again = FeatureMap.from_dict(json.loads(json.dumps(fm.to_dict())))
    np.testing.assert_array_equal(again(d, 95.0), fm(d, 95.0))


def test_recipe_errors_name_what_is_wrong():
    with pytest.raises(ValueError, match="speed"):
        recipe(conditions={"ranges": {"load": [0, 1]}})
    with pytest.raises(ValueError, match="rpm"):
        recipe(fitness={"steps": {"rpm": 1.0}})
    with pytest.raises(ValueError, match="design model"):
        CalibrateRecipe.model_validate({"kind": "fitness-svm", "loops": [LOOP]})
    from tmscal.calibrate.setup import loop_setups

    bad = recipe(loops=[{**LOOP, "valve": "gamma_x"}])
    with pytest.raises(ConfigError, match="gamma_x"):
        loop_setups(D.greybox_model(), bad)


def test_proof_cycle_schedules_and_cumulative_steps():
    r = recipe(proof={"duration": 100.0, "settle_s": 20.0, "setpoints": {"coolant": [[0, 90.0], [30, 100.0]]},
                      "steps": [{"t": 40, "change": {"load": 10.0}}, {"t": 60, "change": {"load": 5.0, "water_flow": 0.1}}],
                      "conditions": [{"id": "c", "speed": 2000.0, "load": 50.0, "water_temperature": 20.0, "water_flow": 1.0}]})
    plant = D.dyno_model()
    cyc = build_cycle(r, plant, r.proof.conditions[0])
    t = cyc.t
    names = plant.disturbance_names
    assert t[0] == 0 and t[-1] == 120.0
    np.testing.assert_array_equal(cyc.r[:, 0][[0, 49, 50, 120]], [90.0, 90.0, 100.0, 100.0])  # times after settling
    L = cyc.d[:, names.index("L")]
    np.testing.assert_array_equal(L[[59, 60, 79, 80]], [50.0, 60.0, 60.0, 65.0])
    assert cyc.d[80, names.index("W_cw_c")] == pytest.approx(1.1)
    np.testing.assert_array_equal(schedule([(10, 2.0), (0, 1.0)], np.array([0.0, 9.9, 10.0])), [1.0, 1.0, 2.0])


def _calibration():
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(0, 30, 200), rng.uniform(40, 80, 200)]
    # heater on when the setpoint is high for the disturbance: S1, off when low: S0, between: S2
    score = X[:, 1] - 1.2 * X[:, 0]
    classes = np.where(score > 45, 1, np.where(score < 35, 0, 2))
    ff = SVMFeedforward.fit(X, classes, ["w", "setpoint"], (0.0, 4.0), C=100.0, sigma=1.5)
    fm = FeatureMap.of(["w"], ["w", "setpoint"])
    lp = LoopCalibrationData("loop", "y", "valve", "heater", 0, (0.05, 0.95), (0.0, 4.0), fm, ff,
                             PILag(0.05, 0.004, 2.0, 8.0), 0.06, 0.005)
    return Calibration([lp], {"ref": {"plant": "thermal_mass"}})


def test_calibration_round_trips_to_identical_control(tmp_path):
    cal = _calibration()
    path = cal.save(tmp_path / "calibration.json")
    again = Calibration.load(path)
    m = two_lag_loop()
    t = np.arange(400.0)
    cyc = Cycle("c", t, np.where(t < 200, 8.0, 25.0)[:, None], np.where(t < 100, 55.0, 62.0)[:, None], ["y"])
    runs = []
    for c in (cal, again):
        new, base = c.controllers([0.0, 0.0])
        runs.append([run_closed_loop(m, ctrl, cyc, [20.0, 30.0], [0.5, 1.0], noise_std=[0.1], seed=3) for ctrl in (new, base)])
    for a, b in zip(*runs):
        np.testing.assert_array_equal(a.u, b.u)
        assert a.status == "ok"
    assert runs[0][0].u[150, 1] == 4.0 and runs[0][0].u[-1, 1] == 0.0  # the stored law: S1, then S0 after the step in w


COEF = ["a1_1", "a2_1", "a3_1", "a1_2", "a2_2", "a3_2"]
BLOCK = (["T_eng_out_c", "T_eng_out_o", "T_eng1", "T_eng2"], ["T_eng_out_c", "T_eng_out_o"],
         [["T_hex_c", "T_ht_c"], ["T_hex_o", "T_ht_o"]])


def _engine_change_logs():
    """Noise-free logs of the grey-box model with a1..a3 times 1.3, at fixed speeds with load steps."""
    from tmscal.models.simulate import simulate

    base = D.nominal_params(D.Effects.none())
    true = {**base, **{k: base[k] * 1.3 for k in COEF}}
    plant = D.greybox_model(true)
    rng = np.random.default_rng(1)
    n = 480
    t = np.arange(float(n))
    N = np.repeat([1800.0, 3000.0, 4200.0, 2400.0], n // 4)
    L = np.repeat(rng.uniform(30, 150, n // 15), 15)
    d = np.c_[N, L, np.full(n, 20.0), np.full(n, 1.2), np.full(n, 1.2)]
    u = np.tile([0.55, 0.6, 2.0, 1.0], (n, 1))
    y = simulate(plant, t, D.steady_state(plant, u[0], d[0]), u, d, substeps=plant.meta["substeps"]).y  # stable at every speed
    on = plant.output_names
    case = {"t": t, "T_in": y[:, [on.index("T_eng_in_c"), on.index("T_eng_in_o")]],
            "T_out": y[:, [on.index("T_eng_out_c"), on.index("T_eng_out_o")]], "d": d}
    return true, plant, case, u, d, y


def test_engine_block_and_rls_recover_the_heat_rejection_of_the_model():
    """Logs of the grey-box model itself (noise-free, at fixed speeds with load steps): the RLS on
    its engine block recovers the scaled coefficients to the integration error."""
    from tmscal.calibrate.recalibrate import EngineBlock, identify_heat_rejection

    true, plant, case, u, d, y = _engine_change_logs()
    block = EngineBlock.of(D.greybox_model(), *BLOCK, COEF)
    # the block reproduces the full model's engine rows
    x = D.steady_state(plant, u[0], d[0])
    iE = [plant.state_names.index(s) for s in block.states]
    np.testing.assert_allclose(np.asarray(block.f(x[iE], case["T_in"][0], d[0], plant.p)).ravel(),
                               plant.rhs(x, u[0], d[0])[iE], atol=1e-12)
    fit = identify_heat_rejection(block, [case], speed_index=0, burn_in_s=0.0, sensor_lags=(0.0, 3.0))
    assert fit.sensor_lag == 0.0
    np.testing.assert_allclose(fit.identified, [true[k] for k in COEF], rtol=0.03)


def test_a_misfit_block_is_refined_on_the_logs():
    """The coolant side's heat capacity split wrongly between fluid and block (as the grey box's
    campaign leaves it): the RLS alone misses a1..a3; with the masses re-estimated on the logs
    (variable projection) it recovers them and the masses."""
    from tmscal.calibrate.recalibrate import EngineBlock, identify_heat_rejection

    true, plant, case, *_ = _engine_change_logs()
    wrong = D.greybox_model({"m_eng_c": 12.0, "mC_eng1": 20.0})  # true 4 kg, 40 kJ/K
    block = EngineBlock.of(wrong, *BLOCK, COEF)
    plain = identify_heat_rejection(block, [case], speed_index=0, burn_in_s=0.0, sensor_lags=(0.0,))
    assert np.max(np.abs(plain.identified / [true[k] for k in COEF] - 1)) > 0.1
    fit = identify_heat_rejection(block, [case], speed_index=0, burn_in_s=0.0, sensor_lags=(0.0,),
                                  refine=["m_eng_c", "mC_eng1"])
    np.testing.assert_allclose(fit.identified, [true[k] for k in COEF], rtol=0.03)
    m_c, mC_1 = (fit.refined[k][1] for k in ("m_eng_c", "mC_eng1"))
    # the side's heat capacity is fixed to 1 %; the fluid's share (its time constant about 1 s, one
    # sample) to 15 %
    C_c = D.nominal_params()["C_c"]
    assert m_c * C_c + mC_1 == pytest.approx(4.0 * C_c + 40.0, rel=0.01)
    assert m_c == pytest.approx(4.0, rel=0.15) and mC_1 == pytest.approx(40.0, rel=0.06)
    assert fit.refined["m_eng_c"][0] == 12.0
    assert fit.lag_residuals[0.0] < 0.2 * plain.lag_residuals[0.0]


def test_jit_builds_outside_the_working_directory(tmp_path, monkeypatch):
    """CasADi's jit writes its C source and objects to the working directory unless told; tmscal's
    compiled responses build in <tmp>/tmscal-jit and leave nothing behind in the user's folder."""
    import shutil

    from tmscal.calibrate.fitness import _response_function
    from tmscal.models.compiled import compiler

    if compiler() is None or shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.chdir(tmp_path)
    m = two_lag_loop()
    fn = _response_function(m, 1.0, 1, 3, 2, jit=True)
    Y = np.asarray(fn(np.zeros((m.nx, 2)), np.ones((m.nu, 2)), np.zeros((m.nd, 2)), m.p))
    assert Y.shape == (m.ny, 8) and np.all(np.isfinite(Y))
    assert list(tmp_path.iterdir()) == []


def test_recalibration_shortfalls_are_warnings():
    """Undetermined or negative coefficients degrade the run; inaccurate ones and an RMSE beyond
    the accepted ratio are said without degrading (the acceptance gates judge them); a clean
    recalibration says nothing."""
    from types import SimpleNamespace

    from tmscal.calibrate.new_engine import warn_acceptance

    warned = []
    ctx = SimpleNamespace(warn=lambda code, msg, degrades=True: warned.append((code, degrades)))
    r = recipe()
    fit = SimpleNamespace(coefficients=["a1_1", "a2_1"], identified=np.array([1e-3, -0.01]), std_error=np.array([2e-4, 1e-4]))
    run = SimpleNamespace(recipe=r, fit=fit)
    warn_acceptance(run, {"a_rel_error": {"a1_1": 0.3, "a2_1": -1.5}, "a_max_rel_error": 1.5, "rmse_after": 2.2,
                          "rmse_nominal": 1.9, "rmse_after_over_nominal": 2.2 / 1.9}, ctx)
    assert warned == [("recalibration_undetermined", True), ("recalibration_negative", True),
                      ("recalibration_inaccurate", False), ("recalibration_rmse", False)]
    warned.clear()
    fit.identified, fit.std_error = np.array([1e-3, 0.01]), np.array([1e-5, 1e-4])
    warn_acceptance(run, {"a_rel_error": {"a1_1": 0.01, "a2_1": -0.02}, "a_max_rel_error": 0.02,
                          "rmse_after": 2.0, "rmse_nominal": 1.9, "rmse_after_over_nominal": 2.0 / 1.9}, ctx)
    assert warned == []


def test_design_gates_do_not_judge_the_recalibration():
    from tmscal.recipes import check_acceptance

    gates = {"svm_accuracy": ">= 0.98", "median_rmse_ratio": ">= 2"}
    design = recipe(acceptance=gates)
    assert [v["metric"] for v in check_acceptance(design, {"svm_accuracy": 0.99, "median_rmse_ratio": 1.1})] == \
        ["svm_accuracy", "median_rmse_ratio"]
    new = recipe(acceptance=gates, engine="new")
    # the recalibration's metrics have no svm_accuracy: judging them by the design gates would be a ConfigError
    assert check_acceptance(new, {"a_max_rel_error": 0.3}) == []
    assert new.acceptance == gates


def test_recalibration_gates_judge_the_engine_new_form():
    """[recalibration.acceptance] gates --engine new only; a metric the logs cannot show (no truth: None) fails."""
    from pydantic import ValidationError

    from tmscal.recipes import check_acceptance

    rc = {"acceptance": {"a_max_rel_error": "<= 0.05", "rmse_after_over_nominal": "<= 1.1"}}
    new = recipe(engine="new", recalibration=rc)
    v = check_acceptance(new, {"a_max_rel_error": 0.3, "rmse_after_over_nominal": 1.05})
    assert [(x["metric"], x["passed"]) for x in v] == [("a_max_rel_error", False), ("rmse_after_over_nominal", True)]
    v = check_acceptance(new, {"a_max_rel_error": None, "rmse_after_over_nominal": None})
    assert [x["passed"] for x in v] == [False, False]
    assert check_acceptance(recipe(recalibration=rc), {}) == []
    with pytest.raises(ValidationError, match="recalibration.acceptance.a_max_rel_error"):
        recipe(engine="new", recalibration={"acceptance": {"a_max_rel_error": "about 5 %"}})


def test_sensor_lag_is_exact_for_a_signal_linear_between_samples():
    """A ramp through a first-order lag from rest: ``t − τ(1 − e^(−t/τ))`` at every sample (a
    hold-exact lag is half a sample late, which biased the speed term of the recalibration)."""
    from tmscal.calibrate.recalibrate import sensor_lagged

    t = np.arange(0.0, 30.0)
    tau = 3.0
    np.testing.assert_allclose(sensor_lagged(t[:, None], tau, 1.0)[:, 0], t - tau * (1 - np.exp(-t / tau)), atol=1e-12)
    assert sensor_lagged(t, 0.0, 1.0) is t


def test_rls_through_thermocouple_lags_finds_the_lag_and_the_coefficients():
    """The grey-box model's logs through 3 s thermocouple lags (noise-free): the lag search between
    the candidates 2 and 4 s lands on 3 s and the coefficients are recovered."""
    from tmscal.calibrate.recalibrate import EngineBlock, identify_heat_rejection
    from tmscal.models.simulate import simulate

    true, _, case, u, d, _ = _engine_change_logs()
    lagged = D.dyno_model({k: v for k, v in true.items()} | {"tau_tc": 3.0},
                          D.Effects(pipes=False, valve_lag=False, thermocouple_lag=True))
    x0 = np.r_[D.steady_state(D.greybox_model(true), u[0], d[0]), np.zeros(lagged.nx - 12)]
    on = lagged.output_names
    x0[12:] = D.greybox_model(true).output(x0[:12], u[0], d[0])[: lagged.nx - 12]
    y = simulate(lagged, case["t"], x0, u, d, substeps=lagged.meta["substeps"]).y
    case = {**case, "T_in": y[:, [on.index("T_eng_in_c"), on.index("T_eng_in_o")]],
            "T_out": y[:, [on.index("T_eng_out_c"), on.index("T_eng_out_o")]]}
    block = EngineBlock.of(D.greybox_model(), *BLOCK, COEF)
    fit = identify_heat_rejection(block, [case], speed_index=0, burn_in_s=30.0, sensor_lags=(0.0, 2.0, 4.0))
    assert fit.sensor_lag == pytest.approx(3.0, abs=0.05)
    # a1_1 (a constant 0.1 K on the coolant's rise) keeps 7 % from the coolant's sub-second
    # response to the inlet, interpolated between samples; the rest within 1 %
    err = np.abs(fit.identified / [true[k] for k in COEF] - 1)
    assert err[0] < 0.08 and np.max(err[1:]) < 0.01


def test_engine_change_duration_is_for_engine_change_only():
    from tmscal.errors import ConfigError
    from tmscal.plants.dyno_maker import _check

    assert _check({"engine_change": 1.3, "calibration": "dyno", "duration": 3600})["duration"] == 3600
    with pytest.raises(ConfigError, match="--duration is for --engine-change only"):
        _check({"engine_change": None, "calibration": None, "duration": 3600})
