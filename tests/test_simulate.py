"""Simulation: sub-step choice on a stiff linear model, CVODES, the divergence and bounds guards,
input hold semantics, and the result object."""

from __future__ import annotations

import json
import math
import shutil

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import expm

from tmscal.errors import ConfigError
from tmscal.models import Model, casadi_tools, signals
from tmscal.models.simulate import (
    STABILITY_MARGIN,
    SimulationResult,
    choose_substeps,
    rk4_amplification,
    rk4_step_ok,
    simulate,
    step_function,
)
from tmscal.results import SolveResult, SolverTally


def linear_model(A, B, lower=None, upper=None, name="lin") -> Model:
    A, B = np.asarray(A, float), np.asarray(B, float)
    nx, nu = B.shape
    x, u, d, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("d", 0), ca.SX.sym("p", 0)
    return Model.from_expressions(
        name, x=x, u=u, d=d, p=p, xdot=ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u), y=x,
        states=signals([f"x{i}" for i in range(nx)], lower=lower, upper=upper),
        inputs=signals([f"u{i}" for i in range(nu)]), disturbances=(), outputs=signals([f"y{i}" for i in range(nx)]),
        params=(), p_value=[],
    )


def scalar_model(xdot_of, y_of=None, lower=-math.inf, upper=math.inf, name="scalar") -> Model:
    x, u, d, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("d", 0), ca.SX.sym("p", 0)
    return Model.from_expressions(
        name, x=x, u=u, d=d, p=p, xdot=xdot_of(x, u), y=x if y_of is None else y_of(x, u),
        states=signals(["x"], lower=[lower], upper=[upper]), inputs=signals(["u"]), disturbances=(),
        outputs=signals(["y"]), params=(), p_value=[],
    )


def exact_zoh(A, B, x0, u, dt):
    """Exact sampled solution of dx/dt = A x + B u with u held per sample, shape (n_t, n_x)."""
    nx, nu = B.shape
    M = np.zeros((nx + nu, nx + nu))
    M[:nx, :nx], M[:nx, nx:] = A, B
    E = expm(M * dt)
    Ad, Bd = E[:nx, :nx], E[:nx, nx:]
    x = [np.asarray(x0, float)]
    for k in range(u.shape[0] - 1):
        x.append(Ad @ x[-1] + Bd @ u[k])
    return np.array(x)


# A stiff linear model: eigenvalues -0.01 and -50 (coupled, so the fast mode excites the slow one).
A_STIFF = np.array([[-0.01, 0.5], [0.0, -50.0]])
B_STIFF = np.array([[0.0], [50.0]])
T_STIFF = np.arange(0.0, 200.0, 1.0)
U_STIFF = np.repeat([[1.0], [-2.0], [0.5], [3.0]], 50, axis=0)


def test_rk4_polynomial_known_values():
    # R(-2.785...) = 1 is where the region meets the real axis; on the imaginary axis |R(iy)| = 1 at y = 2*sqrt(2).
    assert rk4_amplification(-2.7853) == pytest.approx(1.0, abs=1e-3)
    assert rk4_amplification(2j * math.sqrt(2)) == pytest.approx(1.0, abs=1e-12)
    assert rk4_amplification(-1.0) == pytest.approx(1 - 1 + 1 / 2 - 1 / 6 + 1 / 24)


def test_substeps_for_stiff_linear_model_are_the_fewest_stable():
    n = choose_substeps([-0.01, -50.0], dt=1.0)
    # real axis: 50 * h <= 0.8 * 2.7853 -> h <= 0.04456 -> n = 23
    assert n == 23
    assert rk4_step_ok([-50.0], 1.0 / n) and not rk4_step_ok([-50.0], 1.0 / (n - 1))
    assert 50.0 * (1.0 / n) <= STABILITY_MARGIN * 2.7853


def test_substeps_complex_and_imaginary_eigenvalues():
    lam = [-1 + 10j, -1 - 10j]
    n = choose_substeps(lam, dt=1.0)
    assert np.all(rk4_amplification(np.array(lam) / n / STABILITY_MARGIN) <= 1 + 1e-12)
    assert np.any(rk4_amplification(np.array(lam) / (n - 1) / STABILITY_MARGIN) > 1)
    # an undamped oscillator: h * omega / 0.8 <= 2*sqrt(2)  ->  omega = 10: n = ceil(10 / (0.8 * 2.828)) = 5
    assert choose_substeps([10j, -10j], dt=1.0) == 5


def test_stiff_linear_rk4_matches_exact_solution():
    model = linear_model(A_STIFF, B_STIFF)
    res = simulate(model, T_STIFF, [1.0, 0.0], U_STIFF, None)
    assert res.status == "ok" and res.success and res.method == "rk4"
    assert res.substeps == 23 and res.h == pytest.approx(1 / 23)
    assert res.max_abs_eig == pytest.approx(50.0)
    assert "23 sub-steps" in res.substeps_reason
    exact = exact_zoh(A_STIFF, B_STIFF, [1.0, 0.0], U_STIFF, 1.0)
    assert np.abs(res.x - exact).max() < 1e-6
    assert res.iterations == (len(T_STIFF) - 1) * 23
    np.testing.assert_allclose(res.y, res.x)


