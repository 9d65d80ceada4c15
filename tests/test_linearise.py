"""Linearisation against hand-derived Jacobians; discretisation against scipy and the simulator."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
from scipy.signal import cont2discrete

from tmscal.errors import ConfigError
from tmscal.models import Model, signals
from tmscal.models.discretise import discretise
from tmscal.models.linearise import linearise
from tmscal.models.simulate import simulate


def nonlinear_model() -> Model:
    """f = [-a x1² + u x2 + sin d,  x1 x2 - exp u + d x1],  h = [x1 + u², x2 d]."""
    x, u, d, p = ca.SX.sym("x", 2), ca.SX.sym("u", 1), ca.SX.sym("d", 1), ca.SX.sym("p", 1)
    xdot = ca.vertcat(-p[0] * x[0] ** 2 + u[0] * x[1] + ca.sin(d[0]), x[0] * x[1] - ca.exp(u[0]) + d[0] * x[0])
    y = ca.vertcat(x[0] + u[0] ** 2, x[1] * d[0])
    return Model.from_expressions(
        "nl", x=x, u=u, d=d, p=p, xdot=xdot, y=y, states=signals(["x1", "x2"]), inputs=signals(["u"]),
        disturbances=signals(["d"]), outputs=signals(["y1", "y2"]), params=signals(["a"]), p_value=[0.7],
    )


X0, U0, D0 = np.array([1.5, -0.4]), np.array([0.3]), np.array([0.9])


def test_jacobians_match_hand_derivation():
    a, (x1, x2), (u,), (d,) = 0.7, X0, U0, D0
    lin = linearise(nonlinear_model(), X0, U0, D0)
    np.testing.assert_allclose(lin.A, [[-2 * a * x1, u], [x2 + d, x1]], rtol=1e-14)
    np.testing.assert_allclose(lin.B, [[x2], [-math.exp(u)]], rtol=1e-14)
    np.testing.assert_allclose(lin.Bd, [[math.cos(d)], [x1]], rtol=1e-14)
    np.testing.assert_allclose(lin.C, [[1, 0], [0, d]], rtol=1e-14)
    np.testing.assert_allclose(lin.D, [[2 * u], [0]], rtol=1e-14)
    np.testing.assert_allclose(lin.Dd, [[0], [x2]], rtol=1e-14)
    np.testing.assert_allclose(lin.f0, [-a * x1**2 + u * x2 + math.sin(d), x1 * x2 - math.exp(u) + d * x1])
    np.testing.assert_allclose(lin.y0, [x1 + u**2, x2 * d])


def test_parameters_override():
    lin = linearise(nonlinear_model(), X0, U0, D0, p=[2.0])
    assert lin.A[0, 0] == pytest.approx(-2 * 2.0 * X0[0])


def test_affine_model_is_second_order_close():
    model, lin = nonlinear_model(), linearise(nonlinear_model(), X0, U0, D0)
    step = np.array([1.0, -0.5]), np.array([0.7]), np.array([-0.3])
    errors = []
    for eps in (1e-2, 1e-3):
        x, u, d = X0 + eps * step[0], U0 + eps * step[1], D0 + eps * step[2]
        errors.append(np.abs(model.rhs(x, u, d) - lin.rhs(x, u, d)).max())
        assert np.abs(model.output(x, u, d) - lin.output(x, u, d)).max() < 10 * eps**2
    assert errors[0] / errors[1] == pytest.approx(100, rel=0.05)  # O(eps²)


@pytest.mark.parametrize("dt", [0.1, 2.0])
def test_zoh_matches_scipy_cont2discrete(dt):
    lin = linearise(nonlinear_model(), X0, U0, D0)
    dis = discretise(lin, dt, "zoh")
    # scipy with the affine term as a third input fixed at 1
    B_all = np.hstack([lin.B, lin.Bd, lin.f0[:, None]])
    D_all = np.hstack([lin.D, lin.Dd, np.zeros((2, 1))])
    Ad, Bd_all, Cd, Dd_all, _ = cont2discrete((lin.A, B_all, lin.C, D_all), dt, method="zoh")
    np.testing.assert_allclose(dis.A, Ad, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dis.B, Bd_all[:, :1], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dis.Bd, Bd_all[:, 1:2], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dis.offset, Bd_all[:, 2], rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(dis.C, Cd)
    assert dis.dt == dt and dis.method == "zoh"


def test_euler_is_first_order():
    lin = linearise(nonlinear_model(), X0, U0, D0)
    dis = discretise(lin, 0.5, "euler")
    np.testing.assert_allclose(dis.A, np.eye(2) + 0.5 * lin.A)
    np.testing.assert_allclose(dis.B, 0.5 * lin.B)
    np.testing.assert_allclose(dis.Bd, 0.5 * lin.Bd)
    np.testing.assert_allclose(dis.offset, 0.5 * lin.f0)
    # forward Euler from the point: x1 = x0 + dt f0
    np.testing.assert_allclose(dis.step(X0, U0, D0), X0 + 0.5 * lin.f0)


def test_zoh_of_affine_model_matches_simulation():
    """An affine stiff model: the discretised linearisation is its exact sampled solution."""
    A, B, c = np.array([[-0.01, 0.5], [0.0, -50.0]]), np.array([[0.0], [50.0]]), np.array([0.2, -1.0])
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    model = Model.from_expressions(
        "aff", x=x, u=u, d=ca.SX.sym("d", 0), p=ca.SX.sym("p", 0), xdot=ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u) + c,
        y=x, states=signals(["a", "b"]), inputs=signals(["u"]), disturbances=(), outputs=signals(["a", "b"]),
        params=(), p_value=[],
    )
    t = np.arange(0.0, 60.0)
    useq = np.repeat([[1.0], [-1.0], [2.0]], 20, axis=0)
    dis = discretise(linearise(model, [3.0, 1.0], [0.5], []), 1.0)
    xs = [np.array([1.0, 0.0])]
    for k in range(t.size - 1):
        xs.append(dis.step(xs[-1], useq[k], np.zeros(0)))
    sim = simulate(model, t, [1.0, 0.0], useq, None)
    assert np.abs(sim.x - np.array(xs)).max() < 1e-6


def test_equilibrium_has_no_offset():
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    model = Model.from_expressions(
        "eq", x=x, u=u, d=ca.SX.sym("d", 0), p=ca.SX.sym("p", 0), xdot=-(x**3) + u, y=x, states=signals(["x"]),
        inputs=signals(["u"]), disturbances=(), outputs=signals(["y"]), params=(), p_value=[],
    )
    dis = discretise(linearise(model, [2.0], [8.0], []), 0.1)
    assert dis.offset == pytest.approx([0.0], abs=1e-15)
    assert dis.A[0, 0] == pytest.approx(math.exp(-12 * 0.1), rel=1e-12)
    assert dis.Bd.shape == (1, 0) and dis.B[0, 0] == pytest.approx((1 - math.exp(-1.2)) / 12, rel=1e-12)


def test_bad_method_or_step():
    lin = linearise(nonlinear_model(), X0, U0, D0)
    with pytest.raises(ConfigError, match="'zoh' or 'euler'"):
        discretise(lin, 1.0, "tustin")
    with pytest.raises(ConfigError, match="dt must be > 0"):
        discretise(lin, 0.0)
