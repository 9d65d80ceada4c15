"""Trim: the steady state of a model that holds outputs at targets with some of its inputs.

Given the fixed inputs and the disturbances, :class:`Trim` solves ::

    f(x, u, d; p) = 0,        h_j(x, u, d; p) = target_j

for the state ``x`` and one scalar per *channel*. The first channel is the primary one: a single
input (the fast actuator of the loop being designed, the mixing valve's bypass ratio) held inside
hard limits. Any further channel holds another loop's output (§III: the other loop held at its
setpoint) with a split range over that loop's valve and heater, ``s`` in ``[-1, 1]``::

    s <= 0: valve = v_hi + s (v_hi - v_lo), heater = h_lo       (cooling: the valve opens the exchanger)
    s >  0: valve = v_hi,                   heater = h_lo + s (h_hi - h_lo)   (heating)

and saturates softly: a held loop that cannot reach its target sits at the end of its range.

This is the "setting -> steady state" solver of the fitness method: a candidate fixes the slow
actuator, the primary channel is trimmed so the output sits on its setpoint. Damped Newton on
``z = [x; s]`` (CasADi Jacobian) is tried first; when the primary input leaves its limits or
Newton fails, the primary output is bracketed between the steady states at its two limits and
the target bisected (the method's first assumption, a monotonic input-output map, makes that
well defined). A target outside the bracket is ``infeasible``, with its side: ``"above"`` (the
target is above what the primary input reaches) or ``"below"``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from scipy.optimize import brentq

from tmscal.errors import ConfigError
from tmscal.models.casadi_tools import cached, symbols
from tmscal.models.protocol import Model, casadi_name
from tmscal.results import SolveResult

MAX_ITER = 60
TOL_F = 1e-10
"""Convergence: max |f| (state units per s), relative to 1 + max |x|."""
TOL_H = 1e-8
"""Convergence: max |h - target| (output units)."""


def state_guess(model: Model, value: float) -> np.ndarray:
    """A start for a trim: every state at ``value`` (a setpoint), except states whose bounds exclude
    it (an actuator position, a fraction), which start in the middle of their bounds."""
    lo, hi = model.bounds("states")
    mid = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi, 0.0)))
    return np.where((lo <= value) & (value <= hi), float(value), mid)


@dataclass(frozen=True)
class SplitChannel:
    """Another loop held at its setpoint by its valve and heater in split range (see module)."""

    output: str
    valve: str
    heater: str
    valve_limits: tuple[float, float]
    heater_limits: tuple[float, float]


@dataclass(frozen=True)
class DirectChannel:
    """Another loop held at its setpoint by one input over its range: ``s`` in ``[-1, 1]`` maps to
    ``lo .. hi`` (soft, like :class:`SplitChannel`)."""

    output: str
    input: str
    limits: tuple[float, float]


@dataclass(kw_only=True)
class TrimResult(SolveResult):
    """A trimmed steady state.

    ``status``: ``"ok"`` (feasible, converged), ``"infeasible"`` (the primary input would leave
    its limits; ``x`` and ``u`` are the steady state at the limit) or ``"failed"``.

    Attributes
    ----------
    x : ndarray, shape (n_x,)
    u : ndarray, shape (n_u,)
        All inputs, trimmed.
    y : ndarray, shape (n_y,)
    side : str
        ``""`` when feasible, else ``"above"`` or ``"below"`` (see module).
    held_saturated : tuple of bool
        Per held channel: whether it sits at the end of its range (its target not reached).
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    side: str = ""
    held_saturated: tuple = ()
    s: np.ndarray | None = None
    """The held channels' split-range variables (a warm start for the next trim)."""

    @property
    def feasible(self) -> bool:
        return self.status == "ok"


