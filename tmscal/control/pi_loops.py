"""``pi_loops``: several PI loops, the thermostat-style baseline of a cooling system.

Each loop drives one input from one measured signal (an output, or a formula over outputs and
disturbances such as ``T_high_in - T_high_out``) toward a setpoint::

    u = ū + k_p · (e + I / t_i),      e = r − y,      dI/dt = e + (u_applied − u) / (k_p · t_t / t_i)

(back-calculation anti-windup with tracking time ``t_t``). Loops driving the same input meet in a
**max selector** (the loop that asks for the most cooling wins, as a fan serving two radiators
does); every loop's integrator tracks the input really applied, so a loop that lost the selector
or hit the input's bound does not wind up.

Gains are given, or tuned by a stated rule (``tune = "simc"``) on a prediction model (the linear
model identified from step tests, :mod:`tmscal.identify.step_tests`): each loop's step response
on the model (the other inputs held), approximated as first order plus dead time by Smith's
two-point method (``τ = 1.5 (t_63 − t_28)``, ``θ = t_63 − τ``), then Skogestad's SIMC rule
``k_p = τ / (K (τ_c + θ))``, ``t_i = min(τ, 4 (τ_c + θ))`` with the closed-loop time constant
``τ_c`` of the loop (Skogestad 2003, "Simple analytic rules for model reduction and PID
controller tuning").
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np
from scipy.linalg import expm

from tmscal.control.base import ControlStep, Controller
from tmscal.errors import ConfigError
from tmscal.models.derived import formula
from tmscal.models.linearise import linearise
from tmscal.models.protocol import Model
from tmscal.results import SolveResult


@dataclass(frozen=True)
class Loop:
    """One PI loop: ``input`` from ``signal`` (a formula) toward ``setpoint``.

    ``u_ff`` is ``ū`` (None: the input at the loop's start, bumpless); ``kp`` may be negative (a
    cooling loop: more input, lower signal). ``setpoint`` is a number or the name of a cycle
    reference (a condition's ``references``), followed as it is now.
    """

    input: str
    signal: str
    setpoint: float | str
    kp: float
    ti: float
    tt: float | None = None
    u_ff: float | None = None
    why: str = ""


def _signal_function(signals_in: dict, loops, where: str) -> ca.Function:
    y = ca.SX.sym("y", len(signals_in["outputs"]))
    d = ca.SX.sym("d", len(signals_in["disturbances"]))
    names = {n: y[i] for i, n in enumerate(signals_in["outputs"])}
    names.update({n: d[i] for i, n in enumerate(signals_in["disturbances"]) if n not in names})
    exprs = [formula(lp.signal, names, f"{where} loop on {lp.input!r}") for lp in loops]
    return ca.Function("loop_signals", [y, d], [ca.vertcat(*[ca.SX(e) if not isinstance(e, ca.SX) else e for e in exprs])])


class PILoops(Controller):
    """PI loops with max selectors and anti-windup (see the module docstring).

    Parameters
    ----------
    loops : list of Loop
    fixed : dict
        ``{input: value}`` for inputs no loop drives.
    bounds : dict, optional
        ``{input: (lo, hi)}`` narrowing the plant's input box (a pump's minimum speed).
    """

    name = "pi_loops"

    def __init__(self, loops: list[Loop], fixed: dict | None = None, name: str | None = None, tuning: list | None = None,
                 bounds: dict | None = None):
        self.loops = list(loops)
        self.fixed = dict(fixed or {})
        self.bounds = {k: tuple(v) for k, v in (bounds or {}).items()}
        self.tuning = list(tuning or [])
        if name:
            self.name = name

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        where = self.name
        driven = sorted({lp.input for lp in self.loops})
        unknown = [n for n in [*driven, *self.fixed] if n not in signals.inputs]
        missing = [n for n in signals.inputs if n not in driven and n not in self.fixed]
        both = set(driven) & set(self.fixed)
        if unknown or missing or both:
            raise ConfigError(f"{where}: every input needs loops or a fixed value; unknown {unknown}, neither for {missing}, "
                              f"both for {sorted(both)} (inputs: {signals.inputs})")
        for lp in self.loops:
            if not (np.isfinite(lp.kp) and lp.kp != 0 and lp.ti > 0):
                raise ConfigError(f"{where}: loop on {lp.input!r} needs kp != 0 and ti > 0, got kp = {lp.kp}, ti = {lp.ti}")
        self.signal_fn_ = _signal_function({"outputs": signals.outputs, "disturbances": signals.disturbances}, self.loops, where)
        self.j_ = np.array([signals.inputs.index(lp.input) for lp in self.loops], dtype=int)
        bad = [lp.setpoint for lp in self.loops if isinstance(lp.setpoint, str) and lp.setpoint not in signals.references]
        if bad:
            raise ConfigError(f"{where}: setpoints {bad} name no reference of the cycle ({signals.references})")
        self.sp_ = [signals.references.index(lp.setpoint) if isinstance(lp.setpoint, str) else float(lp.setpoint)
                    for lp in self.loops]
        self.lo_, self.hi_ = signals.u_lower.copy(), signals.u_upper.copy()
        for n, (a, b) in self.bounds.items():
            if n not in signals.inputs:
                raise ConfigError(f"{where}: bounds name {n!r}, not an input ({signals.inputs})")
            j = signals.inputs.index(n)
            self.lo_[j], self.hi_[j] = max(self.lo_[j], a), min(self.hi_[j], b)
        self.u_ff_ = np.array([u0[j] if lp.u_ff is None else lp.u_ff for lp, j in zip(self.loops, self.j_)], dtype=float)
        self.I_ = np.zeros(len(self.loops))
        self.u_loop_ = self.u_ff_.copy()

    def step(self, obs):
        t0 = time.perf_counter()
        y = np.asarray(self.signal_fn_(obs.y, obs.d)).ravel()
        e = np.array([obs.r[s] if isinstance(s, int) else s for s in self.sp_]) - y
        kp = np.array([lp.kp for lp in self.loops])
        ti = np.array([lp.ti for lp in self.loops])
        self.e_ = e
        self.u_loop_ = self.u_ff_ + kp * (e + self.I_ / ti)
        u = self.u_last_.copy()
        for j in np.unique(self.j_):
            u[j] = np.clip(np.max(self.u_loop_[self.j_ == j]), self.lo_[j], self.hi_[j])
        for n, v in self.fixed.items():
            u[self.signals_.inputs.index(n)] = v
        return ControlStep(u, SolveResult(True, "ok", 0, time.perf_counter() - t0))

    def applied(self, u, obs):
        super().applied(u, obs)
        if not hasattr(self, "e_"):
            return
        kp = np.array([lp.kp for lp in self.loops])
        ti = np.array([lp.ti for lp in self.loops])
        tt = np.array([lp.tt if lp.tt is not None else lp.ti for lp in self.loops])
        gap = np.asarray(u, dtype=float)[self.j_] - self.u_loop_
        # dI/dt = e + gap / (kp tt / ti): the integrator follows the input applied within tt
        self.I_ += self.dt_ * (self.e_ + gap * ti / (kp * tt))

    def info(self) -> dict:
        return {**super().info(), "type": "pi_loops", "loops": [vars(lp) for lp in self.loops], "fixed": dict(self.fixed),
                "bounds": {k: list(v) for k, v in self.bounds.items()}, "tuning": self.tuning}


# --- tuning ------------------------------------------------------------------------------------------
def fopdt(model: Model, signal_gradient: np.ndarray, input_name: str, x0, u0, d0, horizon_s: float = 3000.0,
          dt: float = 1.0) -> tuple[float, float, float]:
    """``(K, τ, θ)``: the linearised model's step response of ``signal_gradient · y`` to a unit step of
    ``input_name`` (the others held) as first order plus dead time by Smith's two-point method."""
    lin = linearise(model, x0, u0, d0)
    j = model.input_names.index(input_name)
    c = np.asarray(signal_gradient, dtype=float) @ lin.C
    dcol = np.asarray(signal_gradient, dtype=float) @ lin.D[:, j]
    n = lin.A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n], M[:n, n] = lin.A, lin.B[:, j]
    E = expm(M * dt)
    Phi, gam = E[:n, :n], E[:n, n]
    x = np.zeros(n)
    resp = []
    for _ in range(int(horizon_s / dt)):
        x = Phi @ x + gam
        resp.append(c @ x + dcol)
    resp = np.asarray(resp)
    try:
        K = float(c @ np.linalg.solve(lin.A, -lin.B[:, j]) + dcol)
    except np.linalg.LinAlgError:
        K = float(resp[-1])
    if not np.isfinite(K) or abs(K) < 1e-12:
        raise ConfigError(f"SIMC tuning: the model's signal does not respond to {input_name!r} (static gain {K:g})")
    frac = resp / K
    t = np.arange(1, len(resp) + 1) * dt

    def reach(level):
        k = np.flatnonzero(frac >= level)
        if not k.size:
            raise ConfigError(f"SIMC tuning: the step response to {input_name!r} does not reach {level:.0%} within {horizon_s:g} s")
        return float(t[k[0]])

    t28, t63 = reach(0.283), reach(0.632)
    tau = max(1.5 * (t63 - t28), dt)
    theta = max(t63 - tau, 0.0)
    return K, tau, theta


