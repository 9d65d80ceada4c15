"""Feedback design: LQG on the linearised model, approximated by PI + lag (eq. 40), and margins.

Design (§IV-C): a full-order LQG compensator with integral action is computed on the model
linearised at the operating point (python-control's ``lqr`` and ``lqe``); its frequency response
from the tracking error ``e = r - y`` to the actuator is fitted over the crossover band by ::

    C(s) = (K_p s + K_i) / s · (a s + 1) / (b s + 1)                       (40)

by least squares on the log response (dB and phase, phase weighted so 5° counts like 1 dB).
The LQG cost, on the plant augmented with ``q = ∫ e dt``::

    J = ∫ q_y e² + q_i q² + uᵀ R u dt,    R = diag(r_u / span_j²)

(inputs normalised by their spans, so ``r_u`` weighs a full-range move); the Kalman filter
assumes white noise of intensity ``w`` on each normalised input and ``v`` (K²) on the output.
Margins are computed here from the loop's frequency response and checked against
python-control's :func:`control.margin`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import control
import numpy as np
from scipy.optimize import brentq, least_squares

from tmscal.errors import SolverError
from tmscal.models.linearise import LinearModel


@dataclass(frozen=True)
class LQGWeights:
    """LQG weights (see the module); defaults set in the recipe."""

    output: float = 1.0
    integral: float = 0.01
    input: float = 100.0
    process_noise: float = 1.0
    measurement_noise: float = 0.04


@dataclass(frozen=True)
class PILag:
    """``C(s) = (kp s + ki) / s · (a s + 1) / (b s + 1)``: gains in input units per K (and per K·s)."""

    kp: float
    ki: float
    a: float
    b: float

    def tf(self) -> control.TransferFunction:
        return control.tf([self.kp, self.ki], [1.0, 0.0]) * control.tf([self.a, 1.0], [self.b, 1.0])

    def response(self, w) -> np.ndarray:
        s = 1j * np.asarray(w, dtype=float)
        return (self.kp * s + self.ki) / s * (self.a * s + 1) / (self.b * s + 1)

    def to_dict(self) -> dict:
        return {"kp": self.kp, "ki": self.ki, "a": self.a, "b": self.b}


@dataclass
class Margins:
    """Gain margin (factor, inf when the phase never crosses -180°), phase margin (deg) and the
    frequencies where they are taken (rad/s, NaN when absent)."""

    gain: float
    phase: float
    w_gain_crossover: float
    w_phase_crossover: float

    @property
    def gain_db(self) -> float:
        return float(20 * np.log10(self.gain)) if np.isfinite(self.gain) and self.gain > 0 else float("inf")

    def to_dict(self) -> dict:
        return {"gain": _num(self.gain), "gain_db": _num(self.gain_db), "phase_deg": _num(self.phase),
                "w_gain_crossover": _num(self.w_gain_crossover), "w_phase_crossover": _num(self.w_phase_crossover)}


@dataclass
class PILagFit:
    """A PI + lag fitted to a compensator over a band.

    Attributes
    ----------
    controller : PILag
    band : (float, float)
        rad/s.
    w : ndarray, shape (n_w,)
        Fit frequencies.
    max_db_error, max_deg_error : float
        Worst magnitude and phase mismatch over the band.
    status, message : str
        ``least_squares``'s outcome.
    """

    controller: PILag
    band: tuple[float, float]
    w: np.ndarray
    max_db_error: float
    max_deg_error: float
    status: str
    message: str = ""


@dataclass
class FeedbackDesign:
    """One loop's feedback design: the LQG compensator(s), their PI + lag fits and margins.

    Attributes
    ----------
    plant : control.StateSpace
        The linearised model from the feedback inputs to the output (n_u_fb inputs, 1 output).
    inputs : list of str
    compensator : control.StateSpace
        LQG compensator from ``e`` to the feedback inputs (1 input, n_u_fb outputs).
    fits : list of PILagFit
        One per feedback input.
    margins_lqg, margins_pilag : Margins
        Of the loop broken at the first input with the LQG compensator and with the fitted PI + lag.
    margins_control : dict
        python-control's margins of the same two loops.
    weights : LQGWeights
        The weights of this design (after any raise of the input weight for the delay margin).
    notes : list of str
    """

    plant: control.StateSpace
    inputs: list[str]
    compensator: control.StateSpace
    fits: list[PILagFit]
    margins_lqg: Margins
    margins_pilag: Margins
    margins_control: dict = field(default_factory=dict)
    weights: LQGWeights | None = None
    notes: list = field(default_factory=list)

    @property
    def delay_margin(self) -> float:
        """Delay the PI + lag loop tolerates before its phase margin is gone, s: ``PM / ω_c``."""
        m = self.margins_pilag
        return float(np.radians(m.phase) / m.w_gain_crossover) if np.isfinite(m.w_gain_crossover) else float("inf")

    def loop(self, which: str = "pilag") -> control.StateSpace:
        """Open loop at the first input: plant channel times its compensator (LQG or PI + lag)."""
        return loop_transfer(self.plant, self.compensator if which == "lqg" else None, self.fits, 0)


def plant_channels(lin: LinearModel, inputs: list[int], output: int) -> control.StateSpace:
    """The linear model from the chosen inputs to one output, as a python-control system."""
    return control.ss(lin.A, lin.B[:, inputs], lin.C[[output], :], lin.D[[output]][:, inputs])


def lqg_compensator(plant: control.StateSpace, spans, weights: LQGWeights) -> control.StateSpace:
    """The LQG compensator with integral action from ``e = r - y`` to the plant inputs.

    Parameters
    ----------
    plant : control.StateSpace
        ``n_u`` inputs, one output.
    spans : sequence of float, length n_u
        Input ranges; the cost and noise act on inputs divided by them.
    weights : LQGWeights
    """
    A, B, C, D = (np.asarray(m, dtype=float) for m in (plant.A, plant.B, plant.C, plant.D))
    n, nu = B.shape
    S = np.diag(np.asarray(spans, dtype=float))
    Bn = B @ S  # normalised inputs
    Dn = D @ S
    # augmented with q = ∫ e = -∫ y (regulation, r = 0)
    Aa = np.block([[A, np.zeros((n, 1))], [-C, np.zeros((1, 1))]])
    Ba = np.vstack([Bn, -Dn])
    Qa = np.zeros((n + 1, n + 1))
    Qa[:n, :n] = weights.output * C.T @ C
    Qa[n, n] = weights.integral
    R = weights.input * np.eye(nu)
    try:
        K, _, _ = control.lqr(Aa, Ba, Qa, R)
        L, _, _ = control.lqe(A, Bn, C, weights.process_noise * np.eye(nu), weights.measurement_noise * np.eye(1))
    except (ValueError, np.linalg.LinAlgError, control.ControlArgument) as exc:
        raise SolverError(f"LQG design failed: {exc}") from None
    K, L = np.asarray(K), np.asarray(L).reshape(n, 1)
    Kx, Kq = K[:, :n], K[:, n:]
    # x̂' = A x̂ + Bn un + L (y - C x̂ - Dn un), q' = e, un = -Kx x̂ - Kq q, y = -e
    BL = Bn - L @ Dn
    Ac = np.block([[A - L @ C - BL @ Kx, -BL @ Kq], [np.zeros((1, n)), np.zeros((1, 1))]])
    Bc = np.vstack([-L, np.ones((1, 1))])
    Cc = -S @ np.hstack([Kx, Kq])  # back to physical input units
    return control.ss(Ac, Bc, Cc, np.zeros((nu, 1)))


def response(sys: control.StateSpace, w, output: int = 0, input: int = 0) -> np.ndarray:
    """Frequency response of one channel at ``w`` (rad/s), complex, shape (n_w,).

    Through the eigen-decomposition of ``A`` (one per call, then O(n) per frequency); a
    defective or ill-conditioned ``A`` falls back to one linear solve per frequency."""
    A, B, C, D = (np.asarray(m, dtype=float) for m in (sys.A, sys.B, sys.C, sys.D))
    w = np.asarray(w, dtype=float).reshape(-1)
    n = A.shape[0]
    if n == 0:
        return np.full(len(w), D[output, input], dtype=complex)
    lam, V = np.linalg.eig(A)
    if np.linalg.cond(V) < 1e8:
        left = C[output] @ V
        right = np.linalg.solve(V, B[:, input])
        return (left * right) @ (1.0 / (1j * w[None, :] - lam[:, None])) + D[output, input]
    out = np.empty(len(w), dtype=complex)
    for k, wk in enumerate(w):
        out[k] = C[output] @ np.linalg.solve(1j * wk * np.eye(n) - A, B[:, input]) + D[output, input]
    return out


def loop_transfer(plant: control.StateSpace, compensator, fits, channel: int = 0) -> control.StateSpace:
    """``G_channel(s) · C_channel(s)``: the LQG compensator's channel, or the fitted PI + lag when
    ``compensator`` is None."""
    G = control.ss(plant.A, plant.B[:, [channel]], plant.C, plant.D[:, [channel]])
    if compensator is None:
        Cs = control.ss(fits[channel].controller.tf())
    else:
        Cs = control.ss(compensator.A, compensator.B, compensator.C[[channel], :], compensator.D[[channel], :])
    return control.series(Cs, G)


def crossover(L_of_w, w_lo=1e-5, w_hi=1e2, n=2000) -> float:
    """The first (lowest) frequency where ``|L(jω)|`` falls through 1, NaN when it never does."""
    w = np.logspace(np.log10(w_lo), np.log10(w_hi), n)
    g = np.log(np.abs(L_of_w(w)))
    idx = np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))
    if not len(idx):
        return float("nan")
    i = idx[0]
    return float(np.exp(brentq(lambda lw: np.log(np.abs(L_of_w(np.array([np.exp(lw)]))[0])), np.log(w[i]), np.log(w[i + 1]))))


def margins(L_of_w, w_lo=1e-6, w_hi=1e3, n=1500) -> Margins:
    """Gain and phase margins of a loop from its frequency response ``L_of_w(w) -> complex``.

    Gain crossovers (``|L| = 1``) and phase crossovers (``Im L = 0`` with ``Re L < 0``) are
    bracketed on a log grid and refined with Brent's method; as python-control does, the
    smallest phase margin and the gain margin nearest 1 (in log) are reported.
    """
    w = np.logspace(np.log10(w_lo), np.log10(w_hi), n)
    Lw = L_of_w(w)
    f_mag = lambda lw: float(np.log(np.abs(L_of_w(np.array([np.exp(lw)]))[0])))  # noqa: E731
    f_im = lambda lw: float(L_of_w(np.array([np.exp(lw)]))[0].imag)  # noqa: E731
    g = np.log(np.abs(Lw))
    pms, w_pm = [], []
    for i in np.flatnonzero(np.sign(g[:-1]) * np.sign(g[1:]) < 0):
        wc = float(np.exp(brentq(f_mag, np.log(w[i]), np.log(w[i + 1]))))
        pms.append(float(np.degrees(np.angle(L_of_w(np.array([wc]))[0]))) + 180.0)
        w_pm.append(wc)
    pms = [((p + 180.0) % 360.0) - 180.0 for p in pms]
    gms, w_gm = [], []
    im = Lw.imag
    for i in np.flatnonzero(np.sign(im[:-1]) * np.sign(im[1:]) < 0):
        wp = float(np.exp(brentq(f_im, np.log(w[i]), np.log(w[i + 1]))))
        Lp = L_of_w(np.array([wp]))[0]
        if Lp.real < 0:
            gms.append(float(-1.0 / Lp.real))
            w_gm.append(wp)
    if pms:
        k = int(np.argmin(np.abs(pms)))
        pm, wpm = pms[k], w_pm[k]
    else:
        pm, wpm = float("inf"), float("nan")
    if gms:
        k = int(np.argmin(np.abs(np.log(gms))))
        gm, wgm = gms[k], w_gm[k]
    else:
        gm, wgm = float("inf"), float("nan")
    return Margins(gm, pm, wpm, wgm)


def control_margins(L: control.StateSpace, w_lo=1e-6, w_hi=1e3, n=4000) -> dict:
    """python-control's ``margin`` of the same loop: ``{gain, phase_deg, w_gain_crossover, w_phase_crossover}``.

    Taken on the loop's frequency response (``control.frd`` over ``[w_lo, w_hi]``, evaluated
    from the state space): on the state space itself ``margin`` goes through the transfer
    function's polynomials, which for the LQG loop (25 states on the dyno) puts the gain
    crossover where ``|L| = 1.26`` (68.7° for 72.4°)."""
    gm, pm, wpc, wgc = control.margin(control.frd(L, np.logspace(np.log10(w_lo), np.log10(w_hi), n)))
    return {"gain": _num(gm), "phase_deg": _num(pm), "w_gain_crossover": _num(wgc), "w_phase_crossover": _num(wpc)}


def fit_pi_lag(C_of_w, band: tuple[float, float], n: int = 40, phase_weight_deg: float = 5.0, lag: bool = True) -> PILagFit:
    """Fit (40) to a compensator's response ``C_of_w(w)`` over ``band`` (rad/s).

    Least squares on ``[20 log10 |C_fit / C|, (∠C_fit - ∠C) / phase_weight_deg]`` at ``n``
    log-spaced frequencies, in log-parameters (all four positive). Starts from the compensator's
    integral gain at the bottom of the band and its proportional part, with no lag.
    ``lag=False`` fits a PI alone (``a = b = 0``).
    """
    w = np.logspace(np.log10(band[0]), np.log10(band[1]), n)
    Cw = C_of_w(w)
    if not np.all(np.isfinite(Cw)) or np.any(Cw == 0):
        raise SolverError("PI + lag fit: the compensator's response is zero or not finite over the band")
    sign = np.sign(np.real(Cw[0] * 1j * w[0])) or 1.0  # ki sign from the integrator's asymptote
    target = Cw * sign

    def params(theta):
        return np.exp(theta) if lag else np.r_[np.exp(theta), 0.0, 0.0]

    def pilag(theta, ww):
        return PILag(*params(theta)).response(ww)

    def residual(theta):
        ratio = pilag(theta, w) / target
        return np.r_[20 * np.log10(np.abs(ratio)), np.degrees(np.angle(ratio)) / phase_weight_deg]

    ki0 = max(abs(np.real(target[0] * 1j * w[0])), 1e-12)
    kp0 = max(abs(np.real(target[len(w) // 2])), 1e-3 * ki0 / w[len(w) // 2])
    best = None
    t0 = 1.0 / np.sqrt(band[0] * band[1])
    for ratio in ((1.0, 0.3, 3.0) if lag else (1.0,)):
        start = np.log([kp0, ki0, t0, t0 * ratio]) if lag else np.log([kp0, ki0])
        res = least_squares(residual, start, method="lm", xtol=1e-12, ftol=1e-12, max_nfev=4000)
        if best is None or res.cost < best.cost:
            best = res
    kp, ki, a, b = params(best.x)
    ratio = PILag(kp, ki, a, b).response(w) / target
    fit = PILag(float(sign * kp), float(sign * ki), float(a), float(b))
    return PILagFit(fit, (float(band[0]), float(band[1])), w, float(np.max(np.abs(20 * np.log10(np.abs(ratio))))),
                    float(np.max(np.abs(np.degrees(np.angle(ratio))))), "ok" if best.success else "failed", best.message)


def design_feedback(lin: LinearModel, inputs: list[int], input_names: list[str], output: int, spans, weights: LQGWeights,
                    band_decades: float = 1.0, min_delay_margin: float = 0.0, max_raises: int = 8) -> FeedbackDesign:
    """LQG on ``lin`` for the chosen inputs, each channel fitted by PI + lag over the crossover
    band (``band_decades`` wide, centred on the LQG loop's crossover at the first input).

    ``min_delay_margin`` (s): the model knows nothing of the rig's sensor and actuator lags and
    transport delays. When the fitted loop tolerates less pure delay than this (``PM / ω_c``),
    the input weight is raised: fourfold until the requirement holds (at most ``max_raises``
    times), then bisected (in log) to the weight where it just holds, so the gains move smoothly
    with the model rather than in fourfold jumps."""
    plant = plant_channels(lin, inputs, output)
    notes = []
    design = _design_once(plant, spans, weights, band_decades, input_names)
    if design.delay_margin >= min_delay_margin:
        return _complete(design)
    lo, hi = np.log(weights.input), None
    for k in range(max_raises):
        trial = _with_input(weights, np.exp(lo) * 4.0)
        d = _design_once(plant, spans, trial, band_decades, input_names)
        if d.delay_margin >= min_delay_margin:
            hi, best = np.log(trial.input), d
            break
        lo, design = np.log(trial.input), d
    if hi is None:
        design.notes = [f"delay margin {design.delay_margin:.1f} s is still below {min_delay_margin:g} s at input weight "
                        f"{np.exp(lo):g}"]
        return _complete(design)
    while best.delay_margin > 1.05 * min_delay_margin and hi - lo > 0.05:  # within 5 % of the requirement
        mid = 0.5 * (lo + hi)
        d = _design_once(plant, spans, _with_input(weights, np.exp(mid)), band_decades, input_names)
        if d.delay_margin >= min_delay_margin:
            hi, best = mid, d
        else:
            lo = mid
    notes.append(f"input weight raised from {weights.input:g} to {np.exp(hi):.4g} for a delay margin of "
                 f"{best.delay_margin:.1f} s (>= {min_delay_margin:g} s)")
    best.notes = notes
    return _complete(best)


def _with_input(w: LQGWeights, value: float) -> LQGWeights:
    return LQGWeights(w.output, w.integral, float(value), w.process_noise, w.measurement_noise)


def _design_once(plant, spans, weights: LQGWeights, band_decades: float, input_names) -> FeedbackDesign:
    """One LQG design and its PI + lag fits; the margins of the fitted loop (what the delay margin
    needs). :func:`_complete` adds the LQG loop's margins and python-control's."""
    comp = lqg_compensator(plant, spans, weights)
    L0 = loop_transfer(plant, comp, None, 0)
    wc = crossover(lambda w: response(L0, w))
    if not np.isfinite(wc):
        raise SolverError("LQG loop has no gain crossover: cannot place the PI + lag fit band")
    half = 10 ** (band_decades / 2)
    band = (wc / half, wc * half)
    fits = [fit_pi_lag(lambda w, j=j: response(comp, w, output=j), band) for j in range(len(input_names))]
    L_fit = loop_transfer(plant, None, fits, 0)
    return FeedbackDesign(plant, list(input_names), comp, fits, None, margins(lambda w: response(L_fit, w)), weights=weights)


def _complete(design: FeedbackDesign) -> FeedbackDesign:
    L0, L_fit = design.loop("lqg"), design.loop("pilag")
    design.margins_lqg = margins(lambda w: response(L0, w))
    design.margins_control = {"lqg": control_margins(L0), "pilag": control_margins(L_fit)}
    return design


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else None