class Trim:
    """Steady states of ``model`` with the primary input (and held loops) holding their outputs.

    Parameters
    ----------
    model : Model
    output : str
        The primary output.
    input : str
        The primary input, solved for.
    limits : (float, float)
        The primary input's hard limits.
    held : sequence of SplitChannel or DirectChannel
        Other loops held at their targets (soft).
    """

    def __init__(self, model: Model, output: str, input: str, limits, held=()):
        self.model = model
        self.held = tuple(held)
        on, inn = model.output_names, model.input_names
        missing = [n for n in [output] + [h.output for h in self.held] if n not in on]
        missing += [n for n in [input] + [v for h in self.held for v in _channel_inputs(h)] if n not in inn]
        if missing:
            raise ConfigError(f"trim of model {model.name!r}: {missing} are not among its outputs {on} or inputs {inn}")
        self.i_y = [on.index(output)] + [on.index(h.output) for h in self.held]
        self.i_u = inn.index(input)
        self.lower, self.upper = float(limits[0]), float(limits[1])
        if not self.lower < self.upper:
            raise ConfigError(f"trim limits of {input!r} must have lower < upper, got {limits}")
        split = tuple(_channel_code(h, inn) for h in self.held)
        self._full = _residual_function(model, tuple(self.i_y), self.i_u, split, True)
        self._held = _residual_function(model, tuple(self.i_y[1:]), self.i_u, split, False)
        self._split = split

    # -- public ------------------------------------------------------------------------------
    def solve(self, u, d, values, x_guess, u_guess=None, s_guess=None) -> TrimResult:
        """Trim at inputs ``u`` (n_u,), disturbances ``d`` (n_d,), targets ``values`` (1 + n_held,).

        ``u_guess``: start of the primary input (default: its value in ``u``, clipped);
        ``s_guess``: start of the held channels' split-range variables (default 0)."""
        t0 = time.perf_counter()
        m = self.model
        u = np.asarray(u, dtype=float).reshape(m.nu).copy()
        d = np.asarray(d, dtype=float).reshape(m.nd)
        values = np.asarray(values, dtype=float).reshape(1 + len(self.held))
        x = np.asarray(x_guess, dtype=float).reshape(m.nx).copy()
        v0 = float(np.clip(u[self.i_u] if u_guess is None else u_guess, self.lower, self.upper))
        s = np.zeros(len(self.held)) if s_guess is None else np.clip(np.asarray(s_guess, dtype=float), -1, 1)
        res = self._attempt(u, d, values, x, v0, s, t0)
        mid = 0.5 * (self.lower + self.upper)
        if res.status == "failed" and (v0 != mid or np.any(s != 0)):  # once more from the middle of every range
            again = self._attempt(u, d, values, x, mid, np.zeros(len(self.held)), t0)
            again.iterations += res.iterations
            return again
        return res

    def _attempt(self, u, d, values, x, v0, s, t0) -> TrimResult:
        m = self.model
        active = np.ones(len(self.held), dtype=bool)
        iterations = 0
        # Newton on everything; held channels that run out of range are fixed at their end, and freed
        # again if the solution shows their target on the other side (an active set)
        for _ in range(2 * len(self.held) + 1):
            z, ok, it, pinned = self._newton_full(np.r_[x, v0, s], u, d, values, active)
            iterations += it
            xz, vz, sz = z[: m.nx], z[m.nx], z[m.nx + 1 :]
            out = active & ((np.abs(sz) > 1.0) | pinned)
            if ok and not out.any():
                free = self._misplaced(xz, self._inputs(u, vz, sz), d, values, sz, active)
                if free.any():
                    active |= free
                    s = np.where(free, 0.9 * sz, sz)
                    x, v0 = xz, float(np.clip(vz, self.lower, self.upper))
                    continue
                if self.lower <= vz <= self.upper:
                    return self._result("ok", xz, self._inputs(u, vz, sz), d, iterations, t0, held=~active, s=sz)
                break
            if not out.any():
                break
            s = np.where(out, np.sign(sz), sz)
            active &= ~out
            x, v0 = xz, float(np.clip(vz, self.lower, self.upper))
        return self._bracket(u, d, values, x, s, active, iterations, t0)

    def _misplaced(self, x, u, d, values, s, active) -> np.ndarray:
        """Held channels fixed at an end whose target lies back inside their range: at the top end
        (most heat, or the valve's highest) but above the target, or at the bottom end but below it.
        Channels are set up so that raising ``s`` raises their output."""
        y = self.model.output(x, u, d)
        out = np.zeros(len(self.held), dtype=bool)
        for j in np.flatnonzero(~active):
            err = y[self.i_y[1 + j]] - values[1 + j]
            out[j] = (s[j] >= 1.0 and err > TOL_H) or (s[j] <= -1.0 and err < -TOL_H)
        return out

    def held_state(self, u, d, values, x_guess, s_guess=None):
        """Steady state with the primary input fixed at its value in ``u`` and the held loops trimmed
        (softly): ``(x, s, saturated, converged, iterations)``."""
        m = self.model
        s = np.zeros(len(self.held)) if s_guess is None else np.clip(np.asarray(s_guess, dtype=float), -1, 1)
        values = np.asarray(values, dtype=float).reshape(1 + len(self.held))
        active = np.ones(len(self.held), dtype=bool)
        x = np.asarray(x_guess, dtype=float).reshape(m.nx)
        n_it = 0
        free_none = np.zeros(len(self.held), dtype=bool)
        for _ in range(2 * len(self.held) + 1):
            def ev(z, active=active.copy(), s=s.copy()):
                ss = s.copy()
                ss[active] = z[m.nx :]
                R, J = self._held(z[: m.nx], u, d, m.p, values[1:], ss)
                R, J = np.asarray(R).reshape(-1), np.asarray(J)
                keep = np.r_[np.ones(m.nx, dtype=bool), active]
                cols = np.r_[np.ones(m.nx, dtype=bool), active]
                return R[keep], J[np.ix_(keep, cols)]

            n_a = int(active.sum())
            z, ok, it, pinned = _newton(ev, np.r_[x, s[active]], m.nx, -np.ones(n_a), np.ones(n_a))
            n_it += it
            sz = s.copy()
            sz[active] = z[m.nx :]
            was_pinned = np.zeros(len(self.held), dtype=bool)
            was_pinned[active] = pinned
            out = active & ((np.abs(sz) > 1.0) | was_pinned)
            x = z[: m.nx]
            if not out.any():
                free = self._misplaced(x, self._inputs(u, u[self.i_u], sz), d, values, sz, active) if ok else free_none
                if free.any():
                    active = active | free
                    s = np.where(free, 0.9 * sz, sz)
                    continue
                return x, sz, ~active, ok, n_it
            s = np.where(out, np.sign(sz), sz)
            active &= ~out
        return x, s, ~active, False, n_it

    # -- internals -----------------------------------------------------------------------------
    def _inputs(self, u, v, s):
        u = u.copy()
        u[self.i_u] = v
        for sj, code in zip(s, self._split):
            for i, value in _channel_values(code, float(np.clip(sj, -1.0, 1.0)), min, max):
                u[i] = value
        return u

    def _newton_full(self, z, u, d, values, active):
        m = self.model
        keep = np.r_[np.ones(m.nx + 1, dtype=bool), np.ones(len(self.held), dtype=bool)]
        keep[m.nx + 1 :] = active
        s_fixed = z[m.nx + 1 :].copy()

        def ev(zr):
            zz = np.r_[zr[: m.nx + 1], s_fixed]
            zz[m.nx + 1 :][active] = zr[m.nx + 1 :]
            R, J = self._full(zz, u, d, m.p, values)
            R, J = np.asarray(R).reshape(-1), np.asarray(J)
            return R[keep], J[np.ix_(keep, keep)]

        n_a = int(active.sum())
        lo, hi = np.r_[self.lower, -np.ones(n_a)], np.r_[self.upper, np.ones(n_a)]
        zr, ok, it, pinned = _newton(ev, z[keep], m.nx, lo, hi)
        zz = np.r_[zr[: m.nx + 1], s_fixed]
        zz[m.nx + 1 :][active] = zr[m.nx + 1 :]
        held_pinned = np.zeros(len(self.held), dtype=bool)
        held_pinned[active] = pinned[1:]
        return zz, ok, it, held_pinned

    def _bracket(self, u, d, values, x, s, active, iterations, t0):
        """Primary output at the primary input's two limits (held loops trimmed), then Brent."""
        m, iy = self.model, self.i_y[0]
        memo = {}
        state = {"x": x, "s": s, "it": iterations}

        def g(v):
            uu = u.copy()
            uu[self.i_u] = v
            xs, ss, sat, ok, n = self.held_state(uu, d, values, state["x"], state["s"])
            state["it"] += n
            if not ok:
                memo[v] = (np.nan, xs, ss, sat)
                return np.nan
            uu = self._inputs(uu, v, ss)
            val = m.output(xs, uu, d)[iy] - values[0]
            memo[v] = (val, xs, ss, sat)
            state["x"], state["s"] = xs, ss
            return val

        lo, hi = self.lower, self.upper
        g_lo, g_hi = g(lo), g(hi)
        # a limit without a steady state (temperatures beyond the model's range): pull it inwards
        for _ in range(6):
            if np.isfinite(g_lo) and np.isfinite(g_hi):
                break
            if not np.isfinite(g_hi):
                hi = 0.5 * (lo + hi)
                g_hi = g(hi)
            if not np.isfinite(g_lo):
                lo = 0.5 * (lo + hi)
                g_lo = g(lo)
        if not (np.isfinite(g_lo) and np.isfinite(g_hi)):
            return self._result("failed", x, self._inputs(u, self.lower, s), d, state["it"], t0,
                                "no steady state at a limit of the primary input")
        if g_lo * g_hi > 0:
            if abs(g_lo) < abs(g_hi):
                v = self.lower if lo == self.lower else lo
            else:
                v = self.upper if hi == self.upper else hi
            if v not in (self.lower, self.upper):  # the limit itself has no steady state: cannot say which side
                return self._result("failed", x, self._inputs(u, v, s), d, state["it"], t0,
                                    "no steady state at a limit of the primary input, and the target is not in between")
            val, xs, ss, sat = memo[v]
            return self._result("infeasible", xs, self._inputs(u, v, ss), d, state["it"], t0, side="above" if val < 0 else "below",
                                held=sat, s=ss)
        try:
            v = brentq(lambda v: np.nan_to_num(g(v)), lo, hi, xtol=1e-13, rtol=1e-15, maxiter=100)
        except (ValueError, RuntimeError) as exc:
            return self._result("failed", x, self._inputs(u, self.lower, s), d, state["it"], t0, f"bisection failed: {exc}")
        val, xs, ss, sat = memo.get(v) or (g(v), state["x"], state["s"], ())
        if not np.isfinite(val):
            return self._result("failed", xs, self._inputs(u, v, ss), d, state["it"], t0, "no steady state inside the limits")
        return self._result("ok", xs, self._inputs(u, v, ss), d, state["it"], t0, held=sat, s=ss)

    def _result(self, status, x, u, d, it, t0, message="", side="", held=(), s=None):
        y = self.model.output(x, u, d)
        return TrimResult(success=status == "ok", status=status, iterations=int(it), wall_s=time.perf_counter() - t0,
                          message=message, x=x, u=u, y=y, side=side, held_saturated=tuple(bool(h) for h in held),
                          s=None if s is None else np.asarray(s, dtype=float).copy())


