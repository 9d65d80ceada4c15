"""``nmpc``: receding-horizon optimal control on a nonlinear model, on the OCP core of :mod:`tmscal.control.ocp`.

Each sample the controller solves, per mode (:mod:`tmscal.control.predictive`), the
direct-multiple-shooting OCP of :class:`~tmscal.control.ocp.OCP` over ``N`` intervals of ``h = T/N``::

    min   Σ_k h·ℓ(x_{k+1}, u_k, d_k, r_k) + T_tail·ℓ(x_mid, u_{N−1}, d_{N−1}, r_N) + Σ_k Σ_i m_i ((u_{k,i} − u_{k−1,i})/s_i)²
    s.t.  x_0 = x̂,  x_{k+1} = F(x_k, u_k, d_k)          (RK4, M sub-steps chosen from the eigenvalues)
          u_lo ≤ u_k ≤ u_hi,  x_lo ≤ x_k ≤ x_hi          (the mode's trusted box; relaxed to admit x̂)
          y_lo ≤ y(x_{k+1}) ≤ y_hi                       (``limits``: path constraints on outputs)

with ``ℓ`` the run's stage cost (:class:`~tmscal.control.objective.Objective`: tracking and
priced power outputs), ``s_i`` each input's physical range (the move penalty is on inputs
normalised to [0, 1]) and a terminal cost for a tail of ``T_tail`` seconds after the horizon with
the last inputs held, its stage cost priced at the tail's midpoint ``x_mid = x_N + Φ·f(x_N, u_{N−1},
d_{N−1})``, ``Φ = ∫_0^{T_tail/2} e^{Js} ds`` (:attr:`tmscal.control.ocp.Cost.terminal_s`): a horizon
of minutes is short against a battery's time constant of a quarter of an hour, and without it the
plan does not see what cooling now is worth later (a tail on the last error alone, tried first,
left the plan never starting the chiller: within two minutes the battery barely responds).
``J`` (and the disturbance ``d_tail`` held over the tail) are NLP parameters: with
``tail_relinearise`` they are taken at every solve where the warm start's plan ends, since a ``Φ``
linearised once at the loop's first state extrapolates the plan's end state from the wrong
operating point (on the BEV's identified radiator model it promised the set point within the
tail, so the chiller mode never won a mode check).

The OCP is built once per mode on the first sample (CasADi functions, compiled to C and cached
on disk when a compiler is there), with ``x̂``, the previous input and the disturbance and
reference previews as parameters. Between samples the primal solution and the multipliers are
shifted by one interval (:meth:`~tmscal.control.ocp.WarmStart.shifted`) and the states rolled
out again from the new estimate under the shifted inputs, so the warm start satisfies every
continuity constraint; IPOPT then starts with a small barrier parameter (:data:`WARM_IPOPT`) and
needs a few iterations. A solve that fails lets the previous plan, shifted, act (counted).
``rti = true`` caps the warm-started iterations at ``rti_iterations``, the real-time-iteration
idea of acados; a step stopped there is reported as ``Maximum_Iterations_Exceeded`` (a failure:
its fallback acts), so the cap is for measuring what a bounded solve costs, not a default.
"""

from __future__ import annotations

import math
import time

import numpy as np

from tmscal.control.objective import Objective
from tmscal.control.ocp import OCP, Bounds, Cost, WarmStart, operating_points
from tmscal.control.predictive import Mode, PredictiveController
from tmscal.errors import ConfigError
from tmscal.models.compiled import compiler
from tmscal.models.simulate import step_function
from tmscal.results import SolveResult

WARM_IPOPT = {
    "max_iter": 100,
    "tol": 1e-5,
    "mu_strategy": "monotone",
    "mu_init": 1e-7,
    "warm_start_bound_push": 1e-7,
    "warm_start_mult_bound_push": 1e-7,
}
"""IPOPT options of a warm-started step over :data:`tmscal.control.ocp.IPOPT_DEFAULTS` and
:data:`~tmscal.control.ocp.WARM_START_OPTIONS` (a recipe's ``ipopt_warm`` table overrides any).
From a shifted and rolled-out optimum a monotone barrier starting at 1e-7 took 5 iterations
(median over the first 12 samples of the hot case on the bev-sindy chiller model, N = 60) where
IPOPT's adaptive μ from 1e-4 took 7 and the cold start 15; a tolerance of 1e-5 on the scaled NLP
(the objective divided by T) is far below what changes an input. A step needing more than 100
iterations is a failure: its fallback acts."""


