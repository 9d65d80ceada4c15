"""The engine: the steady-state model (48)–(55), 13 parameters, then the masses from (56)–(57).

**Steady state.** With ``b1 = kA_cp``, ``b2 = hA_c·W_c^0.8 + kA_c``, ``b3 = hA_o·W_o^0.8 + kA_o``
(53)–(55) and ``G = W·C`` of each fluid, the corrected (48)–(51) are linear in the four
temperatures; eliminating the fluid outlets gives the block temperatures (52) with the series
conductances ``k2 = b2·G_c/(b2 + G_c)``, ``k3 = b3·G_o/(b3 + G_o)``::

    [k2 + b1, −b1; −b1, k3 + b1]·[T_eng1; T_eng2] = [Q1 + k2·T_in_c; Q2 + k3·T_in_o]
    T_out_c = (G_c·T_in_c + b2·T_eng1)/(G_c + b2),   T_out_o likewise,

``Q_i`` from (13). The 13 parameters (``hA, kA`` of both fluids, ``kA_cp``, ``a0..a3`` of both
regions) minimise the outlets' prediction error at the steady points (bounded least squares,
exact Jacobian from CasADi).

**Masses.** At constant flows the engine is linear: states ``(T_out_c, T_out_o, T_eng1, T_eng2)``,
inputs ``U = (T_in_c, T_in_o, Q1, Q2)`` with ``Q`` from the identified (13). The 4×2 transfer
matrix (56) has a common denominator ``D(s) = det(sI − A)`` and numerators ``N_ij(s) =
det(sI − A + B_j C_i) − D(s)``; through the filter ``1/(s+λ)⁴`` its coefficient vector ``c``
(4 + 2·4·4 = 36) enters a linear regression ``z = Φ·c`` (solved by least squares, per record).
(57) then fits ``m_c, m_o, mC_eng1, mC_eng2`` by ``min ‖c − c(θ)‖`` in the regression's own
metric ``ΦᵀΦ`` (so a poorly determined coefficient weighs little), i.e. ``min ‖Φ·c(θ) − z‖``.
That is an equation error: the outlets' noise sits in ``Φ`` too and biases it (under the rig's
0.2 K the masses run to their bounds), so the masses are then fitted by the output error of the
simulated (56) (:func:`simulate_outlets`) from (57)'s estimate (from the recipe's start when
(57) ends on a bound). On noise-free data both give the true masses.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.signal import cont2discrete, lfilter

from tmscal.identify.greybox.lsq import ParamFit, fit
from tmscal.plants import dyno as D
from tmscal.signals.svf import burn_in, svf

SS_PARAMS = ("hA_eng_c", "kA_eng_c", "hA_eng_o", "kA_eng_o", "kA_cp",
             "a0_1", "a1_1", "a2_1", "a3_1", "a0_2", "a1_2", "a2_2", "a3_2")
MASS_PARAMS = ("m_eng_c", "m_eng_o", "mC_eng1", "mC_eng2")
CONDUCTANCES = SS_PARAMS[:5]
CONDUCTANCE_MAX = 20.0
"""Upper bound of every block conductance (kW/K, or kW/K/(kg/s)^0.8): far above any engine's."""
MASS_BOUNDS = ((0.2, 0.2, 1.0, 1.0), (50.0, 50.0, 1000.0, 1000.0))
"""Physical bounds of ``m_eng_c, m_eng_o`` (kg) and ``mC_eng1, mC_eng2`` (kJ/K)."""
PRIOR_SD = 0.3
"""Relative standard deviation of the prior on the conductances about the recipe's starts (and on
the heat-rejection coefficients about their projection): it decides what the data cannot (the
heat split between the block regions when ``kA_cp`` is unseen, the two coolant-side films when
the coolant's rise across the engine is within the noise) and fades with the noise."""


@dataclass
class EngineSteady:
    """Steady-point means, each shape (n,)."""

    W_c: np.ndarray
    W_o: np.ndarray
    T_in_c: np.ndarray
    T_in_o: np.ndarray
    T_out_c: np.ndarray
    T_out_o: np.ndarray
    N: np.ndarray
    L: np.ndarray


