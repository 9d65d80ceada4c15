"""Linear models of the protocol and their identification from step tests."""

import numpy as np
import pytest

from tmscal.errors import ConfigError
from tmscal.identify.estimate import Case
from tmscal.identify.linear_fit import fit_linear
from tmscal.identify.step_tests import StepTestSpec, identify_from_steps
from tmscal.models.artifacts import load_model
from tmscal.models.linear import linear_model, matrices, save_linear
from tmscal.models.linearise import linearise
from tmscal.models.protocol import Signal
from tmscal.models.simulate import simulate
from tmscal.plants.registry import plant_model

A_TRUE = np.array([[-0.02, 0.01], [0.005, -0.04]])
B_TRUE = np.array([[-0.3], [0.1]])
E_TRUE = np.array([[0.02], [0.05]])
C_TRUE = np.array([0.001, -0.002])
STATES = [Signal("T_a", "degC"), Signal("T_b", "degC")]
INPUTS = [Signal("u", "1", 0, 1)]
DISTS = [Signal("Q", "kW")]


def true_model():
    return linear_model("truth", STATES, INPUTS, DISTS, A_TRUE, B_TRUE, E_TRUE, C_TRUE, [60.0, 40.0], [0.5], [100.0])


def doublet_cases(model, n_hold=300):
    t = np.arange(3 * n_hold) * 1.0
    cases = []
    for col, amp in (("u", 0.2), ("Q", 30.0)):
        U, D = np.full((len(t), 1), 0.5), np.full((len(t), 1), 100.0)
        (U if col == "u" else D)[:, 0] += np.repeat([amp, -amp, 0.0], n_hold)
        sim = simulate(model, t, [60.0, 40.0], U, D)
        cases.append(Case(t, sim.x, U, D, f"step {col}"))
    return cases


def test_least_squares_recovers_a_known_linear_system_exactly():
    fit = fit_linear(doublet_cases(true_model()), STATES, INPUTS, DISTS, refine=False)
    A, B, E, c = matrices(fit.model)
    # the fit's reference point is the cases' start; the affine term moves with it
    x_ref, u_ref, d_ref = (np.array(fit.model.meta[k]) for k in ("x_ref", "u_ref", "d_ref"))
    c_at_truth_ref = c + A @ (np.array([60.0, 40.0]) - x_ref) + B @ (np.array([0.5]) - u_ref) + E @ (np.array([100.0]) - d_ref)
    np.testing.assert_allclose(A, A_TRUE, atol=1e-5)
    np.testing.assert_allclose(B, B_TRUE, atol=1e-5)
    np.testing.assert_allclose(E, E_TRUE, atol=1e-6)
    np.testing.assert_allclose(c_at_truth_ref, C_TRUE, atol=1e-6)
    assert fit.method == "least_squares" and fit.status == "ok"
    assert max(fit.rmse.values()) < 1e-4 < min(fit.rmse_hold.values())
    assert fit.model.meta["continuous_from"] == "zoh"


def test_output_error_refinement_keeps_an_exact_fit(tmp_path):
    fit = fit_linear(doublet_cases(true_model()), STATES, INPUTS, DISTS, refine=True, segment_samples=100, n_segments=10,
                     max_iter=5)
    assert max(fit.rmse.values()) < 1e-4
    assert fit.refine["cost_after"] <= fit.refine["cost_before"] + 1e-12


def test_linear_model_artifact_round_trip(tmp_path):
    m = true_model()
    save_linear(tmp_path / "model.json", m)
    back = load_model(tmp_path / "model.json")
    x, u, d = [61.0, 39.0], [0.3], [120.0]
    np.testing.assert_array_equal(back.rhs(x, u, d), m.rhs(x, u, d))
    np.testing.assert_array_equal(back.output(x, u, d), m.output(x, u, d))
    assert back.state_names == ["T_a", "T_b"] and back.meta["x_ref"] == [60.0, 40.0]


def test_step_tests_on_a_plant_recover_its_linearisation_at_the_point():
    """The demo plant C dT/dt = Q − V k (T − T_cool) − UA (T − T_amb): small doublets give the
    Jacobians at the settled point."""
    plant = plant_model("thermal_mass")
    spec = StepTestSpec(states=["T"], disturbances=["Q"], u0={"V": 0.5}, d0={"Q": 10.0, "T_cool": 30.0, "T_amb": 25.0},
                        steps={"V": 0.02, "Q": 0.5}, hold_s=400, settle_s=2000)
    fit, tests = identify_from_steps(plant, spec, [40.0], None, 1.0)
    assert tests.excited == ["V", "Q"] and tests.amplitudes == [0.02, 0.5]
    lin = linearise(plant, tests.x_point, tests.u_point, tests.d_point)
    A, B, E, _ = matrices(fit.model)
    assert A[0, 0] == pytest.approx(lin.A[0, 0], rel=0.02)
    assert B[0, 0] == pytest.approx(lin.B[0, 0], rel=0.05)
    assert E[0, 0] == pytest.approx(lin.Bd[0, 0], rel=0.02)
    # the point is an equilibrium: the settled temperature the plant's balance gives
    T_eq = (10.0 + 0.5 * 0.8 * 30.0 + 0.02 * 25.0) / (0.5 * 0.8 + 0.02)
    assert tests.x_point[0] == pytest.approx(T_eq, rel=1e-6)


def test_step_test_spec_errors_name_the_signal():
    plant = plant_model("thermal_mass")
    with pytest.raises(ConfigError, match="states \\['T_x'\\] are not outputs"):
        identify_from_steps(plant, StepTestSpec(states=["T_x"]), [40.0], None, 1.0)
    with pytest.raises(ConfigError, match="steps names \\['T_sky'\\]"):
        identify_from_steps(plant, StepTestSpec(states=["T"], steps={"T_sky": 1.0}, settle_s=0), [40.0], None, 1.0)
    with pytest.raises(ConfigError, match="'V' sits at a bound"):
        identify_from_steps(plant, StepTestSpec(states=["T"], u0={"V": 1.0}, d0={"Q": 10.0, "T_cool": 30.0, "T_amb": 25.0},
                                                settle_s=0), [40.0], None, 1.0)
