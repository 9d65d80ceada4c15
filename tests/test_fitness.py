"""Fitness of actuator settings against closed forms on two first-order lags (tests/_loops.py)."""

import numpy as np
import pytest

from tests._loops import B, C, K, T1, T2, lag_integral, two_lag_loop
from tmscal.calibrate.fitness import (
    CLASS_BETWEEN, CLASS_OFF, CLASS_ON, FitnessProblem, FitnessSpec, LoopSpec, evaluate_condition, fitness_grid,
    best_candidate, fitness_values,
)
from tmscal.calibrate.trim import Trim

VALVE, HEATER = (0.05, 0.95), (0.0, 4.0)
DW = 1.5


def problem(levels=9, dt=0.25, eta=1.0):
    loop = LoopSpec(output="y", fast="valve", slow="heater", fast_limits=VALVE, slow_limits=HEATER,
                    condition=("w",), steps=(DW,), slow_levels=levels)
    return FitnessProblem(two_lag_loop(), loop, FitnessSpec(tau=30.0, eta=eta, dt=dt))


def hand(w, sp, levels, eta=1.0, tau=30.0):
    """Closed forms: valve trimmed to u_v = (sp - c u_h - k w) / b; a step of size A through lag T
    weighs A·g(T), with g = lag_integral."""
    H = 10 * tau
    g1, g2 = lag_integral(T1, tau, H), lag_integral(T2, tau, H)
    uv = (sp - C * levels - K * w) / B
    I_up = B * (VALVE[1] - uv) * g1 + C * (HEATER[1] - levels) * g2
    I_um = B * (uv - VALVE[0]) * g1 + C * (levels - HEATER[0]) * g2
    I_d = K * DW * g2
    F_r = np.minimum(I_up, I_um)
    F_d = np.minimum(I_um / I_d, I_up / I_d)
    return uv, I_up, I_um, I_d, F_r, F_d, F_r * F_d**eta


@pytest.mark.parametrize("w, sp", [(10.0, 60.0), (20.0, 70.0), (5.0, 40.0)])
def test_fitness_matches_closed_form(w, sp):
    pr = problem()
    res = evaluate_condition(pr, [w], sp)
    uv, I_up, I_um, I_d, F_r, F_d, F = hand(w, sp, res.slow)
    ok = (uv >= VALVE[0]) & (uv <= VALVE[1])
    np.testing.assert_array_equal(res.feasible, ok)
    np.testing.assert_allclose(res.fast[ok], uv[ok], atol=1e-9)
    # trapezoid at dt = 0.25 s on a 300 s horizon: relative error ~1e-5
    np.testing.assert_allclose(res.I_u_plus[ok], I_up[ok], rtol=2e-4)
    np.testing.assert_allclose(res.I_u_minus[ok], I_um[ok], rtol=2e-4)
    np.testing.assert_allclose(res.I_d_plus[ok], I_d, rtol=2e-4)
    np.testing.assert_allclose(res.I_d_minus[ok], I_d, rtol=2e-4)
    np.testing.assert_allclose(res.F_r[ok], F_r[ok], rtol=3e-4)
    np.testing.assert_allclose(res.F_d[ok], F_d[ok], rtol=3e-4)
    np.testing.assert_allclose(res.F[ok], F[ok], rtol=5e-4)
    assert res.best == int(np.argmax(np.where(ok, F, -np.inf)))


def test_optimum_balances_up_and_down_authority():
    """F = min(I+, I-)² / I_d peaks where I+ = I-: the heater level u_h* solving it in closed form."""
    w, sp = 10.0, 60.0
    res = evaluate_condition(problem(levels=41, dt=0.5), [w], sp)
    _, I_up, I_um, _, _, _, _ = hand(w, sp, res.slow)
    star = np.argmin(np.abs(I_up - I_um))
    assert res.best in (star - 1, star, star + 1) and res.optimal_class == CLASS_BETWEEN


