"""The closed loop's bookkeeping against a hand-computed case, and surviving controller failures."""

import casadi as ca
import numpy as np
import pytest

from tmscal.closedloop import Cycle, run_closed_loop
from tmscal.control.base import ControlStep, Controller
from tmscal.models.protocol import Model, Signal
from tmscal.results import SolveResult


def integrator_plant(lower=-10.0, upper=10.0):
    """dx/dt = u: RK4 with a held input is exact, so x_{k+1} = x_k + dt * u_k."""
    x, u, d, p = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("d", 1), ca.SX.sym("p", 0)
    return Model.from_expressions(
        "integrator", x=x, u=u, d=d, p=p, xdot=u, y=x,
        states=(Signal("x", "1", lower, upper),), inputs=(Signal("u", "1", -1.0, 1.0),),
        disturbances=(Signal("d", "1"),), outputs=(Signal("x", "1"),), params=(), p_value=[],
    )


class Proportional(Controller):
    """u = r - y; fails (status 'Infeasible_Problem_Detected') at the listed samples, raises at others."""

    name = "p"

    def __init__(self, fail_at=(), raise_at=()):
        self.fail_at = fail_at
        self.raise_at = raise_at

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        self.k_ = 0

    def step(self, obs):
        k, self.k_ = self.k_, self.k_ + 1
        r, y = obs.r, obs.y
        if k in self.raise_at:
            raise RuntimeError("solver crashed")
        ok = k not in self.fail_at
        return ControlStep(np.array([r[0] - y[0]]), SolveResult(ok, "Solve_Succeeded" if ok else "Infeasible_Problem_Detected", 3, 0.0))


def cycle(n, dt=0.5, r=1.0):
    t = np.arange(n) * dt
    return Cycle("c", t, np.zeros((n, 1)), np.full((n, 1), r), ["x"])


def test_bookkeeping_matches_hand_computation():
    res = run_closed_loop(integrator_plant(), Proportional(), cycle(4), [0.0], [0.0])
    # x_{k+1} = x_k + 0.5 (1 - x_k): 0, 0.5, 0.75, 0.875; u_k = 1 - x_k, clipped to [-1, 1]
    np.testing.assert_allclose(res.x[:, 0], [0.0, 0.5, 0.75, 0.875], atol=1e-12)
    np.testing.assert_allclose(res.u[:, 0], [1.0, 0.5, 0.25, 0.125], atol=1e-12)
    np.testing.assert_allclose(res.y, res.x)
    assert res.status == "ok" and res.tally.counts == {"Solve_Succeeded": 4} and not res.fallback.any()


def test_failures_fall_back_are_counted_and_the_loop_survives():
    res = run_closed_loop(integrator_plant(), Proportional(fail_at=(2,), raise_at=(3,)), cycle(5), [0.0], [0.0])
    # k=2 fails: hold u_1 = 0.5 -> x_3 = 0.75 + 0.25 = 1.0; k=3 raises: hold 0.5 again -> x_4 = 1.25
    np.testing.assert_allclose(res.x[:, 0], [0.0, 0.5, 0.75, 1.0, 1.25], atol=1e-12)
    np.testing.assert_allclose(res.u[:, 0], [1.0, 0.5, 0.5, 0.5, -0.25], atol=1e-12)
    assert res.fallback.tolist() == [False, False, True, True, False]
    assert res.tally.n_failed == 2
    assert res.tally.counts["Infeasible_Problem_Detected"] == 1
    assert res.tally.counts["exception:RuntimeError"] == 1
    assert [t for t, _ in res.tally.failures] == [1.0, 1.5]
    assert res.results[3].message == "solver crashed"