def steady_outlets(th, C_c, C_o, W_c, W_o, T_in_c, T_in_o, N, L):
    """Predicted engine outlets ``(T_out_c, T_out_o)`` and blocks ``(T_eng1, T_eng2)`` at steady state
    (floats, numpy arrays or CasADi), ``th`` in the order of :data:`SS_PARAMS`."""
    hA_c, kA_c, hA_o, kA_o, b1 = th[0], th[1], th[2], th[3], th[4]
    Q1 = D.heat_rejection(th[5], th[6], th[7], th[8], N, L)
    Q2 = D.heat_rejection(th[9], th[10], th[11], th[12], N, L)
    b2, b3 = D.film(hA_c, kA_c, W_c), D.film(hA_o, kA_o, W_o)
    G_c, G_o = W_c * C_c, W_o * C_o
    k2, k3 = b2 * G_c / (b2 + G_c), b3 * G_o / (b3 + G_o)
    a11, a22 = k2 + b1, k3 + b1
    r1, r2 = Q1 + k2 * T_in_c, Q2 + k3 * T_in_o
    det = a11 * a22 - b1 * b1
    T1 = (a22 * r1 + b1 * r2) / det
    T2 = (b1 * r1 + a11 * r2) / det
    return (G_c * T_in_c + b2 * T1) / (G_c + b2), (G_o * T_in_o + b3 * T2) / (G_o + b3), T1, T2


def steady_functions(s: EngineSteady, C_c: float, C_o: float):
    """``(r(θ), J(θ))``: predicted minus measured outlets (K), coolant points then oil points."""
    th = ca.SX.sym("th", len(SS_PARAMS))
    Tc, To, _, _ = steady_outlets(th, C_c, C_o, *(ca.DM(getattr(s, k)) for k in ("W_c", "W_o", "T_in_c", "T_in_o", "N", "L")))
    r = ca.vertcat(Tc - ca.DM(s.T_out_c), To - ca.DM(s.T_out_o))
    f = ca.Function("eng_r", [th], [r, ca.jacobian(r, th)])
    return (lambda t: np.asarray(f(t)[0]).ravel()), (lambda t: np.asarray(f(t)[1]))


def _affine(g, C_c, C_o, s: EngineSteady):
    """For conductances ``g`` (5,), the outlets as ``α + β_1·Q1 + β_2·Q2`` per point: ``(α_c, β_c1, β_c2, α_o, β_o1, β_o2)``."""
    hA_c, kA_c, hA_o, kA_o, b1 = g
    b2 = hA_c * (np.maximum(s.W_c, 0.0) + D.W_EPS) ** 0.8 + kA_c  # D.film, in numpy
    b3 = hA_o * (np.maximum(s.W_o, 0.0) + D.W_EPS) ** 0.8 + kA_o
    G_c, G_o = s.W_c * C_c, s.W_o * C_o
    k2, k3 = b2 * G_c / (b2 + G_c), b3 * G_o / (b3 + G_o)
    a11, a22 = k2 + b1, k3 + b1
    det = a11 * a22 - b1 * b1
    e_c, e_o = b2 / (G_c + b2), b3 / (G_o + b3)
    r1_0, r2_0 = k2 * s.T_in_c, k3 * s.T_in_o  # r with Q = 0
    T1_0, T2_0 = (a22 * r1_0 + b1 * r2_0) / det, (b1 * r1_0 + a11 * r2_0) / det
    alpha_c = (G_c * s.T_in_c + b2 * T1_0) / (G_c + b2)
    alpha_o = (G_o * s.T_in_o + b3 * T2_0) / (G_o + b3)
    return alpha_c, e_c * a22 / det, e_c * b1 / det, alpha_o, e_o * b1 / det, e_o * a11 / det