def test_classes_at_the_ends_and_without_feasible_candidates():
    pr = problem()
    # w = 35: the valve must be near its low limit even with the heater off -> heater off is best
    assert evaluate_condition(pr, [30.0], 80.0).optimal_class == CLASS_OFF
    # w = 0, sp high: heater fully on is the only way to keep the valve off its upper limit
    assert evaluate_condition(pr, [0.0], 70.0).optimal_class == CLASS_ON
    hot = evaluate_condition(pr, [40.0], 10.0)  # even valve at 0.05 with no heat leaves y above sp
    cold = evaluate_condition(pr, [0.0], 200.0)
    assert hot.best == -1 and hot.side == "below" and hot.optimal_class == CLASS_OFF
    assert cold.best == -1 and cold.side == "above" and cold.optimal_class == CLASS_ON


def test_fitness_values_edge_cases():
    F_r, F_d, F = fitness_values(np.array([2.0, -1.0]), np.array([1.0, 3.0]), np.array([0.5, 0.0]), np.array([0.0, 1.0]), 1.0)
    np.testing.assert_allclose(F_r, [1.0, 0.0])
    np.testing.assert_allclose(F_d, [2.0, 0.0])  # a disturbance that cannot push imposes nothing
    np.testing.assert_allclose(F, [2.0, 0.0])


def test_no_disturbance_can_push_is_the_best_candidate_not_a_dropped_one():
    # candidate 1: neither disturbance direction moves the output away (both integrals <= 0)
    I_up, I_um = np.array([2.0, 1.0, 3.0, np.nan]), np.array([1.0, 2.0, 0.5, 1.0])
    I_dp, I_dm = np.array([0.5, 0.0, -0.1, 1.0]), np.array([1.0, -0.2, -0.3, 1.0])
    F_r, F_d, F = fitness_values(I_up, I_um, I_dp, I_dm, 1.0)
    np.testing.assert_allclose(F_r[:3], [1.0, 1.0, 0.5])
    assert np.isposinf(F_d[1]) and np.isposinf(F[1]) and np.isposinf(F[2])
    assert np.isnan(F[3])  # a NaN integral stays NaN (not a candidate)
    assert best_candidate(F, F_r) == 1  # the infinite ones ranked by F_r
    assert best_candidate(np.array([1.0, np.nan, 3.0]), np.ones(3)) == 2
    assert best_candidate(np.full(2, np.nan), np.ones(2)) == -1


def test_trim_reports_sides_and_bisects():
    m = two_lag_loop()
    trim = Trim(m, "y", "valve", VALVE)
    ok = trim.solve([0.5, 1.0], [10.0], [50.0], [0.0, 0.0])
    assert ok.status == "ok" and ok.u[0] == pytest.approx((50 - 10 - 20) / 40, abs=1e-10)
    high = trim.solve([0.5, 1.0], [10.0], [100.0], [0.0, 0.0])
    assert high.status == "infeasible" and high.side == "above" and high.u[0] == VALVE[1]
    assert high.y[0] == pytest.approx(B * VALVE[1] + C + 2 * K * 5, abs=1e-8)


def test_grid_is_the_same_in_any_chunking():
    pr = problem(dt=1.0)
    rng = np.random.default_rng(3)
    cond = rng.uniform(0, 30, size=(7, 1))
    sp = rng.uniform(40, 80, size=7)
    a, b = fitness_grid(pr, cond, sp, chunk=2), fitness_grid(pr, cond, sp, chunk=7)
    np.testing.assert_array_equal(np.array([r.F for r in a.results]), np.array([r.F for r in b.results]))
    np.testing.assert_array_equal(a.classes, b.classes)


def test_fitness_grid_on_a_local_dask_cluster_equals_serial():
    from tmscal.parallel import Executor

    pr = problem(dt=1.0)
    rng = np.random.default_rng(5)
    cond, sp = rng.uniform(0, 30, size=(6, 1)), rng.uniform(40, 80, size=6)
    serial = fitness_grid(pr, cond, sp, chunk=2)
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=":0") as cluster, \
            Executor(scheduler=cluster.scheduler_address) as ex:
        dask = fitness_grid(pr, cond, sp, executor=ex, chunk=2)
    for a, b in zip(serial.results, dask.results):
        np.testing.assert_array_equal(a.F, b.F)
        np.testing.assert_array_equal(a.fast, b.fast)
        assert a.best == b.best
