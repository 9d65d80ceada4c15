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
