"""Simulation-error refinement on a known thermal network, and the free-run stability check.

The plant: a heated block T_1, a coolant loop T_2 and a radiator T_3, a pump flow m, heater
power Q, ambient T_amb and vehicle speed v:

    dT_1/dt = 0.05 Q + 0.02 (T_2 - T_1)
    dT_2/dt = 0.01 (T_1 - T_2) + 0.004 m (T_3 - T_2)
    dT_3/dt = -0.004 m (T_3 - T_2) - 0.0005 (T_3 - T_amb) v

Measurements carry 0.05 K noise. The starting point is a least-squares fit of central-
difference derivatives on the true support, then biased by ±25 % on purpose (as a poor
derivative fit would be): refinement must recover the coefficients and the free run.
"""

import numpy as np
import pytest

from tmscal.errors import ConfigError
from tmscal.identify.estimate import Case, jacobian_bytes, sample_segments
from tmscal.identify.sindy.refine import check_stability, refine
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.terms import advection, library, polynomial, ram_air
from tmscal.models.protocol import Signal
from tmscal.models.simulate import simulate

VARS = ["T_1", "T_2", "T_3", "m", "Q", "T_amb", "v"]
LIB = library(VARS, polynomial(["T_1", "T_2", "T_3", "Q"], 1), advection(["m"], [("T_3", "T_2")]), ram_air(["T_3"], "T_amb", "v"))
TRUE = {
    ("Q", 0): 0.05, ("T_2", 0): 0.02, ("T_1", 0): -0.02,
    ("T_1", 1): 0.01, ("T_2", 1): -0.01, ("m*(T_3-T_2)", 1): 0.004,
    ("m*(T_3-T_2)", 2): -0.004, ("(T_3-T_amb)*v", 2): -0.0005,
}
NOISE_K = 0.05


def network(coef) -> SindyModel:
    return SindyModel(
        terms=LIB, coef=coef, active=true_coef() != 0,
        states=[Signal(n, "degC") for n in ("T_1", "T_2", "T_3")],
        inputs=[Signal("m", "l/min"), Signal("Q", "kW")],
        disturbances=[Signal("T_amb", "degC"), Signal("v", "km/h")],
    )


def true_coef() -> np.ndarray:
    coef = np.zeros((len(LIB), 3))
    for (term, state), c in TRUE.items():
        coef[LIB.names.index(term), state] = c
    return coef


