"""Small over-actuated loops for the calibration tests.

``two_lag_loop``: the output is the sum of two first-order lags, a fast one driven by the valve
and a slow one driven by the heater and the disturbance::

    T1 dy1/dt = -y1 + b u_v,    T2 dy2/dt = -y2 + c u_h + k w,    y = y1 + y2

so every fitness integral has a closed form (:func:`lag_integral`).
"""

import casadi as ca
import numpy as np

from tmscal.models.protocol import Model, Signal

B, C, K, T1, T2 = 40.0, 10.0, 2.0, 5.0, 60.0


def two_lag_loop(b=B, c=C, k=K, T1=T1, T2=T2) -> Model:
    x, u, d, p = ca.SX.sym("x", 2), ca.SX.sym("u", 2), ca.SX.sym("d", 1), ca.SX.sym("p", 0)
    xdot = ca.vertcat((-x[0] + b * u[0]) / T1, (-x[1] + c * u[1] + k * d[0]) / T2)
    return Model.from_expressions(
        "two_lag", x=x, u=u, d=d, p=p, xdot=xdot, y=x[0] + x[1],
        states=(Signal("y1", "K", -1e3, 1e3), Signal("y2", "K", -1e3, 1e3)),
        inputs=(Signal("valve", "1", 0.0, 1.0), Signal("heater", "kW", 0.0, 4.0)),
        disturbances=(Signal("w", "kW", 0.0, 50.0),), outputs=(Signal("y", "K"),), params=(), p_value=[],
    )


def lag_integral(T, tau, H):
    """``∫_0^H exp(-t/τ) (1 - exp(-t/T)) dt``: a unit step through a lag ``T``, weighted."""
    return tau * (1 - np.exp(-H / tau)) - tau * T / (tau + T) * (1 - np.exp(-H * (tau + T) / (tau * T)))
