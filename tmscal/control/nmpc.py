"""``nmpc``: receding-horizon optimal control on a nonlinear model, by direct multiple shooting and IPOPT.

Each sample the controller solves, per mode (:mod:`tmscal.control.predictive`)::

    min   Σ_{k<N} h·ℓ(x_{k+1}, u_k, d_k, r_{k+1}) + Σ_{k<N} ‖ũ_k − ũ_{k−1}‖²_W + T_tail·ℓ_track(x_N, r_N)
          + ρ₁ Σ s_k + ρ₂ Σ s_k²
    s.t.  x_0 = x̂,  x_{k+1} = F(x_k, u_k, d_k)            (RK4, M sub-steps per interval h = T/N)
          u_lo ≤ u_k ≤ u_hi                                (the mode's trusted input box)
          lo_i − s_k ≤ z_i(x_k) ≤ hi_i + s_k,  s_k ≥ 0      (state bounds of the box and output limits, soft)

with ``ũ = (u − u_lo)/(u_hi − u_lo)`` the inputs normalised to [0, 1] (the input-move penalty
``W`` is per normalised input), ``ℓ`` the run's stage cost (:class:`~tmscal.control.objective.Objective`)
and ``T_tail·ℓ_track(x_N)`` a terminal cost standing for the tracking error held over a tail
after the horizon (a horizon of minutes is short against a battery's time constant of a quarter
of an hour: without it the plan does not see what cooling now is worth later).

The NLP is built once per mode, on the first sample (states and inputs scaled, CasADi SX
expanded, optionally compiled), with ``x̂``, the previous input and the disturbance and
reference previews as parameters. Between samples the primal solution and the multipliers
(bounds and constraints) are shifted by one interval and warm-start IPOPT (``warm_start_init_point``),
which then needs a few iterations; a solve that fails lets the previous plan, shifted, act
(counted). ``rti = true`` caps IPOPT at ``rti_iterations`` per sample, the real-time-iteration
idea of acados: a warm-started Newton step or two per sample tracks the optimum as it moves.
"""

from __future__ import annotations

import math
import shutil
import time

import casadi as ca
import numpy as np

from tmscal.control.objective import Objective
from tmscal.control.predictive import Mode, PredictiveController
from tmscal.errors import ConfigError
from tmscal.models.simulate import choose_substeps, eigenvalues
from tmscal.results import IPOPT_SUCCESS, SolveResult

IPOPT_DEFAULTS = {
    "print_level": 0,
    "sb": "yes",
    "tol": 1e-6,
    "acceptable_tol": 1e-4,
    "acceptable_iter": 10,
    "max_iter": 200,
    "mu_strategy": "monotone",
    "mu_init": 1e-3,
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-8,
    "warm_start_slack_bound_push": 1e-8,
    "warm_start_mult_bound_push": 1e-8,
    "linear_solver": "mumps",
    "hessian_approximation": "exact",
}
"""IPOPT options (recorded in the run); a recipe's ``ipopt`` table overrides any of them. Monotone
μ from a small start suits a warm start near the optimum; the first, cold solve of a run uses
``mu_init = 0.1`` and adaptive μ."""