def simc(K: float, tau: float, theta: float, tau_c: float) -> tuple[float, float]:
    """SIMC PI gains ``(k_p, t_i)`` for ``K e^{−θs}/(τs + 1)`` and closed-loop time constant ``τ_c``."""
    kp = tau / (K * (tau_c + theta))
    return kp, min(tau, 4 * (tau_c + theta))


def tuned(loops: list[Loop], tau_c: list[float], model: Model, x0, u0, d0) -> tuple[list[Loop], list[dict]]:
    """``loops`` with SIMC gains on ``model`` linearised at ``(x0, u0, d0)`` (model order), and what the rule used.

    The loop's signal must be a formula over the model's outputs (linear there: its gradient is
    taken at the point).
    """
    y = ca.SX.sym("y", model.ny)
    names = {n: y[i] for i, n in enumerate(model.output_names)}
    out, facts = [], []
    for lp, tc in zip(loops, tau_c):
        if lp.input not in model.input_names:
            raise ConfigError(f"SIMC tuning: loop input {lp.input!r} is not an input of the model {model.name!r} ({model.input_names})")
        expr = formula(lp.signal, names, f"SIMC tuning of the loop on {lp.input!r} (over the model's outputs)")
        grad = np.asarray(ca.Function("g", [y], [ca.jacobian(ca.SX(expr) if not isinstance(expr, ca.SX) else expr, y)])(
            model.output(x0, u0, d0))).ravel()
        K, tau, theta = fopdt(model, grad, lp.input, x0, u0, d0)
        kp, ti = simc(K, tau, theta, tc)
        out.append(replace(lp, kp=kp, ti=ti))
        facts.append({"input": lp.input, "signal": lp.signal, "K": K, "tau_s": tau, "theta_s": theta, "tau_c_s": tc,
                      "kp": kp, "ti_s": ti})
    return out, facts