def _newton(evaluate, z, nx, lower=None, upper=None, max_iter=MAX_ITER):
    """Damped Newton on ``R(z) = 0`` with backtracking on ``|R|``; a NaN residual halves the step.

    ``lower``/``upper`` (arrays over ``z[nx:]``) bound those variables loosely: a step is cut so
    it goes at most a little past them, keeping the iterate where the model is usually defined.
    A variable cut there on more than three iterations in a row has its solution beyond the bound:
    Newton stops. Returns ``(z, converged, iterations, pinned)`` with ``pinned`` the boolean mask
    over ``z[nx:]`` of the variables that stopped it (all False otherwise)."""
    R, J = evaluate(z)
    norm = _norm(R)
    n_v = len(z) - nx
    count = np.zeros(n_v, dtype=int)
    none = np.zeros(n_v, dtype=bool)
    for it in range(1, max_iter + 1):
        if _converged(R, z, nx):
            return z, True, it - 1, none
        try:
            step = -np.linalg.solve(J, R)
        except np.linalg.LinAlgError:
            step = -np.linalg.lstsq(J, R, rcond=None)[0]
        if not np.all(np.isfinite(step)):
            return z, False, it, none
        alpha = 1.0
        if lower is not None and n_v:
            cuts = _fractions_to_margin(z[nx:], step[nx:], lower, upper)
            alpha = float(cuts.min())
            count = np.where(cuts < 1.0, count + 1, 0)
            if np.any(count > 3):  # a solution beyond the bounds: leave it to the caller
                return z, False, it, count > 3
        for _ in range(30):
            z_new = z + alpha * step
            R_new, J_new = evaluate(z_new)
            n_new = _norm(R_new)
            if np.isfinite(n_new) and n_new <= (1 - 1e-4 * alpha) * norm:
                break
            alpha *= 0.5
        else:
            return z, False, it, none
        z, R, J, norm = z_new, R_new, J_new, n_new
    return z, _converged(R, z, nx), max_iter, none