def heat_rejection_given(g, C_c, C_o, s: EngineSteady) -> tuple[np.ndarray, np.ndarray]:
    """The heat-rejection coefficients (8,) minimising the outlets' error for conductances ``g``
    (linear least squares: the outlets are affine in ``Q``, ``Q`` linear in the coefficients), and the residual."""
    ac, bc1, bc2, ao, bo1, bo2 = _affine(g, C_c, C_o, s)
    X = np.column_stack([np.ones_like(s.N), s.N, s.L, s.N * s.L])
    A = np.vstack([np.hstack([bc1[:, None] * X, bc2[:, None] * X]), np.hstack([bo1[:, None] * X, bo2[:, None] * X])])
    y = np.r_[s.T_out_c - ac, s.T_out_o - ao]
    colscale = np.maximum(np.abs(A).max(axis=0), 1e-300)
    a = np.linalg.lstsq(A / colscale, y, rcond=None)[0] / colscale
    return a, A @ a - y


def fit_steady(s: EngineSteady, C_c: float, C_o: float, conductances: dict, prior_sd: float | None = PRIOR_SD) -> ParamFit:
    """The 13 steady-state parameters.

    The heat-rejection coefficients enter linearly once the conductances are fixed, so the five
    conductances are searched first with the coefficients eliminated (variable projection,
    bounded least squares from a grid of starts around ``conductances``); all 13 are then
    polished together from there with the exact Jacobian, which gives the intervals. With
    ``prior_sd`` both fits add the noise-scaled prior of :func:`~tmscal.identify.greybox.lsq.fit`
    about ``conductances`` (None: the plain least squares).
    """
    base = np.array([conductances[k] for k in CONDUCTANCES])

    def projected(g):
        return heat_rejection_given(g, C_c, C_o, s)[1]

    grid = [base * np.array([a, a, b, b, 1.0]) for a in (0.2, 1.0, 5.0) for b in (0.2, 1.0, 5.0)]
    vp = fit(projected, "3-point", grid, (1e-9, CONDUCTANCE_MAX), [*CONDUCTANCES], max_nfev=200,
             prior=None if prior_sd is None else (base, prior_sd))
    g = vp.value if vp.success or np.all(np.isfinite(vp.value)) else base
    a, _ = heat_rejection_given(g, C_c, C_o, s)
    res, jac = steady_functions(s, C_c, C_o)
    lo = np.r_[[0.0] * 5, [-np.inf] * 8]
    hi = np.r_[[CONDUCTANCE_MAX] * 5, [np.inf] * 8]
    x0 = np.r_[g, a]
    out = fit(res, jac, [x0], (lo, hi), [*SS_PARAMS], prior=None if prior_sd is None else (np.r_[base, a], prior_sd))
    out.starts = vp.starts
    return out


# --- transient: (56)-(57) --------------------------------------------------------------------
@dataclass
class EngineRecord:
    """One transient record at constant flows, each shape (n,) (``W_c``, ``W_o`` numbers)."""

    T_out_c: np.ndarray
    T_out_o: np.ndarray
    T_in_c: np.ndarray
    T_in_o: np.ndarray
    Q1: np.ndarray
    Q2: np.ndarray
    W_c: float
    W_o: float
    name: str = ""


def state_space(th_ss: dict, masses, C_c: float, C_o: float, W_c: float, W_o: float):
    """``A`` (4, 4) and ``B`` (4, 4) of the engine at constant flows; states ``(T_out_c, T_out_o, T_eng1,
    T_eng2)``, inputs ``(T_in_c, T_in_o, Q1, Q2)``."""
    m_c, m_o, M1, M2 = masses
    b1 = th_ss["kA_cp"]
    b2 = float(D.film(th_ss["hA_eng_c"], th_ss["kA_eng_c"], W_c))
    b3 = float(D.film(th_ss["hA_eng_o"], th_ss["kA_eng_o"], W_o))
    A = np.array([
        [-(W_c + b2 / C_c) / m_c, 0.0, b2 / C_c / m_c, 0.0],
        [0.0, -(W_o + b3 / C_o) / m_o, 0.0, b3 / C_o / m_o],
        [b2 / M1, 0.0, -(b2 + b1) / M1, b1 / M1],
        [0.0, b3 / M2, b1 / M2, -(b3 + b1) / M2],
    ])
    B = np.diag([W_c / m_c, W_o / m_o, 1.0 / M1, 1.0 / M2])
    return A, B


