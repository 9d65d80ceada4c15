"""NMPC on the OCP core: a known optimal trajectory, the warm start, a forced IPOPT failure."""

import casadi as ca
import numpy as np
import pytest

from tmscal.closedloop import Cycle, run_closed_loop
from tmscal.control.base import LoopSignals, Observation
from tmscal.control.nmpc import NMPC
from tmscal.control.objective import Objective
from tmscal.models.protocol import Model, Signal


def double_integrator():
    """pos' = vel, vel' = u: RK4 is exact for it (the solution is a quadratic in t per interval)."""
    x, u, d, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 0), ca.SX.sym("p", 0)
    return Model.from_expressions(
        "di", x=x, u=u, d=d, p=p, xdot=ca.vertcat(x[1], u[0]), y=x[0],
        states=(Signal("pos", "m", -100, 100), Signal("vel", "m/s", -100, 100)),
        inputs=(Signal("u", "m/s2", -10, 10),), disturbances=(), outputs=(Signal("pos", "m"),), params=(), p_value=[])


def batch_optimum(x0, r, N, dt, w, m, s, tail, u_prev=0.0):
    """The LQ optimum, by least squares, of Σ dt·w(pos_{k+1} − r)² + Σ m((u_k − u_{k−1})/s)²
    + tail·w·(pos(τ/2) − r)², the tail's midpoint with the last input held: for the double integrator
    the exponential-Euler tail is exact, pos(τ/2) = pos_N + (τ/2)·vel_N + (τ²/8)·u_{N−1}."""
    A, B = np.array([[1, dt], [0, 1]]), np.array([dt**2 / 2, dt])
    G, V = np.zeros((N, N)), np.zeros(N)  # positions after each interval, and the last velocity, per input
    free = np.zeros(N)
    for k in range(N):
        free[k] = (np.linalg.matrix_power(A, k + 1) @ x0)[0]
        for j in range(k + 1):
            G[k, j] = (np.linalg.matrix_power(A, k - j) @ B)[0]
    V = np.array([(np.linalg.matrix_power(A, N - 1 - j) @ B)[1] for j in range(N)])
    vel_free = (np.linalg.matrix_power(A, N) @ x0)[1]
    mid = G[-1] + tail / 2 * V
    mid[-1] += tail**2 / 8
    mid_free = free[-1] + tail / 2 * vel_free
    Dm = np.eye(N) - np.eye(N, k=-1)  # u_k − u_{k−1}
    rows = np.vstack([np.sqrt(dt * w) * G, np.sqrt(m) / s * Dm, np.sqrt(tail * w) * mid[None, :]])
    rhs = np.r_[np.sqrt(dt * w) * (r - free), np.sqrt(m) / s * np.r_[u_prev, np.zeros(N - 1)], np.sqrt(tail * w) * (r - mid_free)]
    return np.linalg.lstsq(rows, rhs, rcond=None)[0]


def setup(ctrl, m, x0, r, steps):
    ctrl.reset(m, 0.5, np.array([0.0]), LoopSignals.of_plant(m, ["pos"]))
    obs = Observation(0, 0.0, m.output(x0, [0.0], []), np.zeros(0), np.array([r]), np.zeros((steps, 0)),
                      np.full((steps, 1), r), np.asarray(x0, float))
    ctrl.start(obs)
    return obs


@pytest.mark.parametrize("tail", [0.0, 3.0])
def test_nmpc_plan_is_the_known_optimal_trajectory(tail):
    m, N, dt = double_integrator(), 12, 0.5
    ctrl = NMPC(Objective({"pos": 2.0}), horizon_s=N * dt, intervals=N, move_weight=0.5, terminal_s=tail,
                estimator="plant", jit=False, ipopt={"tol": 1e-10})
    x0 = np.array([0.3, -0.4])
    obs = setup(ctrl, m, x0, 1.0, N + 1)
    step = ctrl.step(obs)
    assert step.result.status == "Solve_Succeeded"
    expect = batch_optimum(x0, 1.0, N, dt, 2.0, 0.5, 20.0, tail)
    np.testing.assert_allclose(ctrl.plan_.u[:, 0], expect, atol=1e-5)
    assert step.u[0] == pytest.approx(expect[0], abs=1e-5)


