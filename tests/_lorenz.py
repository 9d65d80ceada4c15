"""pysindy's Lorenz example, shared by the Gram and Lorenz tests."""

import numpy as np
from scipy.integrate import solve_ivp

SIGMA, RHO, BETA = 10.0, 28.0, 8.0 / 3.0
DT = 0.002

# Coefficients on PolynomialLibrary(degree=2) terms 1, x0, x1, x2, x0^2, x0 x1, x0 x2, x1^2, x1 x2, x2^2.
TRUE_COEF = np.zeros((3, 10))
TRUE_COEF[0, [1, 2]] = [-SIGMA, SIGMA]
TRUE_COEF[1, [1, 2, 6]] = [RHO, -1.0, -1.0]
TRUE_COEF[2, [3, 5]] = [-BETA, 1.0]


def lorenz_trajectory():
    """``(t (5001,), x (5001, 3))``: x0 = (-8, 8, 27), t in [0, 10], noise-free."""

    def rhs(_, z):
        return [SIGMA * (z[1] - z[0]), z[0] * (RHO - z[2]) - z[1], z[0] * z[1] - BETA * z[2]]

    t = np.arange(0.0, 10.0 + DT / 2, DT)
    sol = solve_ivp(rhs, (t[0], t[-1]), [-8.0, 8.0, 27.0], t_eval=t, method="LSODA", rtol=1e-12, atol=1e-12)
    return t, sol.y.T