def _fractions_to_margin(v, dv, lower, upper, margin=0.05):
    """Per variable, the largest alpha <= 1 keeping ``v + alpha dv`` inside the bounds widened by
    ``margin`` of their span (at least 1e-3)."""
    span = upper - lower
    lo, hi = lower - margin * span, upper + margin * span
    out = np.ones(len(v))
    up = (dv > 0) & (v + dv > hi)
    down = (dv < 0) & (v + dv < lo)
    out[up] = np.maximum((hi[up] - v[up]) / dv[up], 1e-3)
    out[down] = np.maximum((lo[down] - v[down]) / dv[down], 1e-3)
    return out


def _norm(R) -> float:
    return float(np.linalg.norm(R)) if np.all(np.isfinite(R)) else np.inf


def _converged(R, z, nx) -> bool:
    if not np.all(np.isfinite(R)):
        return False
    scale = 1.0 + float(np.max(np.abs(z[:nx]), initial=0.0))
    ok_f = float(np.max(np.abs(R[:nx]), initial=0.0)) <= TOL_F * scale
    ok_h = float(np.max(np.abs(R[nx:]), initial=0.0)) <= TOL_H
    return ok_f and ok_h


def _residual_function(model: Model, i_y: tuple, i_u: int, split: tuple, primary_free: bool) -> ca.Function:
    """With the primary free: ``(z = [x; v; s], u, d, p, targets) -> (R, dR/dz)``,
    ``R = [f; h_primary - t_0; h_held - t_held]``. Without: ``(x, u, d, p, t_held, s) ->
    (R, dR/d[x; s])``, ``R = [f; h_held - t_held]`` with the primary input as given in ``u``."""

    def build():
        x, u, d, p = symbols(model)
        sym = type(x)
        s = sym.sym("s", len(split))
        v = sym.sym("v", 1)
        parts = [u[i] for i in range(model.nu)]
        if primary_free:
            parts[i_u] = v
        for k, code in enumerate(split):
            for i, value in _channel_values(code, s[k], ca.fmin, ca.fmax):
                parts[i] = value
        uf = ca.vertcat(*parts)
        y = model.h(x, uf, d, p)
        target = sym.sym("target", len(i_y))
        R = ca.vertcat(model.f(x, uf, d, p), *[y[i] - target[k] for k, i in enumerate(i_y)])
        if primary_free:
            z = ca.vertcat(x, v, s)
            return ca.Function(casadi_name(model.name, "trim"), [z, u, d, p, target], [R, ca.jacobian(R, z)])
        zs = ca.vertcat(x, s)
        return ca.Function(casadi_name(model.name, "trim_held"), [x, u, d, p, target, s], [R, ca.jacobian(R, zs)])

    return cached(("trim", i_y, i_u, split, primary_free), model, build)


def _channel_inputs(h) -> tuple[str, ...]:
    return (h.valve, h.heater) if isinstance(h, SplitChannel) else (h.input,)


def _channel_code(h, input_names) -> tuple:
    """A held channel as plain numbers (a cache key): ``("split", iv, ih, v_lo, v_hi, h_lo, h_hi)``
    or ``("direct", i, lo, hi)``."""
    if isinstance(h, SplitChannel):
        return ("split", input_names.index(h.valve), input_names.index(h.heater), *map(float, h.valve_limits),
                *map(float, h.heater_limits))
    if isinstance(h, DirectChannel):
        return ("direct", input_names.index(h.input), *map(float, h.limits))
    raise ConfigError(f"a held channel must be a SplitChannel or DirectChannel, got {h!r}")


def _channel_values(code, s, fmin, fmax):
    """``(input index, value)`` pairs a held channel sets for its variable ``s``."""
    if code[0] == "split":
        _, iv, ih, vlo, vhi, hlo, hhi = code
        return ((iv, vhi + fmin(s, 0) * (vhi - vlo)), (ih, hlo + fmax(s, 0) * (hhi - hlo)))
    _, i, lo, hi = code
    return ((i, lo + (s + 1) * 0.5 * (hi - lo)),)
