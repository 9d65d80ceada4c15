"""The Δu-MPC: condensed prediction against brute force, a known optimum, the slack, the fallback."""

import casadi as ca
import numpy as np
import pytest

from tmscal.closedloop import Cycle, run_closed_loop
from tmscal.control.base import LoopSignals, Observation
from tmscal.control.mpc import MPC, LinearError, condensed
from tmscal.control.objective import Objective
from tmscal.models.discretise import discretise
from tmscal.models.linearise import linearise
from tmscal.models.protocol import Model, Signal
from tmscal.results import SolveResult


def nonlinear_model():
    x, u, d, p = ca.SX.sym("x", 3), ca.SX.sym("u", 2), ca.SX.sym("d", 1), ca.SX.sym("p", 0)
    xdot = ca.vertcat(-x[0] + x[1] * u[0] + d[0], -0.5 * x[1] + u[1] ** 2, 0.1 * x[0] * x[2] - x[2] + u[0])
    y = ca.vertcat(x[0] + 0.3 * u[0], x[1] * x[2], x[2] + d[0])
    return Model.from_expressions(
        "nl", x=x, u=u, d=d, p=p, xdot=xdot, y=y, states=[Signal(f"x{i}") for i in range(3)],
        inputs=[Signal("a"), Signal("b")], disturbances=[Signal("w")], outputs=[Signal(f"y{i}") for i in range(3)],
        params=[], p_value=[])


def double_integrator(u_max=10.0):
    """x1' = x2, x2' = u; y = x1."""
    x, u, d, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 0), ca.SX.sym("p", 0)
    return Model.from_expressions(
        "di", x=x, u=u, d=d, p=p, xdot=ca.vertcat(x[1], u[0]), y=x[0],
        states=(Signal("pos", "m", -100, 100), Signal("vel", "m/s", -100, 100)),
        inputs=(Signal("u", "m/s2", -u_max, u_max),), disturbances=(), outputs=(Signal("pos", "m"),), params=(), p_value=[])


@pytest.mark.parametrize("method", ["zoh", "euler"])
def test_condensed_prediction_matches_brute_force_simulation(method):
    rng = np.random.default_rng(0)
    lin = discretise(linearise(nonlinear_model(), [1, 2, 0.5], [0.3, 0.7], [0.1]), 0.5, method)
    Np, Nc, rows = 7, 3, [0, 2]
    pred = condensed(lin, Np, Nc, rows)
    x0, u_prev = np.array([1.2, 1.5, 0.2]), np.array([0.1, 0.4])
    dU, d = rng.normal(size=(Nc, 2)), rng.normal(size=(Np + 1, 1))
    Y = pred.free(x0, u_prev, d) + pred.G @ dU.ravel()
    x, u, expect = x0.copy(), u_prev.copy(), []
    for j in range(Np):  # each actuator integrates its own increment; no moves from N_c on
        u = u + (dU[j] if j < Nc else 0.0)
        x = lin.step(x, u, d[j])
        expect.append(lin.output(x, u, d[j + 1])[rows])
    np.testing.assert_allclose(Y, np.concatenate(expect), atol=1e-12)


def signals_of(model, references):
    return LoopSignals.of_plant(model, references)


def observe(model, x, k=0, r=0.0, steps=1, u=None):
    y = model.output(x, np.zeros(model.nu) if u is None else u, np.zeros(model.nd))
    return Observation(k, float(k), y, np.zeros(model.nd), np.array([r]), np.zeros((steps, model.nd)),
                       np.full((steps, 1), r), x)


