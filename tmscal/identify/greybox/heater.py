"""The heater of one loop: the transfer function (20) at each constant heater flow, then its four parameters.

At a constant heater flow ``W_ht`` the heater is linear and second order::

    Y = b0/(s² + d1 s + d0)·Q_ht + (c1 s + d0)/(s² + d1 s + d0)·T_in

(``Y`` the heater outlet, ``T_in`` the engine outlet feeding it). Through the state-variable
filter ``1/(s+λ)²`` (:mod:`tmscal.signals.svf`) this is the linear regression
``s²/Λ·Y = −d1·s/Λ·Y + d0·(T_in − Y)/Λ + b0·Q_ht/Λ + c1·s/Λ·T_in``, one per record. The
coefficients follow from (6)–(8) as (:func:`tmscal.plants.dyno.heater_tf`, the paper's (21),
(23), (24) corrected) ``d0 = W·H/(m·M)``, ``d1 = W/m + H/M + H/(m·C)``, ``b0 = H/(C·m·M)``,
``c1 = W/m`` with ``H = hA·W^0.8 + kA``, ``m`` the fluid mass and ``M = mC_ht`` the coil's heat
capacity. Across flows, ``hA, kA, m, M`` minimise the records' coefficient errors weighted by
each regression's information (``‖R_k (θ_k − θ(W_k))‖``, ``R_kᵀR_k = Φ_kᵀΦ_k/σ_k²``). At one
flow only ``H(W)`` is seen: ``hA`` and ``kA`` cannot be told apart, and the identifiability
check names that direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scipy.signal import cont2discrete, lfilter

from tmscal.identify.greybox.lsq import ParamFit, fit, linear_fit
from tmscal.plants import dyno as D
from tmscal.signals.filters import moving_average
from tmscal.signals.svf import burn_in, svf

COEFFS = ("d1", "d0", "b0", "c1")
PARAMS = ("hA_ht", "kA_ht", "m_fluid", "mC_ht")
BOUNDS = ((1e-6, 1e-6, 0.2, 0.5), (5.0, 5.0, 20.0, 100.0))
"""Physical bounds of ``hA_ht, kA_ht`` (kW/K...), ``m_fluid`` (kg), ``mC_ht`` (kJ/K)."""
FLOW_SPREAD = 0.05
"""Heater flows closer than this share count as one flow."""


@dataclass
class HeaterRecord:
    """One transient record at a constant heater flow, each shape (n,) (``W_ht`` a number)."""

    Y: np.ndarray
    Q: np.ndarray
    T_in: np.ndarray
    W_ht: float
    name: str = ""


def _filtered(r: HeaterRecord, Y: np.ndarray, lam: float, dt: float):
    FY, FQ, FT = svf(Y, lam, 2, dt, "foh"), svf(r.Q, lam, 2, dt, "zoh"), svf(r.T_in, lam, 2, dt, "foh")
    return np.column_stack([-FY[:, 1], FT[:, 0] - FY[:, 0], FQ[:, 0], FT[:, 1]]), FY[:, 2]


def regression(r: HeaterRecord, lam: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Φ, z)`` of the filtered (20): ``z = Φ·(d1, d0, b0, c1)``, the burn-in dropped."""
    Phi, z = _filtered(r, r.Y, lam, dt)
    k = min(burn_in(lam, 2, dt), len(r.Y) // 4)
    return Phi[k:], z[k:]


def simulate_tf(theta, r: HeaterRecord, dt: float) -> np.ndarray:
    """The heater outlet (20) with coefficients ``theta = (d1, d0, b0, c1)`` driven by the record's inputs
    from rest, discretised exactly for each input's hold (``Q_ht`` held, ``T_in`` linear between samples)."""
    d1, d0, b0, c1 = theta
    den = [1.0, d1, d0]
    y = np.zeros(len(r.Y))
    for num, u, hold in (([b0], r.Q, "zoh"), ([c1, d0], r.T_in, "foh")):
        b, a, _ = cont2discrete((num, den), dt, method=hold)
        y += lfilter(np.asarray(b).ravel(), a, u - u[0])
    return r.Y[0] + y


def smoothed(r: HeaterRecord, window: int) -> HeaterRecord:
    """``r`` with its inlet temperature (an input, measured with noise) through a centred moving average:
    input noise on the inlet's unity-gain path biases any estimate, the inlet itself varies slowly."""
    if window <= 1:
        return r
    w = window + 1 - window % 2
    return HeaterRecord(r.Y, r.Q, moving_average(r.T_in, w, "centred"), r.W_ht, r.name)


def fit_record(r: HeaterRecord, lam: float, dt: float) -> ParamFit:
    """The coefficients of one record: the filtered least squares of (20) as the start, then the
    output error ``‖Y − Ŷ(θ)‖`` of the simulated (20) (bounded, positive): least squares on the
    filtered equation is biased where the outlet's noise sits in its regressors (the coolant
    heater raises its flow by a few tenths of a kelvin, the size of the thermocouple noise); the
    output error is not."""
    Phi, z = regression(r, lam, dt)
    ls = linear_fit(Phi, z, COEFFS)
    start = np.where(np.isfinite(ls.value) & (ls.value > 0), ls.value, [lam * 2, lam**2, 1e-3, lam])
    k = len(r.Y) - len(z)

    def residual(th):
        return (simulate_tf(th, r, dt) - r.Y)[k:]

    oe = fit(residual, "2-point", [start], (1e-9, np.inf), [*COEFFS], max_nfev=60, ftol=1e-10, xtol=1e-10, gtol=1e-10)
    return oe if oe.success or np.all(np.isfinite(oe.value)) else ls


def fit_per_flow(records: list[HeaterRecord], lam: float, dt: float, smoothing_s: float = 0.0) -> list[ParamFit]:
    """The coefficients ``(d1, d0, b0, c1)`` of each record (inlets smoothed over ``smoothing_s``, :func:`smoothed`)."""
    w = int(round(smoothing_s / dt))
    return [fit_record(smoothed(r, w), lam, dt) for r in records]


def coefficients(q, C: float, W: float) -> np.ndarray:
    """``(d1, d0, b0, c1)`` of parameters ``q = (hA, kA, m_fluid, mC_ht)`` at flow ``W``."""
    tf = D.heater_tf(q[0], q[1], q[2], q[3], C, W)
    return np.array([tf[k] for k in COEFFS])


def physical_start(fits: list[ParamFit], flows: list[float], C: float) -> np.ndarray:
    """Parameters from the per-flow coefficients in closed form (``m = W/c1``, ``M = (d1 − c1)/b0 − C·m``,
    ``H = b0·C·m·M``), ``H(W)`` then fitted by ``hA·W^0.8 + kA``; the start of :func:`fit_parameters`."""
    m, M, H = [], [], []
    for f, W in zip(fits, flows):
        d1, d0, b0, c1 = f.value
        mk = W / c1 if c1 > 0 else np.nan
        Mk = (d1 - c1) / b0 - C * mk if b0 > 0 else np.nan
        m.append(mk)
        M.append(Mk)
        H.append(b0 * C * mk * Mk)
    m, M, H, W = (np.asarray(v, dtype=float) for v in (m, M, H, flows))
    good = np.isfinite(m) & np.isfinite(M) & (M > 0) & (m > 0) & (H > 0)
    if not good.any():
        return np.array([0.5, 0.05, 2.0, 5.0])
    Wg = (W[good] + D.W_EPS) ** 0.8
    if len(set(np.round(W[good], 6))) > 1:
        hA, kA = np.linalg.lstsq(np.column_stack([Wg, np.ones_like(Wg)]), H[good], rcond=None)[0]
    else:
        hA, kA = H[good][0] / Wg[0] * 0.9, H[good][0] * 0.1
    return np.array([max(hA, 1e-4), max(kA, 1e-5), float(np.median(m[good])), float(np.median(M[good]))])


def distinct_flows(flows) -> int:
    """How many of ``flows`` differ by more than :data:`FLOW_SPREAD` from each other."""
    out = []
    for w in sorted(flows):
        if not out or w > out[-1] * (1 + FLOW_SPREAD):
            out.append(w)
    return len(out)


def one_flow_warning(loop: str, flows) -> str | None:
    """What to tell the user when every record has the same heater flow (``None`` with two or more)."""
    if distinct_flows(flows) >= 2:
        return None
    return (f"heater {loop}: every transient record has the same heater flow ({flows[0]:.3g} kg/s): hA and kA "
            f"cannot be told apart, only H = hA·W^0.8 + kA at that flow; record three or more heater flows")


def fit_parameters(fits: list[ParamFit], flows: list[float], C: float) -> ParamFit:
    """``hA_ht, kA_ht, m_fluid, mC_ht`` across flows from the per-flow coefficients."""
    weights = []
    for f in fits:
        G = f.jacobian.T @ f.jacobian / max(f.sigma2, 1e-300)
        try:
            weights.append(np.linalg.cholesky(G).T)
        except np.linalg.LinAlgError:
            weights.append(np.diag(1.0 / np.maximum(np.abs(f.value), 1e-12)))

    def residual(q):
        return np.concatenate([R @ (coefficients(q, C, W) - f.value) for R, f, W in zip(weights, fits, flows)])

    start = physical_start(fits, flows, C)
    starts = [start, start * np.array([1.5, 0.5, 1, 1]), start * np.array([0.7, 2.0, 1, 1])]
    return fit(residual, "3-point", starts, BOUNDS, [*PARAMS])
