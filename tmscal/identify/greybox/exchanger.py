"""The heat exchanger of one loop: step 1, conductances from steady state (14)–(17); step 2, masses (18)–(19).

Step 1 minimises (14), ``Σ ε_hot² + ε_cold²`` with (15), (16) at the detected steady points::

    ε_hot  = W_hot·(T_in − T_hex)   − (UA/C_hot)·LMTD
    ε_cold = W_cw·(T_cw_in − T_cw_out) + (UA/C_cold)·LMTD

over ``hA_hot, kA_hot, hA_cold, kA_cold`` (bounded below by 0), ``UA`` from (4) and the LMTD
(5) from the measured temperatures, ``W_hot = (1 − γ)·W``. Only ``UA/C`` enters, so (17)'s six
parameters hold one invariance (``hA``, ``kA`` of both sides and both ``C`` scaled together):
``C`` of each fluid comes from its properties, and :func:`invariance` shows the direction on the
six-parameter Jacobian.

Step 2: with the conductances known, (18), (19) are linear in ``1/m``:
``m·dT/dt = f(t)``. Both sides through the first-order filter ``1/(s+λ)`` (from rest; the left
side is ``s/(s+λ)`` of the deviation ``T − T(0)``, exactly) give ``z = (1/m)·φ``, solved by
least squares over the transient records.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tmscal.identify.greybox.lsq import Identifiability, ParamFit, fit, identifiability, linear_fit
from tmscal.plants import dyno as D
from tmscal.signals.svf import svf

PARAMS = ("hA_hot", "kA_hot", "hA_cold", "kA_cold")
CONDUCTANCE_MAX = 50.0
"""Upper bound of each film parameter (kW/K, or kW/K/(kg/s)^0.8)."""
MASS_RANGE = (0.05, 100.0)
"""A fitted exchanger mass outside this range (kg) is not taken."""


@dataclass
class SteadyData:
    """Steady-point means of one exchanger, each shape (n,)."""

    T_in: np.ndarray
    T_out: np.ndarray
    T_cw_in: np.ndarray
    T_cw_out: np.ndarray
    W_hot: np.ndarray
    W_cw: np.ndarray


def _residual_expr(theta, C_hot, C_cold, s: SteadyData):
    hA_h, kA_h, hA_c, kA_c = (theta[i] for i in range(4))
    W_hot, W_cw = ca.DM(s.W_hot), ca.DM(s.W_cw)
    UA = D.overall_ua(hA_h, kA_h, W_hot, hA_c, kA_c, W_cw)
    lm = ca.DM(D.lmtd_np(s.T_in - s.T_cw_out, s.T_out - s.T_cw_in))
    hot = W_hot * ca.DM(s.T_in - s.T_out) - UA / C_hot * lm
    cold = W_cw * ca.DM(s.T_cw_in - s.T_cw_out) + UA / C_cold * lm
    return ca.vertcat(hot, cold)


def steady_functions(s: SteadyData, C_hot: float, C_cold: float):
    """``(r(θ), J(θ))`` of (15)–(16) stacked (hot points, then cold points), θ = :data:`PARAMS`."""
    th = ca.SX.sym("th", 4)
    r = _residual_expr(th, C_hot, C_cold, s)
    f = ca.Function("hex_r", [th], [r, ca.jacobian(r, th)])
    return (lambda t: np.asarray(f(t)[0]).ravel()), (lambda t: np.asarray(f(t)[1]))


def fit_conductances(s: SteadyData, C_hot: float, C_cold: float, start: dict) -> ParamFit:
    """Step 1: the four conductances by bounded least squares from a grid of starts around ``start``."""
    res, jac = steady_functions(s, C_hot, C_cold)
    base = np.array([start[k] for k in PARAMS])
    starts = [base * np.array([a, a, b, b]) for a in (0.3, 1.0, 3.0) for b in (0.3, 1.0, 3.0)]
    return fit(res, jac, starts, (0.0, CONDUCTANCE_MAX), [*PARAMS])


def invariance(s: SteadyData, theta: np.ndarray, C_hot: float, C_cold: float) -> Identifiability:
    """Identifiability of (17)'s six parameters ``hA_hot, kA_hot, hA_cold, kA_cold, C_hot, C_cold``."""
    q = ca.SX.sym("q", 6)
    r = _residual_expr(q[:4], q[4], q[5], s)
    J = np.asarray(ca.Function("j", [q], [ca.jacobian(r, q)])(np.r_[theta, C_hot, C_cold]))
    return identifiability(J, np.r_[theta, C_hot, C_cold], [*PARAMS, "C_hot", "C_cold"])


@dataclass
class TransientRecord:
    """One transient record of an exchanger, each shape (n,)."""

    T_in: np.ndarray
    T_out: np.ndarray
    T_cw_in: np.ndarray
    T_cw_out: np.ndarray
    W_hot: np.ndarray
    W_cw: np.ndarray
    name: str = ""


def _rates(r: TransientRecord, theta, C_hot: float, C_cold: float):
    """``f_hot``, ``f_cold`` of (18), (19): what the mass times the outlet's rate must equal."""
    hA_h, kA_h, hA_c, kA_c = theta
    UA = np.asarray(D.overall_ua(hA_h, kA_h, ca.DM(r.W_hot), hA_c, kA_c, ca.DM(r.W_cw))).ravel()
    lm = D.lmtd_np(r.T_in - r.T_cw_out, r.T_out - r.T_cw_in)
    return r.W_hot * (r.T_in - r.T_out) - UA / C_hot * lm, r.W_cw * (r.T_cw_in - r.T_cw_out) + UA / C_cold * lm


def filtered_regression(y: np.ndarray, f: np.ndarray, lam: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``z = s/(s+λ)·(y − y(0))`` and ``φ = 1/(s+λ)·f`` (both from rest): ``m·ẏ = f`` gives ``z = φ/m`` exactly."""
    return svf(y, lam, 1, dt, "foh")[:, 1], svf(f, lam, 1, dt, "foh", deviation=False)[:, 0]


def fit_masses(records: list[TransientRecord], theta, C_hot: float, C_cold: float, lam: float, dt: float):
    """Step 2: ``m_hot``, ``m_cold`` (kg) from the filtered (18), (19).

    Returns
    -------
    dict
        ``{"m_hot": ParamFit of 1/m_hot, "m_cold": ParamFit of 1/m_cold}``.
    """
    zs = {"m_hot": [], "m_cold": []}
    phis = {"m_hot": [], "m_cold": []}
    for r in records:
        f_hot, f_cold = _rates(r, theta, C_hot, C_cold)
        for key, y, f in (("m_hot", r.T_out, f_hot), ("m_cold", r.T_cw_out, f_cold)):
            z, phi = filtered_regression(y, f, lam, dt)
            zs[key].append(z)
            phis[key].append(phi)
    return {k: linear_fit(np.concatenate(phis[k])[:, None], np.concatenate(zs[k]), [f"1/{k}"]) for k in zs}


def mass_and_interval(inv: ParamFit) -> tuple[float, float]:
    """``m = 1/θ`` and its 95 % half-width by the delta method (``δm = δθ/θ²``)."""
    th, half = float(inv.value[0]), float(inv.ci95[0])
    if not th > 0:
        return float("nan"), float("inf")
    return 1.0 / th, half / th**2