def make_cases(model, n_cases, seed, n=601):
    rng = np.random.default_rng(seed)
    plant = model.to_model("plant")
    t = np.arange(n, dtype=float)
    cases = []
    for k in range(n_cases):
        held = lambda lo, hi, every: np.repeat(rng.uniform(lo, hi, n // every + 1), every)[:n]  # noqa: E731
        u = np.column_stack([held(2, 10, 60), held(0, 2, 90)])
        d = np.column_stack([np.full(n, rng.uniform(-10, 35)), held(0, 120, 120)])
        sim = simulate(plant, t, rng.uniform(10, 40, 3), u, d)
        assert sim.success
        cases.append(Case(t, sim.x + rng.normal(scale=NOISE_K, size=sim.x.shape), u, d, name=f"case{seed}-{k}"))
    return cases


def derivative_fit(truth: SindyModel, cases) -> np.ndarray:
    """Least squares of central-difference derivatives on the true support, per state."""
    theta, xdot = [], []
    for c in cases:
        theta.append(LIB.evaluate(np.hstack([c.x, c.u, c.d]))[1:-1])
        xdot.append((c.x[2:] - c.x[:-2]) / 2.0)
    theta, xdot = np.vstack(theta), np.vstack(xdot)
    coef = np.zeros_like(truth.coef)
    for j in range(3):
        mask = truth.active[:, j]
        coef[mask, j] = np.linalg.lstsq(theta[:, mask], xdot[:, j], rcond=None)[0]
    return coef


@pytest.fixture(scope="module")
def problem():
    truth = network(true_coef())
    train, test = make_cases(truth, 5, seed=1), make_cases(truth, 4, seed=2)
    fitted = network(derivative_fit(truth, train))
    bias = 1 + 0.25 * np.array([1, -1] * 4)
    return truth, fitted.with_theta(fitted.theta * bias), train, test


def test_refinement_recovers_the_coefficients_and_the_free_run(problem):
    truth, start, train, test = problem
    before = check_stability(start, test)
    res = refine(start, train, segment_samples=91, n_segments=40, seed=0, max_iter=40)
    after = check_stability(res.model, test)
    rel_before = np.abs(start.theta / truth.theta - 1)
    rel_after = np.abs(res.theta_after / truth.theta - 1)
    print(f"free-run test RMSE {before.rmse.mean():.3f} K -> {after.rmse.mean():.3f} K; "
          f"max coefficient error {rel_before.max():.3f} -> {rel_after.max():.4f}; {res.status}, "
          f"{res.iterations} iterations, {res.wall_s:.2f} s, {res.substeps} substeps")
    assert res.success and res.status in ("ftol", "xtol", "gtol", "ftol_xtol")
    assert before.stable and after.stable
    assert before.rmse.mean() > 0.5  # the biased fit drifts by more than half a kelvin
    # against noisy measurements the floor is the 0.05 K noise itself: the true model's free run
    floor = check_stability(truth, test).rmse
    assert after.rmse.mean() < 1.05 * floor.mean() and after.rmse.max() < 1.1 * floor.max()
    assert rel_before.max() == pytest.approx(0.25, abs=0.05)
    assert rel_after.max() < 0.02
    assert res.cost_after < res.cost_before / 100
    assert np.all(res.rmse_after < 0.06) and np.all(res.rmse_before > res.rmse_after * 5)
    assert res.segments.shape == (40, 2) and res.n_dropped == 0
    assert res.jacobian_bytes == jacobian_bytes(40, 91, 3, 8) == 8 * 40 * 90 * 3 * 8
    assert res.theta_names[0] == "T_1:T_1" and res.model.meta["refined"]
    np.testing.assert_array_equal(res.model.active, start.active)


def test_ridge_and_bounds_hold_the_coefficients(problem):
    _, start, train, _ = problem
    theta0 = start.theta
    held = refine(start, train, segment_samples=61, n_segments=20, seed=3, max_iter=20, ridge=1e4)
    free = refine(start, train, segment_samples=61, n_segments=20, seed=3, max_iter=20)
    moved_held = np.abs(held.theta_after / theta0 - 1).max()
    moved_free = np.abs(free.theta_after / theta0 - 1).max()
    assert moved_free > 0.1 and moved_held < 0.2 * moved_free
    lo, hi = np.minimum(0.95 * theta0, 1.05 * theta0), np.maximum(0.95 * theta0, 1.05 * theta0)
    boxed = refine(start, train, segment_samples=61, n_segments=20, seed=3, max_iter=20, bounds=(lo, hi))
    assert np.all(boxed.theta_after >= lo - 1e-12) and np.all(boxed.theta_after <= hi + 1e-12)
    assert boxed.cost_after < boxed.cost_before
    with pytest.raises(ConfigError, match="outside its bounds"):
        refine(start, train, bounds=(1.1 * np.abs(theta0), np.inf))


def test_segments_are_seeded_and_distinct(problem):
    _, _, train, _ = problem
    a = sample_segments(train, 91, 50, seed=0)
    assert np.array_equal(a, sample_segments(train, 91, 50, seed=0))
    assert not np.array_equal(a, sample_segments(train, 91, 50, seed=1))
    assert len({tuple(r) for r in a}) == 50
    assert np.all(a[:, 1] + 91 <= 601) and set(a[:, 0]) <= set(range(5))
    everything = sample_segments(train[:1], 600, 10, seed=0)  # only two starts exist
    assert everything.tolist() == [[0, 0], [0, 1]]
    with pytest.raises(ConfigError):
        sample_segments(train, 700, 5)


def test_stability_check_reports_the_divergent_cases(problem):
    truth, _, _, test = problem
    coef = truth.coef.copy()
    coef[LIB.names.index("T_1"), 0] = +0.05  # self-heating block: exp(0.05 t) leaves the -60..200 degC bounds
    report = check_stability(network(coef), test)
    assert report.diverged == [c.name for c in test] and report.n_diverged == 4 and not report.stable
    assert np.isnan(report.rmse).all()
    assert all(r.status == "diverged" and r.state_diverged == "T_1" for r in report.results)
    ok = check_stability(truth, test)
    assert ok.stable and ok.rmse.max() < 1.2 * NOISE_K