def fluid_time_constants(th_ss: dict, masses, C_c: float, C_o: float, W_c: float, W_o: float) -> tuple[float, float]:
    """Time constants (s) of the coolant and oil outlets inside the engine, ``m/(W + b/C)``, at
    constant flows and a fixed block (the diagonal of :func:`state_space`'s ``A``)."""
    A, _ = state_space(th_ss, masses, C_c, C_o, W_c, W_o)
    return -1.0 / A[0, 0], -1.0 / A[1, 1]


def charpoly(A: np.ndarray) -> np.ndarray:
    """Coefficients of ``det(sI − A)``, highest power first, by Faddeev–LeVerrier (exact arithmetic in
    the entries of ``A``: smooth in them, unlike the eigenvalues ``np.poly`` goes through)."""
    n = A.shape[0]
    c = np.zeros(n + 1)
    c[0] = 1.0
    M = np.zeros_like(A)
    for k in range(1, n + 1):
        M = A @ M + c[k - 1] * np.eye(n)
        c[k] = -np.trace(A @ M) / k
    return c


def tf_coefficients(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """``c`` of (56): ``δ_0..δ_3`` of ``D(s) = s⁴ + Σ δ_k s^k``, then ``n_ijk`` (output i, input j, power k)."""
    den = charpoly(A)  # [1, p1, p2, p3, p4]: s^4 + p1 s^3 + ...
    delta = den[1:][::-1]  # delta_k = coefficient of s^k
    nums = []
    for i in range(2):
        Ci = np.zeros(4)
        Ci[i] = 1.0
        for j in range(4):
            num = charpoly(A - np.outer(B[:, j], Ci)) - den  # degree <= 3
            nums.append(num[1:][::-1])  # power k = 0..3
    return np.concatenate([delta, *nums])


def regression(r: EngineRecord, lam: float, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Φ, z)`` of the filtered (56), both outputs stacked: ``z = Φ·c``."""
    FY = [svf(y, lam, 4, dt, "foh") for y in (r.T_out_c, r.T_out_o)]
    FU = [svf(r.T_in_c, lam, 4, dt, "foh"), svf(r.T_in_o, lam, 4, dt, "foh"),
          svf(r.Q1, lam, 4, dt, "zoh"), svf(r.Q2, lam, 4, dt, "zoh")]
    U = np.column_stack([F[:, k] for F in FU for k in range(4)])  # (n, 16): input j, power k
    k0 = min(burn_in(lam, 4, dt), len(r.T_out_c) // 4)
    n = len(r.T_out_c) - k0
    rows, z = [], []
    for i in range(2):
        block = np.zeros((n, 36))
        block[:, :4] = -FY[i][k0:, :4]
        block[:, 4 + 16 * i : 4 + 16 * (i + 1)] = U[k0:]
        rows.append(block)
        z.append(FY[i][k0:, 4])
    return np.vstack(rows), np.concatenate(z)


def _discrete(num, den, dt: float, hold: str):
    """``cont2discrete`` of one transfer function; a numerator with leading zeros (relative degree above
    one) is exact, scipy's warning about it is not a finding."""
    import warnings

    from scipy.signal import BadCoefficients

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BadCoefficients)
        return cont2discrete((num, den), dt, method=hold)