def test_inputs_are_saturated_to_plant_bounds():
    res = run_closed_loop(integrator_plant(), Proportional(), cycle(3, dt=1.0, r=5.0), [0.0], [0.0])
    np.testing.assert_allclose(res.u[:, 0], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(res.x[:, 0], [0.0, 1.0, 2.0], atol=1e-12)


def test_plant_leaving_bounds_stops_the_loop():
    res = run_closed_loop(integrator_plant(upper=1.2), Proportional(), cycle(10, dt=1.0, r=5.0), [0.0], [0.0])
    assert res.status == "diverged"
    assert "left its bounds at t = 2 s" in res.message
    assert len(res.t) == 2


def test_measurement_noise_is_seeded():
    a = run_closed_loop(integrator_plant(), Proportional(), cycle(20), [0.0], [0.0], noise_std=[0.1], seed=4)
    b = run_closed_loop(integrator_plant(), Proportional(), cycle(20), [0.0], [0.0], noise_std=[0.1], seed=4)
    np.testing.assert_array_equal(a.y, b.y)
    assert np.std(a.y[:, 0] - a.x[:, 0]) == pytest.approx(0.1, rel=0.5)


class Recorder(Controller):
    """Holds its input; keeps what it was shown."""

    name = "rec"

    def __init__(self, preview, steps, plant_state=False):
        self.preview, self.preview_steps, self.needs_plant_state = preview, steps, plant_state

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        self.seen = []

    def step(self, obs):
        self.seen.append(obs)
        return ControlStep(self.u_last_.copy(), SolveResult(True, "ok"))


@pytest.mark.parametrize("ahead", [True, False])
def test_preview_rows_are_the_cycle_ahead_or_the_present_held(ahead):
    n = 6
    t = np.arange(n) * 1.0
    d = np.arange(n, dtype=float)[:, None] * 10.0
    r = np.arange(n, dtype=float)[:, None]
    rec = Recorder(ahead, 4)
    run_closed_loop(integrator_plant(), rec, Cycle("c", t, d, r, ["x"]), [0.0], [0.0])
    for obs in rec.seen:
        k = obs.k
        rows = np.minimum(np.arange(k, k + 4), n - 1) if ahead else np.full(4, k)  # past the end: the last sample held
        np.testing.assert_array_equal(obs.d_preview[:, 0], d[rows, 0])
        np.testing.assert_array_equal(obs.r_preview[:, 0], r[rows, 0])
        assert obs.d[0] == d[k, 0] and obs.x_plant is None


def test_only_a_controller_that_declares_it_sees_the_plant_state():
    rec = Recorder(False, 1, plant_state=True)
    res = run_closed_loop(integrator_plant(), Proportional(), cycle(3), [0.0], [0.0])
    run_closed_loop(integrator_plant(), rec, cycle(3), [0.2], [0.0])
    assert [float(o.x_plant[0]) for o in rec.seen] == [0.2, 0.2, 0.2] and res.status == "ok"


def lagged_heater(tau=2.0):
    """T' = 0.05 (z − T) with an actuator z: τ z' = u − z; only T is measured."""
    x, u, d, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 0), ca.SX.sym("p", 0)
    xdot = ca.vertcat(0.05 * (x[1] - x[0]), (u[0] - x[1]) / tau)
    return Model.from_expressions(
        "heater", x=x, u=u, d=d, p=p, xdot=xdot, y=x[0], states=(Signal("T", "degC", -50, 200), Signal("z_act", "1", -10, 10)),
        inputs=(Signal("u", "1", 0, 10),), disturbances=(), outputs=(Signal("T", "degC"),), params=(), p_value=[])


def test_actuator_state_is_integrated_from_the_inputs_applied():
    from tmscal.control.base import LoopSignals, Observation
    from tmscal.control.estimate import StateEstimator

    m, dt, tau = lagged_heater(), 1.0, 2.0
    est = StateEstimator(m, dt, LoopSignals.of_plant(m, []), "measured")
    obs = lambda k, T: Observation(k, float(k), np.array([T]), np.zeros(0), np.zeros(0), np.zeros((1, 0)), np.zeros((1, 0)))  # noqa: E731
    x = est.reset(obs(0, 20.0), np.array([3.0]))
    assert x.tolist() == pytest.approx([20.0, 3.0])  # unmeasured: at its equilibrium with the first input
    from tmscal.models.simulate import rk4_amplification

    M = est.substeps
    R = float(rk4_amplification(-dt / tau / M)) ** M  # the model's RK4 of the lag: z moves to u by this factor per sample
    z, exact, applied = 3.0, 3.0, [5.0, 5.0, 0.0, 8.0, 8.0, 8.0]
    for k, u in enumerate(applied):
        est.predict(np.array([u]), obs(k, 20.0))
        z, exact = u + (z - u) * R, u + (exact - u) * np.exp(-dt / tau)
        xh = est.update(obs(k + 1, 21.0), np.array([u]))
        assert xh[0] == 21.0  # the measured state is the measurement
        assert xh[1] == pytest.approx(z, abs=1e-12)  # the applied inputs, integrated
        assert xh[1] == pytest.approx(exact, abs=2e-3)


def test_ekf_filters_noisy_temperatures():
    from tmscal.control.base import LoopSignals, Observation
    from tmscal.control.estimate import StateEstimator
    from tmscal.models.simulate import step_function

    m, dt = lagged_heater(), 1.0
    rng = np.random.default_rng(3)
    est = StateEstimator(m, dt, LoopSignals.of_plant(m, []), "ekf", process_std={"T": 0.01, "z_act": 0.01},
                         measurement_std={"T": 0.5})
    F = step_function(m, dt, 4)
    x = np.array([20.0, 4.0])
    obs = lambda k, y: Observation(k, float(k), np.array([y]), np.zeros(0), np.zeros(0), np.zeros((1, 0)), np.zeros((1, 0)))  # noqa: E731
    est.reset(obs(0, x[0] + 0.5 * rng.standard_normal()), np.array([4.0]))
    errs, raw = [], []
    for k in range(300):
        u = np.array([4.0 + 2.0 * np.sin(k / 30)])
        est.predict(u, obs(k, 0.0))
        x = np.asarray(F(x, u, [], [])).ravel()
        y = x[0] + 0.5 * rng.standard_normal()
        xh = est.update(obs(k + 1, y), u)
        if k > 50:
            errs.append(xh[0] - x[0])
            raw.append(y - x[0])
    assert np.std(raw) == pytest.approx(0.5, rel=0.15)
    assert np.std(errs) < 0.25 * np.std(raw)
