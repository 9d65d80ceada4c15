"""The OCP core: the transcription against analytic optima, the sub-step choice on a stiff model,
output path constraints, warm starts."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tmscal.control.ocp import OCP, Bounds, Cost, WarmStart, choose_ocp_substeps, evaluate_cost
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model, signals
from tmscal.models.simulate import rk4_amplification, simulate

TAU = 5.0


def lag_model(gain: float = 1.0) -> Model:
    """``τ dx/dt = u − x``, output ``y = [x, gain·x]``."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    return Model.from_expressions(
        "lag", x=x, u=u, d=ca.SX.sym("d", 0), p=ca.SX.sym("p", 0), xdot=(u - x) / TAU, y=ca.vertcat(x, gain * x),
        states=signals(["x"]), inputs=signals(["u"], lower=[0.0], upper=[1.0]), disturbances=(),
        outputs=signals(["x", "y"]), params=(), p_value=[])


def discrete_lag(T, N, M):
    """``x = Φ x0 + Γ u`` of the RK4 discretisation (exact for the linear lag)."""
    h = T / N / M
    z = -h / TAU
    a = float(rk4_amplification(z)) ** M * np.sign(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24) ** M
    G = np.array([[a ** (k - j) * (1 - a) if j <= k else 0.0 for j in range(N)] for k in range(N)])
    return a, G


@pytest.mark.parametrize("derivatives", ["assembled", "casadi"])
def test_first_order_lag_bang_optimum(derivatives):
    """Tracking x -> 1 from 0 with u <= 1: u = 1 throughout; J = Δt Σ (1 − x_k)² = Δt Σ a^(2k)."""
    T, N = 20.0, 40
    ocp = OCP(lag_model(), horizon=T, intervals=N, cost=Cost(track={"x": 1.0}), bounds=Bounds.of_model(lag_model()),
              derivatives=derivatives)
    res = ocp.solve([0.0], np.zeros((N, 0)), 1.0, [0.0])
    a, _ = discrete_lag(T, N, ocp.M)
    assert res.status == "Solve_Succeeded" and res.success
    np.testing.assert_allclose(res.u[:, 0], 1.0, atol=1e-5)  # the last inputs barely matter: IPOPT's tolerance
    assert res.objective == pytest.approx(T / N * np.sum(a ** (2 * np.arange(1, N + 1))), rel=1e-7)
    # and the continuous answer τ/2 (1 − e^{−2T/τ}) to the discretisation's accuracy
    assert res.objective == pytest.approx(TAU / 2 * (1 - np.exp(-2 * T / TAU)), rel=0.12)
    assert res.max_continuity < 1e-9 and res.x.shape == (N + 1, 1) and res.iterations > 0


def test_first_order_lag_interior_optimum_is_the_least_squares_answer():
    """With a quadratic effort and wide bounds the optimum is a linear least-squares problem."""
    T, N, e, s = 20.0, 40, 0.5, 20.0
    m = lag_model()
    b = Bounds(np.array([-np.inf]), np.array([np.inf]), np.array([-10.0]), np.array([10.0]), np.full(2, -np.inf), np.full(2, np.inf))
    cost = Cost(track={"x": 1.0}, effort={"u": e}, effort_exponent=2.0, moves={"u": 0.3})
    ocp = OCP(m, horizon=T, intervals=N, cost=cost, bounds=b)
    res = ocp.solve([0.2], np.zeros((N, 0)), 1.0, [0.5])
    a, G = discrete_lag(T, N, ocp.M)
    dt = T / N
    free = a ** np.arange(1, N + 1) * 0.2
    D = np.eye(N) - np.eye(N, k=-1)  # moves u_k − u_{k−1}, u_{−1} = 0.5
    A = np.vstack([np.sqrt(dt) * G, np.sqrt(dt * e) / s * np.eye(N), np.sqrt(0.3) / s * D])
    rhs = np.r_[np.sqrt(dt) * (1.0 - free), np.zeros(N), np.sqrt(0.3) / s * np.r_[0.5, np.zeros(N - 1)]]
    u = np.linalg.lstsq(A, rhs, rcond=None)[0]
    np.testing.assert_allclose(res.u[:, 0], u, atol=1e-6)
    assert res.objective == pytest.approx(float(np.sum((A @ u - rhs) ** 2)), rel=1e-8)
    assert res.cost_terms["moves"] > 0 and res.cost_terms["effort"] > 0
    again = evaluate_cost(cost, m, dt, res.x[1:, :1], res.u, np.ones((N, 1)), [0.5], np.array([s]))
    assert again["total"] == pytest.approx(res.objective, rel=1e-12)