def test_mpc_on_a_double_integrator_reaches_the_batch_least_squares_optimum():
    """Unconstrained, the first move is the least-squares optimum of the batch problem built by hand."""
    m, dt, Np, Nc, w, R = double_integrator(), 0.5, 8, 4, 2.0, 0.3
    mpc = MPC(Objective({"pos": w}), Np, Nc, move_weight=R, estimator="plant", input_scale={"u": (-10.0, 10.0)})
    mpc.reset(m, dt, np.array([0.0]), signals_of(m, ["pos"]))
    x0 = np.array([0.4, -0.2])
    obs = observe(m, x0, r=1.0, steps=Np + 1)
    mpc.start(obs)
    step = mpc.step(obs)
    # batch problem by hand: x_{k+1} = A x_k + B u_k (exact ZOH), u_k = u_{-1} + Σ_{l<=k} Δu_l
    A, B = np.array([[1, dt], [0, 1]]), np.array([dt**2 / 2, dt])
    rows, cols = [], []
    for j in range(Np):  # position after step j+1 as a function of the moves (u_{-1} = 0)
        row = np.zeros(Nc)
        for l in range(Nc):
            # Δu_l acts on u_j for j >= l: position gains Σ_{i=l..j} C A^{j-i} B
            row[l] = sum((np.linalg.matrix_power(A, j - i) @ B)[0] for i in range(l, j + 1))
        rows.append(row)
        cols.append((np.linalg.matrix_power(A, j + 1) @ x0)[0])
    G, free = np.array(rows), np.array(cols)
    s = 20.0  # the MPC's normalisation span: R is per normalised move
    H = w * dt * G.T @ G + R / s**2 * np.eye(Nc)
    dU = np.linalg.solve(H, -w * dt * G.T @ (free - 1.0))
    assert step.result.success and step.result.status == "solved"
    assert step.u[0] == pytest.approx(dU[0], rel=1e-6)


def test_slack_keeps_the_qp_feasible_under_limits_no_input_can_meet():
    """pos <= 0 while the mass sits at 1 m moving away: no input in the box gets it there in time.
    Without the slack the QP is infeasible; with it the solve succeeds and the plan brakes hard."""
    m, dt = double_integrator(u_max=0.1), 0.5
    kw = dict(move_weight=0.01, estimator="plant", limits={"pos": (None, 0.0)})
    soft = MPC(Objective({"pos": 0.0}), 6, 3, **kw)
    soft.reset(m, dt, np.array([0.0]), signals_of(m, ["pos"]))
    obs = observe(m, np.array([1.0, 0.5]), r=0.0, steps=7)
    soft.start(obs)
    step = soft.step(obs)
    assert step.result.success
    assert step.u[0] == pytest.approx(-0.1)  # full braking
    # the same QP with the slack forbidden (upper bound 0) is infeasible: the slack is what saves it
    mqp = soft.mqp_[0]
    mqp.qp = type(mqp.qp)()
    mqp.new_matrices = True
    orig = mqp.qp.solve

    def no_slack(H, f, lb, ub, A, lbA, ubA, new):
        ub = ub.copy()
        ub[-1] = 0.0
        return orig(H, f, lb, ub, A, lbA, ubA, new)

    mqp.qp.solve = no_slack
    assert soft.step(obs).result.status == "infeasible"


def test_seed_style_weighted_errors_and_rate_limits():
    """A weighted error K·(target − y) and a rate bound: the move stops at the rate."""
    m, dt = double_integrator(), 1.0
    err = LinearError("dpos", {"pos": -1.0}, 0.0, gain=-0.5, weight=10.0)  # 0.5·(y − 0)... tracked to 1 below
    mpc = MPC(Objective(), 10, 3, errors=[LinearError("e", {"pos": 1.0}, "pos", 2.0, 10.0), err], move_weight=0.0,
              rate_limits={"u": 0.25}, estimator="plant")
    mpc.reset(m, dt, np.array([0.0]), signals_of(m, ["pos"]))
    obs = observe(m, np.array([0.0, 0.0]), r=5.0, steps=11)
    mpc.start(obs)
    step = mpc.step(obs)
    assert step.result.success and step.u[0] == pytest.approx(0.25)


class FailingAt(MPC):
    """The MPC with its QP forced to fail at the listed samples."""

    def __init__(self, *args, fail_at=(), **kw):
        super().__init__(*args, **kw)
        self.fail_at = fail_at

    def solve(self, index, x0, d, r, u_prev, k):
        if k in self.fail_at:
            return np.zeros((0, 1)), np.inf, SolveResult(False, "forced_failure", 0, 0.0)
        return super().solve(index, x0, d, r, u_prev, k)


