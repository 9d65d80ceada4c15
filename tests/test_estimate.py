"""The generic output-error estimator on a grey-box model with an unmeasured state.

The plant: a heated node T_1 (measured, heater power Q) coupled to a hidden node T_2 that
loses heat to the ambient T_amb::

    dT_1/dt = a·Q − k·(T_1 − T_2)
    dT_2/dt = 0.5·k·(T_1 − T_2) − l·(T_2 − T_amb)

with p = (a, k, l) = (0.05, 0.02, 0.01); only y = T_1 is measured. Each segment's T_2 start
is estimated (``free_x0``) from a wrong guess (T_2 = T_1).
"""

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import least_squares

from tmscal.errors import ConfigError
from tmscal.identify.estimate import Case, estimate
from tmscal.models.protocol import Model, signals
from tmscal.models.simulate import simulate

TRUE = np.array([0.05, 0.02, 0.01])


def plant() -> Model:
    x, u, d, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 1), ca.SX.sym("p", 3)
    xdot = ca.vertcat(p[0] * u[0] - p[1] * (x[0] - x[1]), 0.5 * p[1] * (x[0] - x[1]) - p[2] * (x[1] - d[0]))
    return Model.from_expressions(
        "two_node", x=x, u=u, d=d, p=p, xdot=xdot, y=x[0],
        states=signals(["T_1", "T_2"], ["degC", "degC"]), inputs=signals(["Q"], ["kW"]),
        disturbances=signals(["T_amb"], ["degC"]), outputs=signals(["y"], ["degC"]),
        params=signals(["a", "k", "l"]), p_value=TRUE,
    )


def cases(noise: float, seed: int = 0, n_cases: int = 3, n: int = 800) -> list[Case]:
    rng = np.random.default_rng(seed)
    m = plant()
    t = np.arange(n, dtype=float)
    out = []
    for i in range(n_cases):
        Q = np.repeat(rng.uniform(0, 40, n // 50 + 1), 50)[:n, None]
        Ta = np.full((n, 1), rng.uniform(0, 30))
        sim = simulate(m, t, [Ta[0, 0] + 5, Ta[0, 0]], Q, Ta)
        y = sim.y + rng.normal(scale=noise, size=sim.y.shape)
        guess = np.column_stack([y[:, 0], y[:, 0]])  # T_2 not measured: guessed as T_1
        out.append(Case(t, guess, Q, Ta, f"case{i}", y=y))
    return out


def test_recovers_the_parameters_and_the_hidden_initial_states_without_noise():
    res = estimate(plant(), TRUE * [1.3, 0.7, 1.4], cases(0.0), outputs=["y"], free_x0=["T_2"],
                   segment_samples=200, n_segments=12, max_iter=100)
    assert res.success, res.message
    np.testing.assert_allclose(res.p, TRUE, rtol=1e-4)
    assert res.cost_after < 1e-10 < res.cost_before
    assert res.channels == ["y"] and res.names == ["a", "k", "l"] and res.free_x0 == [1]
    assert res.jacobian.shape == (12 * 199, 3 + 12)


def test_intervals_cover_the_truth_and_match_a_direct_least_squares_fit():
    data = cases(0.2, seed=1)
    res = estimate(plant(), TRUE * 1.2, data, outputs=["y"], free_x0=["T_2"], segment_samples=200, n_segments=12,
                   max_iter=100)
    ci = res.ci95()
    assert np.all(np.abs(res.p - TRUE) < 2.5 * ci), (res.p, ci)
    assert np.all(ci < 0.1 * TRUE)
    # the same problem through scipy alone: simulate each segment, finite-difference Jacobian
    m, L = plant(), res.segment_samples

    def resid(q):
        r = []
        for i, (c, s) in enumerate(res.segments):
            case = data[c]
            sim = simulate(m, case.t[s:s + L], [case.x[s, 0], q[3 + i]], case.u[s:s + L], case.d[s:s + L], q[:3],
                           method="rk4", substeps=res.substeps)
            r.append((sim.y[1:, 0] - case.y[s + 1:s + L, 0]) / res.scale[0])
        return np.concatenate(r)

    q0 = np.concatenate([res.p, res.x0[:, 1]])
    direct = least_squares(resid, q0, method="trf", x_scale="jac")
    np.testing.assert_allclose(direct.x[:3], res.p, rtol=1e-4)
    J = direct.jac
    cov = float(direct.fun @ direct.fun) / (J.shape[0] - J.shape[1]) * np.linalg.inv(J.T @ J)[:3, :3]
    np.testing.assert_allclose(res.covariance(), cov, rtol=0.02)


def test_bounds_hold_and_bad_settings_are_named():
    data = cases(0.0, n_cases=1, n=300)
    res = estimate(plant(), [0.05, 0.02, 0.02], data, ([0.0, 0.0, 0.015], [1.0, 1.0, 1.0]), outputs=["y"],
                   free_x0=["T_2"], segment_samples=100, n_segments=4)
    assert res.p[2] == pytest.approx(0.015)
    with pytest.raises(ConfigError, match="no case has 400 samples for one segment \\(the longest has 300\\)"):
        estimate(plant(), TRUE, data, outputs=["y"], segment_samples=400)
    with pytest.raises(ConfigError, match="'z' is not an output"):
        estimate(plant(), TRUE, data, outputs=["z"])
    with pytest.raises(ConfigError, match="p0 has 2 entries, model 'two_node' has 3 parameters"):
        estimate(plant(), TRUE[:2], data, outputs=["y"])