def test_too_few_substeps_is_said_and_goes_unstable():
    model = linear_model(np.diag([-0.01, -50.0]), B_STIFF, lower=[-1e3, -1e3], upper=[1e3, 1e3])
    res = simulate(model, T_STIFF, [1.0, 0.0], U_STIFF, None, method="rk4", substeps=10)
    assert "FAILS" in res.substeps_reason
    assert res.status == "diverged" and res.state_diverged == "x1"


def test_stiff_linear_cvodes_matches_exact_solution():
    model = linear_model(A_STIFF, B_STIFF)
    res = simulate(model, T_STIFF, [1.0, 0.0], U_STIFF, None, method="cvodes")
    assert res.status == "ok" and res.method == "cvodes" and res.substeps is None
    exact = exact_zoh(A_STIFF, B_STIFF, [1.0, 0.0], U_STIFF, 1.0)
    assert np.abs(res.x - exact).max() < 1e-6


def test_auto_switches_to_cvodes_when_rk4_needs_too_many_substeps():
    A = np.array([[-0.01, 0.5], [0.0, -500.0]])
    B = np.array([[0.0], [500.0]])
    res = simulate(linear_model(A, B), T_STIFF, [1.0, 0.0], U_STIFF, None)
    assert res.method == "cvodes" and "225 sub-steps" in res.substeps_reason
    assert np.abs(res.x - exact_zoh(A, B, [1.0, 0.0], U_STIFF, 1.0)).max() < 1e-6


@pytest.mark.parametrize("method", ["rk4", "cvodes"])
def test_blow_up_is_reported_as_diverged_without_nan_rows(method):
    # dx/dt = x^2, x(0) = 1  ->  x = 1 / (1 - t), infinite at t = 1
    model = scalar_model(lambda x, u: x**2)
    t = np.arange(0.0, 2.0, 0.03)  # the singularity falls inside the sample [0.99, 1.02)
    res = simulate(model, t, [1.0], np.zeros((t.size, 1)), None, method=method)
    assert res.status == "diverged" and not res.success
    assert res.state_diverged == "x"
    assert 0.99 < res.t_diverged <= 1.1
    assert res.x.shape == (res.t.size, 1) and res.y.shape == (res.t.size, 1)
    assert np.all(np.isfinite(res.x)) and np.all(np.isfinite(res.y))
    assert res.t[-1] < res.t_diverged
    keep = res.t <= 0.9
    np.testing.assert_allclose(res.x[keep, 0], 1 / (1 - res.t[keep]), rtol=1e-3)
    assert "'x'" in res.message


def test_bounds_guard_stops_at_first_sample_outside():
    model = scalar_model(lambda x, u: u, upper=5.0)
    t = np.arange(0.0, 10.0, 1.0)
    res = simulate(model, t, [0.0], np.ones((t.size, 1)), None)
    assert res.status == "diverged" and res.state_diverged == "x"
    assert res.t_diverged == pytest.approx(6.0)
    np.testing.assert_allclose(res.x[:, 0], np.arange(6.0))  # x = 5 sits on the bound and is kept
    assert "left its bounds" in res.message
    free = simulate(model, t, [0.0], np.ones((t.size, 1)), None, check_bounds=False)
    assert free.status == "ok" and free.x[-1, 0] == pytest.approx(9.0)


def test_divergence_located_exactly_across_chunks():
    # crosses the bound at sample 437, well inside the third chunk
    model = scalar_model(lambda x, u: u, upper=436.5)
    t = np.arange(0.0, 1000.0)
    res = simulate(model, t, [0.0], np.ones((t.size, 1)), None)
    assert res.t_diverged == 437.0 and res.t.size == 437 and res.x[-1, 0] == pytest.approx(436.0)


def test_nan_output_is_diverged():
    model = scalar_model(lambda x, u: -1.0 + 0 * x, y_of=lambda x, u: ca.sqrt(x))
    t = np.arange(0.0, 5.0)
    res = simulate(model, t, [2.5], np.zeros((t.size, 1)), None)
    assert res.status == "diverged" and res.state_diverged == "y" and res.t_diverged == 3.0
    assert np.all(np.isfinite(res.y)) and res.t.size == 3


@pytest.mark.parametrize("method", ["rk4", "cvodes"])
def test_input_hold_matches_analytic_piecewise_solution(method):
    # dx/dt = -a x + b u, u[k] held on [t_k, t_k+1): x_{k+1} = e^{-a dt} x_k + b/a (1 - e^{-a dt}) u_k
    a, b, dt = 0.3, 2.0, 0.5
    model = scalar_model(lambda x, u: -a * x + b * u, y_of=lambda x, u: x + 10 * u)
    t = np.arange(0.0, 20.0, dt)
    u = np.where((t >= 3) & (t < 9), 1.0, 0.0) + np.where(t >= 14, -0.5, 0.0)
    # RK4 gets 10 sub-steps: the sub-step rule is for stability, this test is about the hold
    res = simulate(model, t, [1.0], u[:, None], None, method=method, substeps=10 if method == "rk4" else None)
    x = [1.0]
    for k in range(t.size - 1):
        x.append(math.exp(-a * dt) * x[-1] + b / a * (1 - math.exp(-a * dt)) * u[k])
    np.testing.assert_allclose(res.x[:, 0], x, atol=1e-7)
    np.testing.assert_allclose(res.y[:, 0], np.array(x) + 10 * u, atol=1e-7)  # y_k sees u_k