def test_a_failed_qp_lets_the_previous_plan_shifted_act_and_is_counted():
    m = double_integrator()
    t = np.arange(12) * 0.5
    cyc = Cycle("c", t, np.zeros((12, 0)), np.ones((12, 1)), ["pos"])
    kw = dict(move_weight=0.5, estimator="plant")
    ref = run_closed_loop(m, MPC(Objective({"pos": 1.0}), 8, 4, **kw), cyc, [0.0, 0.0], [0.0])
    ctrl = FailingAt(Objective({"pos": 1.0}), 8, 4, fail_at=(3, 4), **kw)
    seen = []
    orig = ctrl.fallback

    def spy(obs):
        seen.append((obs.k, ctrl.plan_.k, ctrl.plan_.u.copy()))
        return orig(obs)

    ctrl.fallback = spy
    res = run_closed_loop(m, ctrl, cyc, [0.0, 0.0], [0.0])
    assert res.fallback.tolist() == [k in (3, 4) for k in range(12)]
    assert res.tally.counts["forced_failure"] == 2 and res.tally.n_failed == 2
    assert [f[0] for f in res.tally.failures] == [1.5, 2.0]
    # steps 3 and 4 apply the plan made at step 2, shifted by 1 and 2
    (k3, made3, plan3), (k4, made4, plan4) = seen
    assert made3 == made4 == 2 and plan3 is not None
    assert res.u[3, 0] == pytest.approx(np.clip(plan3[1, 0], -10, 10))
    assert res.u[4, 0] == pytest.approx(np.clip(plan4[2, 0], -10, 10))
    np.testing.assert_allclose(res.u[:3], ref.u[:3])  # identical until the failure


def test_the_tail_rows_are_the_linear_model_at_the_tails_midpoint_with_the_last_input_held():
    from scipy.integrate import solve_ivp

    m = nonlinear_model()
    lin_c = linearise(m, [1, 2, 0.5], [0.3, 0.7], [0.1])
    lin = discretise(lin_c, 0.5, "zoh")
    Np, Nc, rows, tau = 5, 2, [0, 1, 2], 6.0
    pred = condensed(lin, Np, Nc, rows, (lin_c, tau))
    assert pred.n_tail == 1 and pred.G.shape == ((Np + 1) * 3, Nc * 2)
    x0, u_prev, dU, d = np.array([1.1, 1.8, 0.4]), np.array([0.2, 0.6]), np.array([[0.1, -0.2], [0.05, 0.1]]), np.full((Np + 1, 1), 0.3)
    Y = pred.free(x0, u_prev, d) + pred.G @ dU.ravel()
    x, u = x0.copy(), u_prev.copy()
    for j in range(Np):
        u = u + (dU[j] if j < Nc else 0.0)
        x = lin.step(x, u, d[j])
    sol = solve_ivp(lambda t, z: lin_c.rhs(z, u, d[Np]), (0, tau / 2), x, rtol=1e-11, atol=1e-12)  # the tail, input held
    np.testing.assert_allclose(Y[-3:], lin_c.output(sol.y[:, -1], u, d[Np]), atol=1e-7)


def test_the_tail_carries_a_constant_state_disturbance_on_as_its_rate():
    from scipy.integrate import solve_ivp

    lin_c = linearise(nonlinear_model(), [1, 2, 0.5], [0.3, 0.7], [0.1])
    dt, Np, tau = 0.5, 4, 6.0
    lin = discretise(lin_c, dt, "zoh")
    pred = condensed(lin, Np, 2, [0, 1, 2], (lin_c, tau))
    b = np.array([0.02, -0.01, 0.03])  # per sample
    x0, u, d = np.array([1.1, 1.8, 0.4]), np.array([0.2, 0.6]), np.full((Np + 1, 1), 0.3)
    Y = pred.free(x0, u, d) + pred.Mb @ b
    x = x0.copy()
    for _ in range(Np):
        x = lin.step(x, u, d[0]) + b
    np.testing.assert_allclose(Y[(Np - 1) * 3:Np * 3], lin_c.output(x, u, d[0]), atol=1e-9)
    sol = solve_ivp(lambda t, z: lin_c.rhs(z, u, d[0]) + b / dt, (0, tau / 2), x, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(Y[-3:], lin_c.output(sol.y[:, -1], u, d[0]), atol=1e-7)