def _scales(lo: np.ndarray, hi: np.ndarray, default: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Offset and scale per variable: the box's centre and half width where it is finite."""
    fin = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
    off = np.where(fin, 0.5 * (lo + hi), 0.0)
    sc = np.where(fin, 0.5 * (hi - lo), default)
    return off, np.maximum(sc, 1e-9)


class NMPC(PredictiveController):
    """Nonlinear MPC by multiple shooting (see the module docstring).

    Parameters
    ----------
    objective : Objective
    horizon_s : float
        Prediction horizon T, s.
    intervals : int
        Shooting intervals N; ``T/N`` must be a whole number of loop samples.
    modes : list of Mode, optional
    move_weight : float or dict
        Weight of the squared move of each normalised input per interval (one number for all, or
        per input name).
    terminal_s : float
        Tail T_tail of the terminal tracking cost, s (0: none).
    limits : dict, optional
        ``{name: (lo, hi)}`` on model outputs or states, soft (``None`` for no bound on a side).
    slack_weight : tuple of float
        ``(ρ₁, ρ₂)`` of the slack, per unit of normalised violation.
    substeps : int, optional
        RK4 sub-steps per interval; default chosen from the model's eigenvalues
        (:func:`tmscal.models.simulate.choose_substeps`) at the first state and the box corners.
    ipopt : dict, optional
        IPOPT options over :data:`IPOPT_DEFAULTS`.
    rti : bool
        Cap the warm-started iterations at ``rti_iterations`` (a solve that stops there reports
        ``Maximum_Iterations_Exceeded`` only if it is not within ``acceptable_tol``).
    jit : bool or "auto"
        Compile the NLP's functions with the C compiler (``"auto"``: when ``gcc`` is on PATH).
    preview, estimator, estimator_options, switch_margin
        See :class:`~tmscal.control.predictive.PredictiveController`.
    """

    name = "nmpc"

    def __init__(self, objective: Objective, horizon_s: float, intervals: int, modes: list[Mode] | None = None, *,
                 move_weight=1.0, terminal_s: float = 0.0, limits: dict | None = None, slack_weight=(100.0, 1000.0),
                 substeps: int | None = None, ipopt: dict | None = None, rti: bool = False, rti_iterations: int = 3,
                 jit="auto", preview: bool = True, estimator: str = "measured", estimator_options: dict | None = None,
                 switch_margin: float = 0.01, name: str | None = None):
        super().__init__(objective, 1, modes, preview=preview, estimator=estimator,
                         estimator_options=estimator_options, switch_margin=switch_margin)
        self.horizon_s = float(horizon_s)
        self.intervals = int(intervals)
        self.move_weight = move_weight
        self.terminal_s = float(terminal_s)
        self.limits = dict(limits or {})
        self.slack_weight = tuple(float(v) for v in slack_weight)
        self.substeps = substeps
        self.ipopt = dict(ipopt or {})
        self.rti = bool(rti)
        self.rti_iterations = int(rti_iterations)
        self.jit = jit
        if name:
            self.name = name

    # -- setup ------------------------------------------------------------------------------------
    def reset(self, model, dt, u0, signals):
        if not self.horizon_s > 0 or self.intervals < 1:
            raise ConfigError(f"{self.name}: horizon_s must be > 0 and intervals >= 1, got {self.horizon_s}, {self.intervals}")
        h = self.horizon_s / self.intervals
        self.per_interval_ = int(round(h / dt))
        if self.per_interval_ < 1 or not math.isclose(self.per_interval_ * dt, h, rel_tol=1e-9):
            raise ConfigError(f"{self.name}: the interval T/N = {h:g} s must be a whole number of loop samples ({dt:g} s)")
        self.horizon_steps = self.intervals * self.per_interval_
        self.h_ = h
        self.ipopt_options_ = {**IPOPT_DEFAULTS, **self.ipopt}
        self.jit_ = bool(shutil.which("gcc")) if self.jit == "auto" else bool(self.jit)
        self.solvers_ = {}
        self.build_s_ = {}
        super().reset(model, dt, u0, signals)

    def prepare(self, index, mode):
        m = mode.model
        if isinstance(self.move_weight, dict):
            unknown = set(self.move_weight) - set(m.input_names)
            if unknown:
                raise ConfigError(f"{self.name}: move_weight names {sorted(unknown)}, not inputs of {m.name!r} {m.input_names}")
        unknown = [n for n in self.limits if n not in m.output_names and n not in m.state_names]
        if unknown:
            raise ConfigError(f"{self.name}: limits name {unknown}, which model {m.name!r} neither outputs nor has as states")
        if np.any(~np.isfinite(mode.u_lower)) or np.any(~np.isfinite(mode.u_upper)) or np.any(mode.u_upper <= mode.u_lower):
            raise ConfigError(f"{self.name}: mode {mode.name!r} needs finite input bounds with lower < upper, "
                              f"got {mode.u_lower} … {mode.u_upper}")
        self.solvers_[index] = None  # built on the first sample, when the state and disturbances are known

    def start(self, obs) -> None:
        super().start(obs)
        for i, mode in enumerate(self.modes_):
            t0 = time.perf_counter()
            self.solvers_[i] = self._build(mode, self.estimators_[i].x_, self.estimators_[i].d_of(obs.d, obs.y))
            self.build_s_[mode.name] = time.perf_counter() - t0

    def _substeps(self, mode: Mode, x0, d0) -> int:
        if self.substeps is not None:
            return int(self.substeps)
        lam = [eigenvalues(mode.model, x0, u, d0) for u in (mode.u_lower, mode.u_upper, 0.5 * (mode.u_lower + mode.u_upper))]
        return choose_substeps(np.concatenate(lam), self.h_)

    def _build(self, mode: Mode, x0: np.ndarray, d0: np.ndarray) -> "_Transcription":
        return _Transcription(self, mode, self._substeps(mode, x0, d0))

    # -- the solve ---------------------------------------------------------------------------------
    def solve(self, index, x0, d, r, u_prev, k):
        return self.solvers_[index].solve(x0, d, r[:, self.r_index_], u_prev, k)

    def info(self) -> dict:
        tr = [t for t in getattr(self, "solvers_", {}).values() if t is not None]
        return {
            **super().info(),
            "type": "nmpc",
            "horizon_s": self.horizon_s,
            "intervals": self.intervals,
            "interval_s": getattr(self, "h_", None),
            "substeps": {t.mode.name: t.M for t in tr},
            "move_weight": self.move_weight,
            "terminal_s": self.terminal_s,
            "limits": {k: list(v) for k, v in self.limits.items()},
            "slack_weight": list(self.slack_weight),
            "rti": self.rti,
            "rti_iterations": self.rti_iterations if self.rti else None,
            "jit": getattr(self, "jit_", None),
            "ipopt": getattr(self, "ipopt_options_", None),
            "build_s": getattr(self, "build_s_", {}),
            "n_variables": {t.mode.name: t.n_w for t in tr},
        }


class _Transcription:
    """One mode's NLP, its solver and its warm start."""

    def __init__(self, ctrl: NMPC, mode: Mode, M: int):
        self.ctrl, self.mode, self.M = ctrl, mode, int(M)
        m = mode.model
        N, h, nx, nu, nd = ctrl.intervals, ctrl.h_, m.nx, m.nu, m.nd
        obj = ctrl.objective
        self.N, self.nx, self.nu = N, nx, nu
        self.u_lo, self.u_span = mode.u_lower, mode.u_upper - mode.u_lower
        # state scaling from the trusted box (finite) or the model's bounds
        lo = np.where(np.isfinite(mode.x_lower), mode.x_lower, m.bounds("states")[0])
        hi = np.where(np.isfinite(mode.x_upper), mode.x_upper, m.bounds("states")[1])
        self.x_off, self.x_sc = _scales(lo, hi)
        track, energy = list(obj.track), list(obj.energy)
        n_r = len(track)
        iy = {n: i for i, n in enumerate(m.output_names)}
        ix = {n: i for i, n in enumerate(m.state_names)}

        # soft limits: the mode's state box and the controller's limits on outputs or states
        soft = []  # (kind, index, lo, hi, scale)
        for i in range(nx):
            if np.isfinite(mode.x_lower[i]) or np.isfinite(mode.x_upper[i]):
                soft.append(("x", i, mode.x_lower[i], mode.x_upper[i], self.x_sc[i]))
        for name, (a, b) in ctrl.limits.items():
            a = -np.inf if a is None else float(a)
            b = np.inf if b is None else float(b)
            kind, i = ("y", iy[name]) if name in iy else ("x", ix[name])
            soft.append((kind, i, a, b, (b - a) / 2 if np.isfinite(b - a) and b > a else 1.0))
        self.n_soft = len(soft)

        # per-interval functions in SX (built once), called N times from an MX NLP: CasADi then
        # differentiates each call through its own SX derivative functions, instead of expanding
        # the whole horizon into one expression graph
        sx, su, sd, sdn, sr, sxn = (ca.SX.sym(n, k) for n, k in (("x", nx), ("u", nu), ("d", nd), ("dn", nd),
                                                                 ("r", max(n_r, 1)), ("xn", nx)))
        p = ca.DM(m.p)
        xe, hs = sx, h / self.M
        for _ in range(self.M):
            k1 = m.f(xe, su, sd, p)
            k2 = m.f(xe + hs / 2 * k1, su, sd, p)
            k3 = m.f(xe + hs / 2 * k2, su, sd, p)
            k4 = m.f(xe + hs * k3, su, sd, p)
            xe = xe + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        F = ca.Function("F", [sx, su, sd], [xe], {"cse": True})
        yn = m.h(sxn, su, sdn, p)

        def stage_track(y, rk):
            return sum(obj.track[nm] * (y[iy[nm]] - rk[j]) ** 2 for j, nm in enumerate(track)) if track else ca.SX(0)

        L = ca.Function("L", [sxn, su, sdn, sr], [h * (stage_track(yn, sr) + sum(obj.energy[nm] * yn[iy[nm]] for nm in energy))],
                        {"cse": True})
        Vf = ca.Function("Vf", [sxn, su, sdn, sr], [ctrl.terminal_s * stage_track(yn, sr)], {"cse": True})
        soft_expr, soft_lo, soft_hi = [], [], []
        for kind, i, a, b, s in soft:
            z = sxn[i] if kind == "x" else yn[i]
            if np.isfinite(b):
                soft_expr.append((z - b) / s)
            if np.isfinite(a):
                soft_expr.append((a - z) / s)
        G = ca.Function("G", [sxn, su, sdn], [ca.vertcat(*soft_expr) if soft_expr else ca.SX(0, 1)], {"cse": True})
        n_g_soft = len(soft_expr)

        x0, up = ca.MX.sym("x0", nx), ca.MX.sym("u_prev", nu)
        D, R = ca.MX.sym("D", nd, N), ca.MX.sym("R", max(n_r, 1), N + 1)
        W, lbw, ubw, g, lbg, ubg = [], [], [], [], [], []
        J = 0
        mw = ctrl.move_weight
        move = np.array([mw.get(n, 0.0) for n in m.input_names]) if isinstance(mw, dict) else np.full(nu, float(mw))
        u_lo, u_span = ca.DM(self.u_lo), ca.DM(self.u_span)
        x_off, x_sc = ca.DM(self.x_off), ca.DM(self.x_sc)
        rho1, rho2 = ctrl.slack_weight
        xk, u_prev_n = x0, (up - u_lo) / u_span
        for k in range(N):
            Uk, Xn, Sk = ca.MX.sym(f"U{k}", nu), ca.MX.sym(f"X{k + 1}", nx), ca.MX.sym(f"S{k + 1}")
            W += [Uk, Xn, Sk]
            lbw += [np.zeros(nu), np.full(nx, -np.inf), [0.0]]
            ubw += [np.ones(nu), np.full(nx, np.inf), [np.inf]]
            uk = u_lo + u_span * Uk
            xn = x_off + x_sc * Xn
            dn = D[:, min(k + 1, N - 1)]
            g.append((F(xk, uk, D[:, k]) - xn) / x_sc)
            lbg.append(np.zeros(nx))
            ubg.append(np.zeros(nx))
            if n_g_soft:
                g.append(G(xn, uk, dn) - Sk)
                lbg.append(np.full(n_g_soft, -np.inf))
                ubg.append(np.zeros(n_g_soft))
            J += L(xn, uk, dn, R[:, k + 1]) + ca.sumsqr(ca.sqrt(ca.DM(move)) * (Uk - u_prev_n)) + rho1 * Sk + rho2 * Sk**2
            xk, u_prev_n = xn, Uk
        if ctrl.terminal_s > 0 and track:
            J += Vf(xk, uk, D[:, N - 1], R[:, N])
        self.per_block_w = nu + nx + 1
        self.per_block_g = nx + n_g_soft
        w = ca.vertcat(*W)
        P = ca.vertcat(x0, up, ca.vec(D), ca.vec(R))
        self.n_w, self.n_r = w.numel(), max(n_r, 1)
        self.J_scale = 1.0 / ctrl.horizon_s
        nlp = {"x": w, "p": P, "f": J * self.J_scale, "g": ca.vertcat(*g)}
        opts = {"print_time": False, "ipopt": dict(ctrl.ipopt_options_)}
        if ctrl.jit_:
            opts.update(jit=True, compiler="shell", jit_options={"flags": ["-O1"], "verbose": False})
        self._nlp = nlp
        self.solver = ca.nlpsol(f"nmpc_{mode.name}", "ipopt", nlp, opts)
        cold = {**opts, "ipopt": {**opts["ipopt"], "mu_init": 0.1, "mu_strategy": "adaptive", "warm_start_init_point": "no"}}
        self.cold_solver = ca.nlpsol(f"nmpc_{mode.name}_cold", "ipopt", nlp, cold)
        self.lbw, self.ubw = np.concatenate([np.ravel(v) for v in lbw]), np.concatenate([np.ravel(v) for v in ubw])
        self.lbg, self.ubg = np.concatenate([np.ravel(v) for v in lbg]), np.concatenate([np.ravel(v) for v in ubg])
        self.traj = ca.Function("traj", [w], [ca.reshape(w, self.per_block_w, N)])
        self.warm = None  # (w, lam_x, lam_g, k) of the last successful solve

    # -- warm start ----------------------------------------------------------------------------------
    def _initial_guess(self, x0, d, u_prev):
        """A cold start: the previous input held, the model simulated over the horizon."""
        m, N, h = self.mode.model, self.N, self.ctrl.h_
        un = np.clip((u_prev - self.u_lo) / self.u_span, 0.0, 1.0)
        u = self.u_lo + self.u_span * un
        blocks, x = [], np.asarray(x0, dtype=float)
        hs = h / self.M
        for k in range(N):
            dk = d[k]
            for _ in range(self.M):
                k1 = m.rhs(x, u, dk)
                k2 = m.rhs(x + hs / 2 * k1, u, dk)
                k3 = m.rhs(x + hs / 2 * k2, u, dk)
                k4 = m.rhs(x + hs * k3, u, dk)
                x = x + hs / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            if not np.all(np.isfinite(x)):
                x = np.asarray(x0, dtype=float)
            blocks += [un, (x - self.x_off) / self.x_sc, [0.0]]
        return np.concatenate([np.ravel(b) for b in blocks])

    def _shift(self, v, block, shift):
        """Shift per-interval blocks of ``v`` left by ``shift`` intervals, repeating the last."""
        if shift <= 0:
            return v
        B = v.reshape(self.N, block)
        shift = min(shift, self.N - 1)
        return np.vstack([B[shift:], np.repeat(B[-1:], shift, axis=0)]).ravel()

    def solve(self, x0, d_rows, r_rows, u_prev, k):
        ctrl, N, per = self.ctrl, self.N, self.ctrl.per_interval_
        d = d_rows[np.minimum(np.arange(N) * per, len(d_rows) - 1)]
        r = r_rows[np.minimum(np.arange(N + 1) * per, len(r_rows) - 1)] if r_rows.shape[1] else np.zeros((N + 1, 1))
        P = np.concatenate([x0, u_prev, d.T.ravel(order="F"), r.T.ravel(order="F")])
        t0 = time.perf_counter()
        args = dict(p=P, lbx=self.lbw, ubx=self.ubw, lbg=self.lbg, ubg=self.ubg)
        if self.warm is None:
            solver = self.cold_solver
            args["x0"] = self._initial_guess(x0, d, u_prev)
        else:
            w, lam_x, lam_g, k_prev = self.warm
            shift = (k - k_prev) // per
            solver = self.solver
            args.update(x0=self._shift(w, self.per_block_w, shift), lam_x0=self._shift(lam_x, self.per_block_w, shift),
                        lam_g0=self._shift(lam_g, self.per_block_g, shift))
            if ctrl.rti:
                solver = self._rti_solver()
        sol = solver(**args)
        stats = solver.stats()
        status = stats.get("return_status", "unknown")
        iters = int(stats.get("iter_count", 0))
        wall = time.perf_counter() - t0
        success = status in IPOPT_SUCCESS
        if ctrl.rti and self.warm is not None and status == "Maximum_Iterations_Exceeded":
            status = "RTI_Iterations_Reached"
            success = True
        w = np.asarray(sol["x"]).ravel()
        if not success or not np.all(np.isfinite(w)):
            return np.zeros((0, self.nu)), math.inf, SolveResult(False, status, iters, wall, stats.get("return_status", ""))
        self.warm = (w, np.asarray(sol["lam_x"]).ravel(), np.asarray(sol["lam_g"]).ravel(), k)
        U = np.asarray(self.traj(w))[: self.nu, :].T  # (N, nu) normalised
        plan = np.repeat(self.u_lo + self.u_span * U, per, axis=0)
        value = float(sol["f"]) / self.J_scale
        return plan, value, SolveResult(True, status, iters, wall)

    def _rti_solver(self):
        if getattr(self, "_rti", None) is None:
            ctrl = self.ctrl
            opts = {"print_time": False, "ipopt": {**ctrl.ipopt_options_, "max_iter": ctrl.rti_iterations}}
            if ctrl.jit_:
                opts.update(jit=True, compiler="shell", jit_options={"flags": ["-O1"], "verbose": False})
            self._rti = ca.nlpsol(f"nmpc_{self.mode.name}_rti", "ipopt", self._nlp, opts)
        return self._rti
