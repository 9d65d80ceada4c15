"""Trim: the steady state of a model that holds outputs at targets with some of its inputs.

Given the fixed inputs and the disturbances, :class:`Trim` solves ::

    f(x, u, d; p) = 0,        h_j(x, u, d; p) = target_j      (j = 1 .. n_free)

for the state ``x`` and the free inputs ``u_free`` (as many as targets) by damped Newton on
``z = [x; u_free]`` with CasADi's Jacobian. This is the "setting -> steady state" solver of the
fitness method: a candidate setting fixes the slow actuator, the fast one is trimmed so the
output sits on its setpoint. A target the free inputs cannot reach inside their bounds is
reported as infeasible with its side (``"above"``: the target is above what the bounded inputs
reach, ``"below"``: under it), decided from the steady state at the bound, so a monotonic
input-output map (the fitness method's first assumption) classifies it correctly.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tmscal.errors import ConfigError
from tmscal.models.casadi_tools import cached, symbols
from tmscal.models.protocol import Model
from tmscal.results import SolveResult

MAX_ITER = 60
TOL_F = 1e-10
"""Convergence: max |f| (state units per s), relative to 1 + max |x|."""
TOL_H = 1e-8
"""Convergence: max |h - target| (output units)."""


@dataclass(kw_only=True)
class TrimResult(SolveResult):
    """A trimmed steady state.

    ``status``: ``"ok"`` (feasible, converged), ``"infeasible"`` (the free inputs would leave
    their bounds; ``x`` and ``u`` are the steady state at the bound) or ``"failed"``.

    Attributes
    ----------
    x : ndarray, shape (n_x,)
    u : ndarray, shape (n_u,)
        All inputs, the free ones trimmed (or at the violated bound when infeasible).
    y : ndarray, shape (n_y,)
    side : str
        ``""`` when feasible, else ``"above"`` or ``"below"`` for the first target (see module).
    """

    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    side: str = ""

    @property
    def feasible(self) -> bool:
        return self.status == "ok"


class Trim:
    """Steady states of ``model`` with ``free`` inputs holding ``targets`` outputs.

    Parameters
    ----------
    model : Model
    targets : sequence of str
        Output names held at target values.
    free : sequence of str
        Input names solved for, one per target (the first free input holds the first target).
    bounds : sequence of (float, float), optional
        Allowed range of each free input; default the model's input bounds.
    """

    def __init__(self, model: Model, targets, free, bounds=None):
        self.model = model
        self.targets = list(targets)
        self.free = list(free)
        if len(self.targets) != len(self.free) or not self.free:
            raise ConfigError(f"trim needs one free input per target, got targets {self.targets} and free inputs {self.free}")
        try:
            self.i_y = [model.output_names.index(n) for n in self.targets]
            self.i_u = [model.input_names.index(n) for n in self.free]
        except ValueError as exc:
            raise ConfigError(
                f"trim of model {model.name!r}: {exc}; outputs {model.output_names}, inputs {model.input_names}"
            ) from None
        lo, hi = model.bounds("inputs")
        b = bounds if bounds is not None else [(lo[i], hi[i]) for i in self.i_u]
        self.lower = np.array([float(a) for a, _ in b])
        self.upper = np.array([float(c) for _, c in b])
        if np.any(~(self.lower < self.upper)):
            raise ConfigError(f"trim bounds must have lower < upper, got {list(zip(self.lower, self.upper))}")
        self._fn = _residual_function(model, tuple(self.i_y), tuple(self.i_u))
        self._fx = _state_residual_function(model)

    def solve(self, u, d, values, x_guess, u_guess=None) -> TrimResult:
        """Trim at inputs ``u`` (n_u,) (free entries are the start guess unless ``u_guess``),
        disturbances ``d`` (n_d,), target ``values`` (n_free,), from state guess ``x_guess`` (n_x,)."""
        t0 = time.perf_counter()
        m = self.model
        u = np.asarray(u, dtype=float).reshape(m.nu).copy()
        d = np.asarray(d, dtype=float).reshape(m.nd)
        values = np.asarray(values, dtype=float).reshape(len(self.free))
        x = np.asarray(x_guess, dtype=float).reshape(m.nx).copy()
        if u_guess is not None:
            u[self.i_u] = u_guess
        u[self.i_u] = np.clip(u[self.i_u], self.lower, self.upper)
        z = np.r_[x, u[self.i_u]]
        z, ok, it = _newton(lambda z: self._eval(z, u, d, values), z, m.nx, self.lower, self.upper)
        x, uf = z[: m.nx], z[m.nx :]
        inside = np.all(uf >= self.lower - 1e-12) & np.all(uf <= self.upper + 1e-12)
        if ok and inside:
            u[self.i_u] = np.clip(uf, self.lower, self.upper)
            return self._result("ok", x, u, d, it, t0)
        if ok:  # converged outside the bounds: infeasible, at the bound each free input passed
            u[self.i_u] = np.clip(uf, self.lower, self.upper)
            return self._at_bound(u, d, values, x, it, t0)
        if len(self.free) == 1:  # Newton left the region where f is defined: bracket and bisect
            return self._bisect(u, d, values, x, it, t0)
        return self._result("failed", x, u, d, it, t0, f"Newton did not converge in {it} iterations")

    def _at_bound(self, u, d, values, x, it, t0):
        xb, ok, it_b = self.state(u, d, x)
        if not ok:
            return self._result("failed", xb, u, d, it + it_b, t0, "no steady state at the bound of the free inputs")
        y = self.model.output(xb, u, d)[self.i_y[0]]
        return self._result("infeasible", xb, u, d, it + it_b, t0, side="above" if values[0] > y else "below")

    def _bisect(self, u, d, values, x, it, t0):
        """One free input: steady outputs at both bounds, then bisection between them."""
        m, j, i = self.model, self.i_u[0], self.i_y[0]
        trial = u.copy()

        def output_at(v, x_start):
            trial[j] = v
            xs, ok, n = self.state(trial, d, x_start)
            return (m.output(xs, trial, d)[i] - values[0] if ok else np.nan), xs, n

        g_lo, x_lo, n1 = output_at(self.lower[0], x)
        g_hi, x_hi, n2 = output_at(self.upper[0], x)
        it += n1 + n2
        if not (np.isfinite(g_lo) and np.isfinite(g_hi)):
            return self._result("failed", x, u, d, it, t0, "no steady state at a bound of the free input")
        if np.sign(g_lo) == np.sign(g_hi) and g_lo != 0:
            u[j] = self.lower[0] if abs(g_lo) < abs(g_hi) else self.upper[0]
            return self._at_bound(u, d, values, x_lo if u[j] == self.lower[0] else x_hi, it, t0)
        a, b, xa = self.lower[0], self.upper[0], x_lo
        for _ in range(60):
            mid = 0.5 * (a + b)
            g, xm, n = output_at(mid, xa)
            it += n
            if not np.isfinite(g):
                return self._result("failed", x, u, d, it, t0, "no steady state inside the bounds of the free input")
            if np.sign(g) == np.sign(g_lo):
                a, g_lo, xa = mid, g, xm
            else:
                b = mid
            if abs(g) <= TOL_H or b - a <= 1e-13 * (self.upper[0] - self.lower[0]):
                break
        u[j] = mid
        return self._result("ok", xm, u, d, it, t0)

    def state(self, u, d, x_guess) -> tuple[np.ndarray, bool, int]:
        """The steady state ``f(x, u, d) = 0`` at fixed inputs: ``(x, converged, iterations)``."""
        m = self.model

        def ev(x):
            f, J = self._fx(x, u, d, m.p)
            return np.asarray(f).reshape(-1), np.asarray(J)

        x, ok, it = _newton(ev, np.asarray(x_guess, dtype=float).reshape(m.nx), m.nx, None, None)
        return x, ok, it

    def _eval(self, z, u, d, values):
        R, J = self._fn(z, u, d, self.model.p, values)
        return np.asarray(R).reshape(-1), np.asarray(J)

    def _result(self, status, x, u, d, it, t0, message="", side=""):
        y = self.model.output(x, u, d)
        return TrimResult(success=status == "ok", status=status, iterations=int(it), wall_s=time.perf_counter() - t0,
                          message=message, x=x, u=u.copy(), y=y, side=side)


def _newton(evaluate, z, nx, lower, upper, max_iter=MAX_ITER):
    """Damped Newton on ``R(z) = 0`` with backtracking on ``|R|``; a NaN residual halves the step.

    ``lower``/``upper`` (bounds of ``z[nx:]``) are not enforced (the solution may lie outside:
    infeasible), but a step is cut so it goes at most a little past them, keeping the iterate where
    the model is usually defined."""
    R, J = evaluate(z)
    norm = _norm(R)
    for it in range(1, max_iter + 1):
        if _converged(R, z, nx):
            return z, True, it - 1
        try:
            step = -np.linalg.solve(J, R)
        except np.linalg.LinAlgError:
            step = -np.linalg.lstsq(J, R, rcond=None)[0]
        if not np.all(np.isfinite(step)):
            return z, False, it
        alpha = 1.0
        if lower is not None and step.size > nx:
            alpha = min(alpha, _fraction_to_margin(z[nx:], step[nx:], lower, upper))
        for _ in range(30):
            z_new = z + alpha * step
            R_new, J_new = evaluate(z_new)
            n_new = _norm(R_new)
            if np.isfinite(n_new) and n_new <= (1 - 1e-4 * alpha) * norm:
                break
            alpha *= 0.5
        else:
            return z, False, it
        z, R, J, norm = z_new, R_new, J_new, n_new
    return z, _converged(R, z, nx), max_iter


def _fraction_to_margin(v, dv, lower, upper, margin=0.05):
    """Largest alpha <= 1 with ``v + alpha dv`` inside the bounds widened by ``margin`` of their span."""
    span = upper - lower
    lo, hi = lower - margin * span, upper + margin * span
    alpha = 1.0
    for vi, di, a, b in zip(v, dv, lo, hi):
        if di > 0 and vi + di > b:
            alpha = min(alpha, max((b - vi) / di, 1e-3))
        elif di < 0 and vi + di < a:
            alpha = min(alpha, max((a - vi) / di, 1e-3))
    return alpha


def _norm(R) -> float:
    return float(np.linalg.norm(R)) if np.all(np.isfinite(R)) else np.inf


def _converged(R, z, nx) -> bool:
    if not np.all(np.isfinite(R)):
        return False
    scale = 1.0 + float(np.max(np.abs(z[:nx]), initial=0.0))
    ok_f = float(np.max(np.abs(R[:nx]), initial=0.0)) <= TOL_F * scale
    ok_h = float(np.max(np.abs(R[nx:]), initial=0.0)) <= TOL_H
    return ok_f and ok_h


def _residual_function(model: Model, i_y: tuple, i_u: tuple) -> ca.Function:
    """``(z, u, d, p, target) -> (R, dR/dz)`` with ``z = [x; u_free]``, ``R = [f; h_sel - target]``."""

    def build():
        x, u, d, p = symbols(model)
        sym = type(x)
        uf = sym.sym("uf", len(i_u))
        target = sym.sym("target", len(i_y))
        parts = [u[i] for i in range(model.nu)]
        for k, i in enumerate(i_u):
            parts[i] = uf[k]
        u_full = ca.vertcat(*parts)
        y = model.h(x, u_full, d, p)
        R = ca.vertcat(model.f(x, u_full, d, p), ca.vertcat(*[y[i] for i in i_y]) - target)
        z = ca.vertcat(x, uf)
        return ca.Function(f"{model.name}_trim", [z, u, d, p, target], [R, ca.jacobian(R, z)])

    return cached(("trim", i_y, i_u), model, build)


def _state_residual_function(model: Model) -> ca.Function:
    """``(x, u, d, p) -> (f, df/dx)``."""

    def build():
        x, u, d, p = symbols(model)
        f = model.f(x, u, d, p)
        return ca.Function(f"{model.name}_ss", [x, u, d, p], [f, ca.jacobian(f, x)])

    return cached(("steady",), model, build)