TAIL_DISTURBANCES = ("last", "mean", "rms")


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
        Tail T_tail after the horizon, s (0: none; see the module docstring).
    tail_relinearise : bool
        Linearise the tail's ``Φ`` at every solve where the warm start's plan ends (``x_N``,
        ``u_{N−1}``, ``d_tail``) instead of once at the first state (see the module docstring).
    tail_disturbance : {"last", "mean", "rms"}
        The disturbance held over the tail, from the horizon's preview: its last sample, its mean,
        or its root mean square with the mean's sign (what keeps the mean of a term quadratic in
        it, a Joule heat ``I²R``, over the horizon).
    limits : dict, optional
        ``{name: (lo, hi)}`` on model states (bounds) or outputs (path constraints), ``None`` for no
        bound on a side.
    substeps : int, optional
        RK4 sub-steps per interval; default chosen from the model's eigenvalues at the first state
        and the box's corners (:func:`tmscal.control.ocp.operating_points`).
    ipopt : dict, optional
        IPOPT options of the first (cold) solve over :data:`tmscal.control.ocp.IPOPT_DEFAULTS`.
    ipopt_warm : dict, optional
        Options of the warm-started solves over :data:`WARM_IPOPT`.
    rti, rti_iterations
        Cap the warm-started iterations (see the module docstring).
    jit : bool or "auto"
        Compile the OCP's per-interval functions (``"auto"``: when a C compiler is found).
    preview, estimator, estimator_options, switch_margin, mode_check_s
        See :class:`~tmscal.control.predictive.PredictiveController`.
    """

    name = "nmpc"

    def __init__(self, objective: Objective, horizon_s: float, intervals: int, modes: list[Mode] | None = None, *,
                 move_weight=1.0, terminal_s: float = 0.0, tail_relinearise: bool = False,
                 tail_disturbance: str = "last", limits: dict | None = None,
                 substeps: int | None = None, ipopt: dict | None = None, ipopt_warm: dict | None = None,
                 rti: bool = False, rti_iterations: int = 3,
                 jit="auto", preview: bool = True, estimator: str = "measured", estimator_options: dict | None = None,
                 switch_margin: float = 0.01, mode_check_s: float = 0.0, name: str | None = None):
        super().__init__(objective, 1, modes, preview=preview, estimator=estimator,
                         estimator_options=estimator_options, switch_margin=switch_margin,
                         mode_check_s=mode_check_s)
        self.horizon_s = float(horizon_s)
        self.intervals = int(intervals)
        self.move_weight = move_weight
        self.terminal_s = float(terminal_s)
        self.tail_relinearise = bool(tail_relinearise)
        if tail_disturbance not in TAIL_DISTURBANCES:
            raise ConfigError(f"{name or self.name}: tail_disturbance must be one of {TAIL_DISTURBANCES}, got {tail_disturbance!r}")
        self.tail_disturbance = tail_disturbance
        self.limits = dict(limits or {})
        self.substeps = substeps
        self.ipopt = dict(ipopt or {})
        self.ipopt_warm = dict(ipopt_warm or {})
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
        self.jit_ = compiler() is not None if self.jit == "auto" else bool(self.jit)
        self.ocps_, self.warm_, self.build_s_, self.rollouts_, self.tail_ = {}, {}, {}, {}, {}
        self.tail_failed_ = 0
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

    def start(self, obs) -> None:
        """Build each mode's OCP (once) at the first state estimate and disturbance."""
        super().start(obs)
        for i, mode in enumerate(self.modes_):
            t0 = time.perf_counter()
            self.ocps_[i] = self._ocp(mode, self.estimators_[i].x_, self.estimators_[i].d_of(obs.d, obs.y))
            self.build_s_[mode.name] = time.perf_counter() - t0

    def _ocp(self, mode: Mode, x0, d0) -> OCP:
        m, sig = mode.model, self.signals_
        span = {n: sig.u_upper[sig.inputs.index(n)] - sig.u_lower[sig.inputs.index(n)] for n in m.input_names}
        mw = self.move_weight
        moves = {n: float(mw.get(n, 0.0) if isinstance(mw, dict) else mw) for n in m.input_names}
        cost = Cost(track=dict(self.objective.track), energy=dict(self.objective.energy), moves=moves,
                    scale={n: s for n, s in span.items() if np.isfinite(s) and s > 0}, terminal_s=self.terminal_s)
        y_lo, y_hi = np.full(m.ny, -np.inf), np.full(m.ny, np.inf)
        x_lo, x_hi = mode.x_lower.copy(), mode.x_upper.copy()
        for n, (a, b) in self.limits.items():
            a = -np.inf if a is None else float(a)
            b = np.inf if b is None else float(b)
            if n in m.state_names:
                i = m.state_names.index(n)
                x_lo[i], x_hi[i] = max(x_lo[i], a), min(x_hi[i], b)
            else:
                i = m.output_names.index(n)
                y_lo[i], y_hi[i] = a, b
        bounds = Bounds(x_lo, x_hi, mode.u_lower.copy(), mode.u_upper.copy(), y_lo, y_hi)
        pts = operating_points(m, np.asarray(x0, float), np.asarray(d0, float), bounds)
        warm = {**WARM_IPOPT, **self.ipopt_warm}
        if self.rti:
            warm["max_iter"] = self.rti_iterations
        return OCP(m, horizon=self.horizon_s, intervals=self.intervals, cost=cost, bounds=bounds, substeps=self.substeps,
                   substep_points=pts, options=dict(self.ipopt), warm_options=warm, jit=self.jit_)

    # -- the solve ---------------------------------------------------------------------------------
    def solve(self, index, x0, d, r, u_prev, k):
        ocp, N, per = self.ocps_[index], self.intervals, self.per_interval_
        d_int = d[np.minimum(np.arange(N) * per, len(d) - 1)]
        r_rows = r[:, self.r_index_]
        r_int = r_rows[np.minimum(np.arange(1, N + 1) * per, len(r_rows) - 1)]
        warm = self.warm_.get(index)
        start, guess = None, None
        if warm is not None and (k - warm[1]) // per < N:
            ws, k_prev = warm
            shift = (k - k_prev) // per
            rolled = self._rolled(index, ws.shifted(ocp, shift) if shift > 0 else ws, x0, d_int)
            if shift <= 1:
                start = rolled  # primal and dual: the last sample's optimum, one interval on
            else:
                guess = rolled.w  # a mode not solved for a while: its multipliers are stale, its plan a good guess
        elif ocp.tail and self.tail_relinearise:
            guess = ocp.guess(x0, d_int, np.clip(u_prev, ocp.bounds.u_lo, ocp.bounds.u_hi))
        tail = self._tail(index, start.w if start is not None else guess, d[: self.horizon_steps])
        res = ocp.solve(x0, d_int, r_int, u_prev, warm_start=start, guess=guess,
                        guess_inputs=np.clip(u_prev, ocp.bounds.u_lo, ocp.bounds.u_hi), tail=tail)
        if not res.success or not np.all(np.isfinite(res.u)):
            return np.zeros((0, len(u_prev))), math.inf, SolveResult(False, res.status, res.iterations, res.wall_s, res.message)
        self.warm_[index] = (res.warm_start(), k)
        plan = np.repeat(res.u, per, axis=0)
        return plan, float(res.objective), SolveResult(True, res.status, res.iterations, res.wall_s)

    def _tail(self, index, w, d) -> np.ndarray | None:
        """The tail's parameters for this solve (:meth:`~tmscal.control.ocp.OCP.tail_parameters`):
        ``Φ`` at the end of the initial point's plan ``w``, the disturbance held over the tail from
        the preview ``d`` (H, n_d). None (the OCP's default) without re-linearisation; the last good
        one when ``Φ`` is not finite there (counted in ``tail_failed``)."""
        ocp = self.ocps_[index]
        if not (ocp.tail and self.tail_relinearise):
            return None
        d = np.asarray(d, float)
        if self.tail_disturbance == "last" or not len(d):
            d_tail = d[-1] if len(d) else np.zeros(ocp.nd)
        elif self.tail_disturbance == "mean":
            d_tail = d.mean(axis=0)
        else:
            d_tail = np.sign(d.mean(axis=0)) * np.sqrt(np.mean(d**2, axis=0))
        X, U = ocp.unpack(w)
        tail = ocp.tail_parameters(X[-1], U[-1], d_tail)
        if tail is None:
            self.tail_failed_ += 1
            return self.tail_.get(index)
        self.tail_[index] = tail
        return tail

    def _rolled(self, index, ws: WarmStart, x0, d_int) -> WarmStart:
        """``ws`` with its states re-simulated from ``x0`` under its (shifted) inputs: the shift leaves the
        first node at the old prediction and repeats the last one, both continuity violations
        that cost IPOPT iterations; the rolled-out point satisfies every continuity constraint."""
        ocp = self.ocps_[index]
        roll = self.rollouts_.get(index)
        if roll is None:
            m = ocp.model
            step = step_function(m, ocp.dt, ocp.M)
            roll = self.rollouts_[index] = step.mapaccum("rollout", ocp.N, [0], [0])
        X, U = ocp.unpack(ws.w)
        Xn = np.asarray(roll(x0, U.T, d_int.T, np.repeat(ocp.model.p[:, None], ocp.N, axis=1))).T
        if not np.all(np.isfinite(Xn)):
            return ws
        X = np.vstack([np.asarray(x0, float)[None, :], Xn])
        return WarmStart(ocp.pack(X, U), ws.lam_x, ws.lam_g)

    def info(self) -> dict:
        ocps = getattr(self, "ocps_", {})
        modes = getattr(self, "modes_", [])
        return {
            **super().info(),
            "type": "nmpc",
            "horizon_s": self.horizon_s,
            "intervals": self.intervals,
            "interval_s": getattr(self, "h_", None),
            "move_weight": self.move_weight,
            "terminal_s": self.terminal_s,
            "tail_relinearise": self.tail_relinearise,
            "tail_disturbance": self.tail_disturbance,
            "tail_failed": getattr(self, "tail_failed_", 0),
            "limits": {k: list(v) for k, v in self.limits.items()},
            "jit": getattr(self, "jit_", None),
            "ocp": {modes[i].name: o.describe() for i, o in ocps.items()},
            "ipopt": next(iter(ocps.values())).options if ocps else None,
            "ipopt_warm": next(iter(ocps.values())).describe()["ipopt_warm"] if ocps else None,
            "build_s": getattr(self, "build_s_", {}),
        }