def simulate_outlets(A: np.ndarray, B: np.ndarray, r: EngineRecord, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The engine outlets of (56) driven by the record's inputs, from the initial state that fits best.

    The forced response is the transfer matrix's (coefficients :func:`tf_coefficients` of ``A``,
    ``B``), each input discretised exactly for its hold (inlets linear between samples, heat
    rejections held), about the equilibrium of the first sample's inputs. The record need not start
    at rest: the initial state's deviation from that equilibrium (4 values) is solved by linear least
    squares on its free response ``e^{At}``, as the joint refinement frees its blocks' initial
    temperatures (``A`` is similar to a symmetric matrix: real eigenvalues).

    Returns
    -------
    T_out_c, T_out_o : ndarray, shape (n,)
    """
    c = tf_coefficients(A, B)
    den = np.r_[1.0, c[:4][::-1]]
    inputs = ((r.T_in_c, "foh"), (r.T_in_o, "foh"), (r.Q1, "zoh"), (r.Q2, "zoh"))
    u0 = np.array([u[0] for u, _ in inputs])
    y_eq = -np.linalg.solve(A, B @ u0)[:2]
    forced = []
    for i in range(2):
        y = np.full(len(r.T_out_c), y_eq[i])
        for j, (u, hold) in enumerate(inputs):
            num = c[4 + 16 * i + 4 * j : 4 + 16 * i + 4 * (j + 1)][::-1]  # highest power first
            b, a, _ = _discrete(num, den, dt, hold)
            y += lfilter(np.asarray(b).ravel(), a, u - u[0])
        forced.append(y)
    lam, V = np.linalg.eig(A)
    lam, V = lam.real, V.real
    E = np.exp(np.outer(np.arange(len(r.T_out_c)) * dt, lam))  # (n, 4)
    W = np.linalg.inv(V)
    free = np.vstack([E @ (V[i][:, None] * W) for i in range(2)])  # (2n, 4): outlets per unit initial deviation
    y = np.concatenate(forced)
    dx0 = np.linalg.lstsq(free, np.concatenate([r.T_out_c, r.T_out_o]) - y, rcond=None)[0]
    y = y + free @ dx0
    n = len(r.T_out_c)
    return y[:n], y[n:]


def fit_masses(records: list[EngineRecord], th_ss: dict, C_c: float, C_o: float, lam: float, dt: float,
               start: dict) -> tuple[ParamFit, list[np.ndarray]]:
    """The four masses: (57) from the filtered regression of (56), then the output error of the
    simulated (56) from there.

    (57) is an equation error: the outlets' noise sits in its regressors and biases it (under the
    rig's 0.2 K the fluid masses run to their bounds); the output error ``‖Y − Ŷ(θ)‖`` of the
    engine's outlets (:func:`simulate_outlets`: driven by the measured inlets and the identified
    heat rejection, each record's initial state free) is not biased by the outlets' noise. The
    measured inlets' noise still biases a fluid whose time constant is under about two samples
    (its mass up, the block's heat capacity down; the pipeline warns ``engine_mass_inlet_noise``).
    The intervals are the output error's, the inlets taken as exact. Returns the fit (``starts``
    counts both fits) and each record's least-squares coefficients ``c`` (36,) of (56).
    """
    regs = [regression(r, lam, dt) for r in records]
    c_ls = [np.linalg.lstsq(Phi, z, rcond=None)[0] for Phi, z in regs]
    # ‖Φ c(θ) − z‖² = ‖R c(θ) − Qᵀz‖² + const (Φ = QR): (57) as ‖c(θ) − c_LS‖ in the metric ΦᵀΦ
    compact = [(R, Q.T @ z) for (Q, R), (_, z) in zip((np.linalg.qr(Phi) for Phi, _ in regs), regs)]

    def coeffs(q):
        return [tf_coefficients(*state_space(th_ss, q, C_c, C_o, r.W_c, r.W_o)) for r in records]

    def equation_error(q):
        return np.concatenate([R @ c - Qz for (R, Qz), c in zip(compact, coeffs(q))])

    def output_error(q):
        out = []
        for r in records:
            a, b = simulate_outlets(*state_space(th_ss, q, C_c, C_o, r.W_c, r.W_o), r, dt)
            out += [a - r.T_out_c, b - r.T_out_o]
        return np.concatenate(out)

    base = np.array([start[k] for k in MASS_PARAMS])
    eq = fit(equation_error, "3-point", [base], MASS_BOUNDS, [*MASS_PARAMS], ftol=1e-10, xtol=1e-10, gtol=1e-10)
    lo, hi = (np.asarray(b, dtype=float) for b in MASS_BOUNDS)
    inside = np.all(np.isfinite(eq.value)) and np.all((eq.value > lo * 1.001) & (eq.value < hi * 0.999))
    oe = fit(output_error, "2-point", [eq.value if inside else base], MASS_BOUNDS, [*MASS_PARAMS], max_nfev=100,
             ftol=1e-10, xtol=1e-10, gtol=1e-10)
    oe.starts = 2
    return oe, c_ls