def test_warm_start_is_shifted_rolled_out_and_saves_iterations():
    m, N, dt = double_integrator(), 20, 0.5
    ctrl = NMPC(Objective({"pos": 2.0}), horizon_s=N * dt, intervals=N, move_weight=0.5, estimator="plant", jit=False)
    x0 = np.array([0.0, 0.0])
    obs = setup(ctrl, m, x0, 1.0, N + 1)
    first = ctrl.step(obs)
    u0 = first.u.copy()
    ctrl.applied(u0, obs)
    A, B = np.array([[1, dt], [0, 1]]), np.array([dt**2 / 2, dt])
    x1 = A @ x0 + B * u0[0]
    ocp = ctrl.ocps_[0]
    ws, _ = ctrl.warm_[0]
    rolled = ctrl._rolled(0, ws.shifted(ocp, 1), x1, np.zeros((N, 0)))
    X, U = ocp.unpack(rolled.w)
    np.testing.assert_allclose(X[0], x1)
    np.testing.assert_allclose(X[1:], np.array([A @ X[k] + B * U[k, 0] for k in range(N)]), atol=1e-12)  # continuity holds
    np.testing.assert_allclose(U[:-1], ocp.unpack(ws.w)[1][1:])  # the inputs moved one interval earlier
    obs1 = Observation(1, dt, m.output(x1, u0, []), np.zeros(0), np.array([1.0]), np.zeros((N + 1, 0)),
                       np.ones((N + 1, 1)), x1)
    second = ctrl.step(obs1)
    assert first.result.status == second.result.status == "Solve_Succeeded"
    assert second.result.iterations < first.result.iterations
    # the warm start changes the path, not the answer: a cold solve of the second problem agrees
    cold = NMPC(Objective({"pos": 2.0}), horizon_s=N * dt, intervals=N, move_weight=0.5, estimator="plant", jit=False)
    cold.reset(m, dt, u0, LoopSignals.of_plant(m, ["pos"]))
    cold.start(obs1)
    assert cold.step(obs1).u[0] == pytest.approx(second.u[0], abs=1e-4)


class IpoptFailsAt(NMPC):
    """IPOPT given no iterations (and an unreachable tolerance) at the listed samples: a genuine Maximum_Iterations_Exceeded."""

    def __init__(self, *args, fail_at=(), **kw):
        super().__init__(*args, **kw)
        self.fail_at = fail_at

    def solve(self, index, x0, d, r, u_prev, k):
        ocp = self.ocps_[index]
        if k in self.fail_at:
            keep, ocp.warm_options = ocp.warm_options, {**ocp.warm_options, "max_iter": 0, "tol": 1e-14, "acceptable_tol": 1e-14}
            ocp._solvers.pop(True, None)
            try:
                return super().solve(index, x0, d, r, u_prev, k)
            finally:
                ocp.warm_options = keep
                ocp._solvers.pop(True, None)
        return super().solve(index, x0, d, r, u_prev, k)


def test_a_failed_ipopt_solve_lets_the_shifted_plan_act_and_the_loop_goes_on():
    m, dt = double_integrator(), 0.5
    t = np.arange(10) * dt
    cyc = Cycle("c", t, np.zeros((10, 0)), np.ones((10, 1)), ["pos"])
    ctrl = IpoptFailsAt(Objective({"pos": 2.0}), horizon_s=5.0, intervals=10, move_weight=0.5, estimator="plant",
                        jit=False, fail_at=(4,))
    res = run_closed_loop(m, ctrl, cyc, [0.0, 0.0], [0.0])
    assert res.status == "ok" and len(res.t) == 10
    assert res.fallback.tolist() == [k == 4 for k in range(10)]
    assert res.tally.counts["Maximum_Iterations_Exceeded"] == 1 and res.tally.failures == [(2.0, "Maximum_Iterations_Exceeded")]
    assert res.tally.counts["Solve_Succeeded"] == 9
    assert ctrl.info()["mode_solves"]["di"] == {"Solve_Succeeded": 9, "Maximum_Iterations_Exceeded": 1}


def cubic_lag(a=0.2, b=0.05):
    """x' = −a·x − b·x³ + u, y = x (and a disturbance d that only the output sees, y_d = d): ∂f/∂x = −a − 3b·x²
    depends on the state, so a tail linearised at the start differs from one where the plan ends."""
    x, u, d, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("d", 1), ca.SX.sym("p", 0)
    return Model.from_expressions(
        "cubic", x=x, u=u, d=d, p=p, xdot=-a * x[0] - b * x[0] ** 3 + u[0], y=ca.vertcat(x[0], d[0]),
        states=(Signal("x", "1", -50, 50),), inputs=(Signal("u", "1", -20, 20),), disturbances=(Signal("d", "1"),),
        outputs=(Signal("x", "1"), Signal("y_d", "1")), params=(), p_value=[])