def test_disturbances_and_parameters_enter():
    x, u, d, p = ca.SX.sym("x"), ca.SX.sym("u", 0), ca.SX.sym("d"), ca.SX.sym("p")
    model = Model.from_expressions(
        "amb", x=x, u=u, d=d, p=p, xdot=-p * (x - d), y=x, states=signals(["T"]), inputs=(),
        disturbances=signals(["T_amb"]), outputs=signals(["T"]), params=signals(["k"]), p_value=[0.1],
    )
    t = np.arange(0.0, 30.0)
    res = simulate(model, t, [0.0], None, np.full((t.size, 1), 35.0), p=[0.2])
    assert res.substeps == 1 and res.max_abs_eig == pytest.approx(0.2)
    # one RK4 step of dx/dt = -k (x - T_amb): x_{k+1} - T_amb = R(-k h) (x_k - T_amb)
    np.testing.assert_allclose(res.x[:, 0], 35.0 * (1 - rk4_amplification(-0.2) ** np.arange(t.size)), rtol=1e-12)
    np.testing.assert_allclose(res.x[:, 0], 35.0 * (1 - np.exp(-0.2 * t)), rtol=2e-5)


def test_step_function_is_cached_and_matches_simulate():
    casadi_tools._cache.clear()  # a full cache (earlier tests) would evict one entry per new one
    model = linear_model(A_STIFF, B_STIFF)
    F = step_function(model, 1.0, 23)
    assert step_function(model, 1.0, 23) is F
    res = simulate(model, T_STIFF[:2], [1.0, 0.0], U_STIFF[:2], None)
    n_cached = len(casadi_tools._cache)
    simulate(model, T_STIFF, [0.5, 0.0], U_STIFF, None)  # same model, dt and sub-steps: nothing rebuilt
    simulate(linear_model(A_STIFF, B_STIFF), T_STIFF, [0.5, 0.0], U_STIFF, None)  # rebuilt, same content
    assert len(casadi_tools._cache) == n_cached
    simulate(linear_model(A_STIFF * 1.01, B_STIFF), T_STIFF, [0.5, 0.0], U_STIFF, None)  # other content
    assert len(casadi_tools._cache) > n_cached
    x1 = np.asarray(F([1.0, 0.0], U_STIFF[0], [], [])).reshape(-1)
    np.testing.assert_allclose(x1, res.x[1], rtol=1e-14)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="jit needs a C compiler")
def test_jit_gives_the_same_trajectory():
    model = linear_model(A_STIFF, B_STIFF)
    plain = simulate(model, T_STIFF, [1.0, 0.0], U_STIFF, None)
    compiled = simulate(model, T_STIFF, [1.0, 0.0], U_STIFF, None, jit=True)
    np.testing.assert_allclose(compiled.x, plain.x, rtol=1e-12, atol=1e-12)


def test_result_is_a_solve_result():
    model = linear_model(A_STIFF, B_STIFF)
    res = simulate(model, T_STIFF, [1.0, 0.0], U_STIFF, None)
    assert isinstance(res, SimulationResult) and isinstance(res, SolveResult)
    tally = SolverTally()
    tally.add(res.solve)
    assert tally.counts["ok"] == 1 and tally.n_failed == 0
    summary = json.loads(json.dumps(res.to_dict()))
    assert summary["substeps"] == 23 and summary["n_samples"] == T_STIFF.size and summary["status"] == "ok"
    assert res.wall_s > 0


def test_bad_arguments_name_what_is_wrong():
    model = linear_model(A_STIFF, B_STIFF, lower=[-1, -1], upper=[1, 1])
    with pytest.raises(ConfigError, match=r"u has shape \(200, 2\), expected \(200, 1\)"):
        simulate(model, T_STIFF, [0, 0], np.zeros((200, 2)), None)
    u = U_STIFF.copy()
    u[7, 0] = np.nan
    with pytest.raises(ConfigError, match=r"u\[7, 'u0'\] is nan"):
        simulate(model, T_STIFF, [0, 0], u, None)
    with pytest.raises(ConfigError, match="uniform step"):
        simulate(model, np.array([0.0, 1.0, 3.0]), [0, 0], np.zeros((3, 1)), None)
    with pytest.raises(ConfigError, match=r"x0\['x1'\] = 2 is outside its bounds"):
        simulate(model, T_STIFF, [0, 2], U_STIFF, None)
    with pytest.raises(ConfigError, match="method must be"):
        simulate(model, T_STIFF, [0, 0], U_STIFF, None, method="euler")
