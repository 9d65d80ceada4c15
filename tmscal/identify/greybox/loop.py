"""The whole loop at steady state: the identified components fitted together to the measured equilibria.

Each component step fits its own equations with the measured temperatures around it, so a heat
the model does not have (pipes losing heat to the room between the engine and the exchanger)
lands nowhere: the assembled plant then runs its loops at the wrong temperatures, by the heat
missed times the loop's gain ``(T − T_cw)/Q`` (about 3 K per 1 % of the heat). This step solves
the assembled model's equilibrium at every detected steady point, for the point's measured
commands and disturbances, and moves the steady-state parameters (exchanger films, heater
conductances, the engine's 13) so that the equilibria's temperatures match the measured ones,
starting from the component estimates. The equilibria and their sensitivities to the parameters
come from CasADi's Newton rootfinder (implicit-function theorem), so the least squares has its
exact Jacobian.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tmscal.identify.greybox.lsq import ParamFit, fit
from tmscal.plants import dyno as D

STEADY_PARAMS = tuple(
    [f"{k}_{l}" for l in ("c", "o") for k in ("hA_hot", "kA_hot", "hA_cold", "kA_cold")]
    + ["hA_eng_c", "kA_eng_c", "hA_eng_o", "kA_eng_o", "kA_cp",
       "a0_1", "a1_1", "a2_1", "a3_1", "a0_2", "a1_2", "a2_2", "a3_2"]
)
"""What sets the loops' equilibria: not the masses, nor the heater's conductances (at steady state
the heater outlet is ``T_in + Q_ht/(W_ht·C)`` whatever they are; only the coil's temperature moves)."""


PRIOR_SD = 0.3
"""Relative standard deviation of the prior about the component estimates: the loop fit corrects
what the equilibria show and leaves the rest where the components put it."""


def loop_functions(params: dict, free: list[str], u: np.ndarray, d: np.ndarray, x0: np.ndarray, y: np.ndarray):
    """``(r(θ), J(θ))``: the equilibria's temperatures less the measured ones (K), point by point.

    Each equilibrium is Newton's on ``f(x; θ) = 0`` from the last one found (``x0`` at first); its
    sensitivity is ``dx/dθ = −f_x⁻¹ f_θ`` (implicit-function theorem), the outputs' ``h_x dx/dθ + h_θ``.

    Parameters
    ----------
    params : dict
        Every grey-box parameter (the fixed ones and the start of ``free``).
    free : list of str
        The parameters ``θ``.
    u, d : ndarray, shape (n, 4), (n, 5)
        Each point's commands and disturbances.
    x0 : ndarray, shape (n, 12)
        Newton's first start per point.
    y : ndarray, shape (n, 10)
        Measured temperatures (:data:`tmscal.plants.dyno.TEMPERATURES`).
    """
    model = D.greybox_model({k: v for k, v in params.items() if k in D.PARAMS})
    names = [s.name for s in model.params]
    idx = [names.index(n) for n in free]
    x, uu, dd, p = ca.SX.sym("x", model.nx), ca.SX.sym("u", 4), ca.SX.sym("d", 5), ca.SX.sym("p", len(names))
    f, h = model.f(x, uu, dd, p), model.h(x, uu, dd, p)[: len(D.TEMPERATURES)]
    F = ca.Function("F", [x, uu, dd, p], [f, ca.jacobian(f, x), ca.jacobian(f, p), h, ca.jacobian(h, x), ca.jacobian(h, p)])
    state = {"x": np.asarray(x0, dtype=float).copy()}

    def solve(theta):
        pv = model.p.copy()
        pv[idx] = theta
        rs, Js = [], []
        for k in range(len(u)):
            xk = state["x"][k].copy()
            for _ in range(60):
                fk, fx = (np.asarray(v) for v in F(xk, u[k], d[k], pv)[:2])
                step = np.linalg.solve(fx, fk.ravel())
                xk -= step
                if np.max(np.abs(step)) < 1e-10:
                    break
            out = [np.asarray(v) for v in F(xk, u[k], d[k], pv)]
            if not np.all(np.isfinite(xk)) or np.max(np.abs(out[0])) > 1e-6:
                rs.append(np.full(len(D.TEMPERATURES), 1e3))
                Js.append(np.zeros((len(D.TEMPERATURES), len(idx))))
                continue
            state["x"][k] = xk
            dx = -np.linalg.solve(out[1], out[2][:, idx])
            rs.append(out[3].ravel() - y[k])
            Js.append(out[4] @ dx + out[5][:, idx])
        return np.concatenate(rs), np.vstack(Js)

    return (lambda t: solve(t)[0]), (lambda t: solve(t)[1])


def fit_loop(params: dict, free: list[str], u, d, x0, y, *, prior_sd: float = PRIOR_SD, max_nfev: int = 50) -> ParamFit:
    """The free steady-state parameters of the whole loop, from ``params`` (bounded: films and conductances ≥ 0)."""
    res, jac = loop_functions(params, free, u, d, x0, y)
    lo = np.array([-np.inf if n.startswith("a") else 0.0 for n in free])
    th0 = np.array([params[n] for n in free])
    return fit(res, jac, [th0], (lo, np.inf), free, max_nfev=max_nfev, prior=(th0, prior_sd))