def stiff_model() -> Model:
    """Two decoupled lags, τ = 10 s and 0.02 s: eigenvalues −0.1 and −50 1/s."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u")
    return Model.from_expressions(
        "stiff", x=x, u=u, d=ca.SX.sym("d", 0), p=ca.SX.sym("p", 0), xdot=ca.vertcat((u - x[0]) / 10.0, (x[0] - x[1]) / 0.02),
        y=x, states=signals(["slow", "fast"]), inputs=signals(["u"], lower=[0.0], upper=[1.0]), disturbances=(),
        outputs=signals(["slow", "fast"]), params=(), p_value=[])


def test_substeps_keep_rk4_stable_on_a_stiff_linear_model():
    m = stiff_model()
    pts = [("start", np.zeros(2), np.zeros(1), np.zeros(0))]
    choice = choose_ocp_substeps(m, 1.0, pts)
    # |λ| h / 0.8 must stay inside RK4's region on the real axis (2.785): M >= 50 / (0.8 · 2.785) = 22.4
    assert choice.substeps == 23 and choice.max_abs_eig == pytest.approx(50.0)
    assert rk4_amplification(-50.0 / 23 / 0.8) <= 1 < rk4_amplification(-50.0 / 22 / 0.8)
    assert "M = 23" in choice.reason
    T, N = 30.0, 30
    cost = Cost(track={"fast": 1.0})
    good = OCP(m, horizon=T, intervals=N, cost=cost, bounds=Bounds.of_model(m), substep_points=pts)
    res = good.solve([0.0, 0.0], np.zeros((N, 0)), 1.0, [0.0])
    assert good.M == 23 and res.status == "Solve_Succeeded"
    np.testing.assert_allclose(res.u[:-3, 0], 1.0, atol=1e-5)
    # the optimum's trajectory is the model's: an accurate simulation of its inputs agrees
    t = np.arange(N + 1) * (T / N)
    exact = simulate(m, t, [0.0, 0.0], np.vstack([res.u, res.u[-1:]]), None, method="cvodes")
    np.testing.assert_allclose(res.x, exact.x, atol=1e-6)
    # M = 1 at Δt = 1 s amplifies the fast mode by R(−50) ≈ 2.4e5 per step: the NLP's "model" is then
    # not the system (the thesis's "N ≥ 2T" was this), and its optimum is a fiction
    bad = OCP(m, horizon=T, intervals=N, cost=cost, bounds=Bounds.of_model(m), substeps=1)
    res_bad = bad.solve([0.0, 0.0], np.zeros((N, 0)), 1.0, [0.0])
    replay = simulate(m, t, [0.0, 0.0], np.vstack([res_bad.u, res_bad.u[-1:]]), None, method="cvodes")
    assert np.max(np.abs(res_bad.x[:, 1] - replay.x[:, 1])) > 0.1


def test_output_path_constraint_holds_at_every_interval():
    """y = 2x <= 1.2 while tracking x -> 1: x climbs at full input to 0.6, then holds there."""
    T, N = 30.0, 60
    m = lag_model(gain=2.0)
    b = Bounds.from_names(m, {"y": (-np.inf, 1.2)})
    ocp = OCP(m, horizon=T, intervals=N, cost=Cost(track={"x": 1.0}), bounds=b)
    assert ocp.n_yc == 1
    res = ocp.solve([0.0], np.zeros((N, 0)), 1.0, [0.0])
    assert res.status == "Solve_Succeeded"
    y = res.y[1:, 1]
    assert y.max() <= 1.2 + 1e-6 and y.max() == pytest.approx(1.2, abs=1e-5)
    assert res.x[-1, 0] == pytest.approx(0.6, abs=1e-5) and res.u[-1, 0] == pytest.approx(0.6, abs=1e-4)
    assert np.all(res.lam_path[-10:] != 0)  # active at the end
    # a start outside the box is admitted: the bound relaxes to the start's value, and says so
    start = ocp.solve([0.8], np.zeros((N, 0)), 1.0, [0.0])
    assert start.status == "Solve_Succeeded" and start.relaxed == ["y upper bound 1.2 -> 1.6"]
    assert start.y[1:, 1].max() <= 1.6 + 1e-6 and res.relaxed == []


def test_warm_start_from_the_solution_converges_at_once():
    T, N = 20.0, 40
    m = lag_model()
    cost = Cost(track={"x": 1.0}, effort={"u": 0.2}, effort_exponent=2.0)
    ocp = OCP(m, horizon=T, intervals=N, cost=cost, bounds=Bounds.of_model(m))
    cold = ocp.solve([0.0], np.zeros((N, 0)), 0.7, [0.0])
    warm = ocp.solve([0.0], np.zeros((N, 0)), 0.7, [0.0], warm_start=cold.warm_start())
    assert warm.warm and warm.status == "Solve_Succeeded" and warm.iterations <= 3 < cold.iterations
    assert warm.objective == pytest.approx(cold.objective, rel=1e-7)
    shifted = cold.warm_start().shifted(ocp)
    assert isinstance(shifted, WarmStart) and shifted.w.shape == cold.w.shape and shifted.lam_g.shape == cold.lam_g.shape
    X, U = ocp.unpack(shifted.w)
    np.testing.assert_allclose(X[:-2, 0], cold.x[1:-1, 0])
    np.testing.assert_allclose(U[:-1, 0], cold.u[1:, 0])


def test_bad_problems_are_config_errors():
    m = lag_model()
    with pytest.raises(ConfigError, match="not outputs"):
        OCP(m, horizon=10, intervals=5, cost=Cost(track={"T_1": 1.0}), bounds=Bounds.of_model(m))
    with pytest.raises(ConfigError, match="lower 2 > upper 1"):
        OCP(m, horizon=10, intervals=5, cost=Cost(track={"x": 1.0}), bounds=Bounds.from_names(m, {"u": (2.0, 3.0)}))


def lq_problem(N, T=20.0, hessian="exact"):
    m = lag_model()
    b = Bounds(np.array([-np.inf]), np.array([np.inf]), np.array([-10.0]), np.array([10.0]), np.full(2, -np.inf), np.full(2, np.inf))
    cost = Cost(track={"x": 1.0}, effort={"u": 0.5}, effort_exponent=2.0, moves={"u": 0.3}, scale={"u": 20.0})
    return OCP(m, horizon=T, intervals=N, cost=cost, bounds=b, hessian=hessian)


def test_gauss_newton_hessian_is_the_exact_one_on_a_linear_quadratic_problem():
    """Linear dynamics, squared tracking and effort: no curvature is dropped, so the matrices agree
    at any point and multipliers, and both solve to the same optimum."""
    N = 12
    ex, gn = lq_problem(N), lq_problem(N, hessian="gauss-newton")
    rng = np.random.default_rng(3)
    w, lam_g = rng.normal(size=ex.n_w), rng.normal(size=ex.n_g)
    P = ex.parameters([0.2], np.zeros((N, 0)), 1.0, [0.5])
    H_ex = np.array(ex._custom["hess_lag"](w, P, 0.7, lam_g))
    H_gn = np.array(gn._custom["hess_lag"](w, P, 0.7, lam_g))
    assert np.abs(H_ex).max() > 0.01
    np.testing.assert_allclose(H_gn, H_ex, rtol=1e-12, atol=1e-14)
    r_ex, r_gn = (o.solve([0.2], np.zeros((N, 0)), 1.0, [0.5]) for o in (ex, gn))
    assert r_gn.status == "Solve_Succeeded" and r_gn.objective == pytest.approx(r_ex.objective, rel=1e-10)
    assert gn.describe()["hessian"] == "gauss-newton"
    lm = lq_problem(N, hessian="limited-memory")
    assert "hess_lag" not in lm._custom and lm.options["hessian_approximation"] == "limited-memory"
    assert lm.solve([0.2], np.zeros((N, 0)), 1.0, [0.5]).objective == pytest.approx(r_ex.objective, rel=1e-7)
    # on a nonlinear model Gauss-Newton drops the constraints' curvature: the matrices differ
    m = nonlinear_model()
    kw = {"horizon": 5.0, "intervals": 5, "cost": Cost(track={"x": 1.0}), "bounds": Bounds.of_model(m)}
    P = OCP(m, **kw).parameters([0.3], np.zeros((5, 0)), 1.0, [0.5])
    w, lam_g = rng.uniform(0.1, 0.9, size=OCP(m, **kw).n_w), rng.normal(size=OCP(m, **kw).n_g)
    H = [np.array(OCP(m, hessian=h, **kw)._custom["hess_lag"](w, P, 1.0, lam_g)) for h in ("exact", "gauss-newton")]
    assert np.abs(H[0] - H[1]).max() > 1e-3 and np.all(np.linalg.eigvalsh(H[1] + np.triu(H[1], 1).T) >= -1e-12)


def nonlinear_model() -> Model:
    """``dx/dt = u·(1 − x) − x²/5``."""
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    return Model.from_expressions(
        "bilinear", x=x, u=u, d=ca.SX.sym("d", 0), p=ca.SX.sym("p", 0), xdot=u * (1 - x) - x**2 / 5, y=x,
        states=signals(["x"]), inputs=signals(["u"], lower=[0.0], upper=[1.0]), disturbances=(),
        outputs=signals(["x"]), params=(), p_value=[])


def test_interpolated_guess_reproduces_the_optimum_and_continues_it():
    """The same mesh reproduces the optimum's point; a finer mesh solved from the coarse optimum
    reaches the fine optimum (the least-squares answer) in fewer iterations than from a simulation;
    a longer horizon's guess simulates on past the source with its last input held."""
    coarse = lq_problem(20)
    r = coarse.solve([0.2], np.zeros((20, 0)), 1.0, [0.5])
    np.testing.assert_allclose(coarse.guess_from(r.t, r.x, r.u), r.w, atol=1e-12)
    fine = lq_problem(80)
    cold = fine.solve([0.2], np.zeros((80, 0)), 1.0, [0.5])
    hot = fine.solve([0.2], np.zeros((80, 0)), 1.0, [0.5], guess=fine.guess_from(r.t, r.x, r.u))
    assert hot.status == cold.status == "Solve_Succeeded"
    assert hot.objective == pytest.approx(cold.objective, rel=1e-9)
    np.testing.assert_allclose(hot.u, cold.u, atol=1e-4)  # to IPOPT's tolerance
    assert hot.iterations < cold.iterations
    X, U = fine.unpack(fine.guess_from(r.t, r.x, r.u))
    np.testing.assert_allclose(U[::4, 0], r.u[:, 0])
    np.testing.assert_allclose(X[::4, 0], r.x[:, 0])
    longer = lq_problem(40, T=40.0)
    X, U = longer.unpack(longer.guess_from(r.t, r.x, r.u))
    np.testing.assert_allclose(X[:21, 0], r.x[:, 0], atol=1e-12)
    np.testing.assert_allclose(U[20:, 0], r.u[-1, 0])
    a, _ = discrete_lag(40.0, 40, longer.M)  # x_{k+1} = a x_k + (1 − a) u past the source
    np.testing.assert_allclose(X[21:, 0], a * X[20:-1, 0] + (1 - a) * r.u[-1, 0], rtol=1e-12)