def phi_by_hand(J, tau):
    """∫_0^{τ/2} e^{Js} ds of a scalar J."""
    return (np.exp(J * tau / 2) - 1) / J


def test_tail_relinearised_where_the_plan_ends_against_the_hand_computed_phi():
    from tmscal.control.ocp import OCP, Bounds, Cost

    a, b, tau, N, dt = 0.2, 0.05, 40.0, 8, 0.5
    m = cubic_lag(a, b)
    ocp = OCP(m, horizon=N * dt, intervals=N, cost=Cost(track={"x": 1.0}, terminal_s=tau), bounds=Bounds.of_model(m),
              substep_points=[("start", np.array([0.0]), np.array([0.0]), np.array([0.0]))])
    assert ocp.tail_phi[0, 0] == pytest.approx(phi_by_hand(-a, tau), rel=1e-10)  # built at x = 0
    for x in (1.0, 2.5):
        tail = ocp.tail_parameters(np.array([x]), np.array([0.3]), np.array([0.7]))
        assert tail[0] == pytest.approx(phi_by_hand(-a - 3 * b * x**2, tau), rel=1e-10)
        assert tail[1] == 0.7
    # the NLP prices the tail with the Φ it is given, not the one it was built with
    tail = ocp.tail_parameters(np.array([2.5]), np.array([0.0]), np.array([0.0]))
    res = ocp.solve([3.0], np.zeros((N, 1)), np.full((N, 1), 1.0), [0.0], tail=tail)
    assert res.status == "Solve_Succeeded"
    xN, uN = res.x[-1, 0], res.u[-1, 0]
    x_mid = xN + tail[0] * (-a * xN - b * xN**3 + uN)
    assert res.cost_terms["terminal"] == pytest.approx(tau * (x_mid - 1.0) ** 2, rel=1e-9)
    assert float(ocp._f_fn(res.w, ocp.parameters([3.0], np.zeros((N, 1)), np.full((N, 1), 1.0), [0.0], tail))) * ocp.T \
        == pytest.approx(res.objective, rel=1e-8)
    default = ocp.solve([3.0], np.zeros((N, 1)), np.full((N, 1), 1.0), [0.0])
    assert abs(default.objective - res.objective) > 1e-3 * res.objective  # a different Φ, a different problem


def test_nmpc_passes_the_tail_linearised_at_its_plan_end_with_the_previewed_disturbance():
    a, b, tau, N, dt = 0.2, 0.05, 40.0, 8, 0.5
    m = cubic_lag(a, b)
    x0 = 1.5
    u_eq = a * x0 + b * x0**3  # the held previous input keeps x0: the first solve's guess ends where it starts
    ctrl = NMPC(Objective({"x": 1.0}), horizon_s=N * dt, intervals=N, move_weight=0.5, terminal_s=tau,
                tail_relinearise=True, tail_disturbance="rms", estimator="plant", jit=False)
    ctrl.reset(m, dt, np.array([u_eq]), LoopSignals.of_plant(m, ["x"]))
    d_prev = np.linspace(-1.0, 2.0, N + 1)[:, None]
    obs = Observation(0, 0.0, m.output([x0], [u_eq], [d_prev[0, 0]]), d_prev[0], np.array([1.0]), d_prev,
                      np.ones((N + 1, 1)), np.array([x0]))
    ctrl.start(obs)
    assert ctrl.step(obs).result.status == "Solve_Succeeded"
    phi, d_tail = ctrl.tail_[0]
    assert phi == pytest.approx(phi_by_hand(-a - 3 * b * x0**2, tau), rel=1e-9)
    assert d_tail == pytest.approx(np.sqrt(np.mean(d_prev[:N, 0] ** 2)), rel=1e-12)  # the horizon's rms, sign of its mean
    assert ctrl.info()["tail_failed"] == 0


def test_blas_threads_cover_scipys_own_openblas_loaded_later():
    """`validate` runs recipes under `blas_threads()`; SciPy's linear algebra (the NMPC tail's expm)
    brings a second OpenBLAS that a limit set before it loads does not cover (run in a fresh
    interpreter, where nothing has loaded scipy.linalg yet)."""
    import os
    import subprocess
    import sys

    code = ("import sys; from tmscal.cli.common import blas_threads; assert 'scipy.linalg' not in sys.modules\n"
            "with blas_threads():\n"
            "    import scipy.linalg; from threadpoolctl import threadpool_info\n"
            "    print(sorted({i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas'}))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "", "TMSCAL_BLAS_THREADS": "1"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[1]"
