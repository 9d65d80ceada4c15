"""Optimal control by direct multiple shooting: the thesis's Appendix A.2, made to solve.

For a :class:`~tmscal.models.protocol.Model` ``dx/dt = f(x, u, d)``, ``y = h(x, u, d)`` and a horizon
``T`` of ``N`` intervals of ``Δt = T/N``, the NLP is

    min_w   J / T,   J = Σ_k Δt·[Σ_j w_j (y_j(x_{k+1}, u_k, d_k) − r_{j,k})² + Σ_i e_i (u_{k,i}/s_i)^p]
                       + Σ_k Σ_i m_i ((u_{k,i} − u_{k−1,i})/s_i)²                          (3.7 and extras)
    s.t.    x_0 = x̂_0,   x_{k+1} = F(x_k, u_k, d_k)                          (3.9: equalities)
            x_lo ≤ x_k ≤ x_hi (k ≥ 1),  u_lo ≤ u_k ≤ u_hi,  y_lo ≤ y(x_{k+1}, u_k, d_k) ≤ y_hi

over ``w = [x_0 u_0 x_1 u_1 … x_{N−1} u_{N−1} x_N]`` (3.8), with ``F`` ``M`` RK4 steps of ``Δt/M`` and
``u_{−1}`` the previous input. A.2's ``lbg = [lbw; 0; 0]`` set the continuity constraints' bounds
from the variables' bounds (a bug: they are equalities, ``lbg = ubg = 0``).

What makes it solve where the thesis's did not:

- **M from the eigenvalues** of ``df/dx`` over the operating box (:func:`choose_ocp_substeps`),
  so RK4 is stable at ``Δt``: the thesis's "N ≥ 2T" was an explicit integrator unstable on the
  fast states (actuator lags, small coolant volumes), not a property of the problem.
- **Scaling**: every state, input and constrained output is an affine map of ``[0, 1]`` over its
  bounds, the continuity residuals are in those units, the objective is divided by ``T``.
- **An initial guess from a simulation** with the inputs held (not the initial state repeated).
- **Exact Hessian, assembled**: the constraint Jacobian, the objective gradient and the Hessian
  of the Lagrangian are assembled from per-interval CasADi functions (one ``map`` call each,
  their nonzeros scattered into the global sparsity by a fixed index map), instead of
  differentiating the whole NLP graph (``derivatives="casadi"``, kept for comparison).
- **Bounds where the model holds**: see :mod:`tmscal.control.ocp_bounds`.

The NLP and its solver are built **once**; the initial state, the disturbances and references
over the horizon and the previous input are NLP parameters, so a receding-horizon controller calls
:meth:`OCP.solve` every step with a primal-dual warm start (:meth:`OCPResult.warm_start`,
:meth:`WarmStart.shifted`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp

from tmscal.errors import ConfigError
from tmscal.models.casadi_tools import cached
from tmscal.models.compiled import DEFAULT_FLAGS, compile_functions
from tmscal.models.protocol import Model
from tmscal.models.simulate import choose_substeps, eigenvalues, simulate
from tmscal.results import IPOPT_SUCCESS, SolveResult

IPOPT_DEFAULTS = {
    "hessian_approximation": "exact",
    "mu_strategy": "adaptive",
    "linear_solver": "mumps",
    "max_iter": 3000,
    "tol": 1e-8,
    "print_level": 0,
    "sb": "yes",
}
"""IPOPT options of :class:`OCP` (``options`` overrides any). An exact Hessian: Gauss-Newton did not
converge on these problems; adaptive μ took 3.5x fewer iterations than monotone (the issue's probe)."""

HESSIANS = ("exact", "gauss-newton", "limited-memory")
"""``OCP(hessian=...)``: the exact Hessian of the Lagrangian; Gauss-Newton (``2·JᵀWJ`` of the tracking
residuals, no constraint curvature: positive semidefinite); IPOPT's L-BFGS."""

WARM_START_OPTIONS = {
    "warm_start_init_point": "yes",
    "warm_start_bound_push": 1e-9,
    "warm_start_bound_frac": 1e-9,
    "warm_start_slack_bound_push": 1e-9,
    "warm_start_slack_bound_frac": 1e-9,
    "warm_start_mult_bound_push": 1e-9,
    "mu_init": 1e-4,
}
"""Added for a solve with a primal-dual warm start (a second solver over the same NLP)."""


@dataclass
class Cost:
    """The objective: tracking (3.7) plus optional actuator effort and input moves.

    Attributes
    ----------
    track : dict of str to float
        Output name -> weight ``w_j`` of ``(y_j − r_j)²`` (K² for temperatures), integrated over time.
    effort : dict of str to float
        Input name -> weight ``e_i`` of ``(u_i/s_i)^p`` per second (pump power follows speed³:
        ``p = 3``), i.e. what running the actuator at ``s_i`` costs in units of tracking error².
    effort_exponent : float
        ``p``.
    moves : dict of str to float
        Input name -> weight ``m_i`` of ``((u_k − u_{k−1})/s_i)²`` per interval.
    scale : dict of str to float
        Input name -> ``s_i`` (its full range); inputs not named use the OCP's bounds' range.
    energy : dict of str to float
        Output name -> price ``p_j`` of ``y_j`` per second: an output that is a power (kW) priced per
        kJ, so that what the actuators cost is what the model says they draw (e.g. a chiller's
        compressor power), integrated over time like the tracking.
    terminal_s : float
        A tail of ``terminal_s`` seconds after the horizon, priced: the inputs held at their last
        value, the stage cost (tracking and energy) over the tail taken as ``terminal_s`` times its
        value at the tail's midpoint state ``x_N + Φ·f(x_N, u_{N−1}, d_tail)``, with
        ``Φ = ∫_0^{τ/2} e^{Js} ds`` (an exponential-Euler step over half the tail, ``J = ∂f/∂x``: the
        fast modes go to their quasi-steady state, the slow ones move by ``(τ/2)·f``). ``Φ`` and
        ``d_tail`` are NLP parameters (:meth:`OCP.tail_parameters`): by default ``J`` at the OCP's
        first substep point and ``d_tail = d_{N−1}``; a receding-horizon controller passes them per
        solve, linearised where its plan ends. For a controller whose horizon is short against the
        plant's slow modes (a battery's quarter of an hour): without it, a plan does not see what a
        state reached at the horizon's end is worth later. 0: none.
    """

    track: dict[str, float] = field(default_factory=lambda: {"T_1": 1.0})
    effort: dict[str, float] = field(default_factory=dict)
    effort_exponent: float = 3.0
    moves: dict[str, float] = field(default_factory=dict)
    scale: dict[str, float] = field(default_factory=dict)
    energy: dict[str, float] = field(default_factory=dict)
    terminal_s: float = 0.0

    def check(self, model: Model) -> None:
        for what, names, known in (("track", self.track, model.output_names), ("effort", self.effort, model.input_names),
                                   ("moves", self.moves, model.input_names), ("energy", self.energy, model.output_names)):
            bad = [n for n in names if n not in known]
            if bad:
                raise ConfigError(f"cost.{what}: {bad} are not {'outputs' if what in ('track', 'energy') else 'inputs'} "
                                  f"of model {model.name!r} ({', '.join(known)})")
        if not self.track:
            raise ConfigError("cost.track names no output to track")
        if not (np.isfinite(self.terminal_s) and self.terminal_s >= 0):
            raise ConfigError(f"cost.terminal_s must be >= 0, got {self.terminal_s}")

    def input_scale(self, model: Model, u_lo, u_hi) -> np.ndarray:
        """``s_i`` per input, shape (n_u,)."""
        out = []
        for i, name in enumerate(model.input_names):
            s = self.scale.get(name, u_hi[i] - u_lo[i])
            if not (np.isfinite(s) and s > 0):
                if name in self.effort or name in self.moves:
                    raise ConfigError(f"cost: input {name!r} has no finite range; give cost.scale[{name!r}]")
                s = 1.0
            out.append(float(s))
        return np.array(out)


def cost_weights(cost: Cost, model: Model):
    """``(w_track (n_track,), track_index (n_track,), e (n_u,), m (n_u,))`` in the model's order."""
    idx = np.array([model.output_names.index(n) for n in cost.track], dtype=int)
    w = np.array(list(cost.track.values()), dtype=float)
    e = np.array([cost.effort.get(n, 0.0) for n in model.input_names], dtype=float)
    m = np.array([cost.moves.get(n, 0.0) for n in model.input_names], dtype=float)
    return w, idx, e, m


def energy_weights(cost: Cost, model: Model):
    """``(p (n_e,), energy_index (n_e,))``: the prices of :attr:`Cost.energy` and their outputs."""
    return (np.array(list(cost.energy.values()), dtype=float),
            np.array([model.output_names.index(n) for n in cost.energy], dtype=int))


def evaluate_cost(cost: Cost, model: Model, dt: float, y_track, u, r, u_prev, s, y_energy=None, y_tail=None) -> dict:
    """The objective's terms ``{tracking, effort, moves, energy, terminal, total}`` of a trajectory.

    Parameters
    ----------
    cost : Cost
    model : Model
        Names the inputs' order.
    dt : float
    y_track : array_like, shape (N, n_track)
        The tracked outputs at the end of each interval, in ``cost.track`` order.
    u : array_like, shape (N, n_u)
    r : array_like, shape (N, n_track)
    u_prev : array_like, shape (n_u,)
    s : array_like, shape (n_u,)
        Each input's scale (:meth:`Cost.input_scale`).
    y_energy : array_like, shape (N, n_e), optional
        The priced outputs (:attr:`Cost.energy` order) at the end of each interval.
    y_tail : array_like, shape (n_y,), optional
        All outputs at the tail's midpoint (:attr:`Cost.terminal_s`).
    """
    w, _, e, m = cost_weights(cost, model)
    y_track, u, r = (np.asarray(a, dtype=float) for a in (y_track, u, r))
    tracking = float(dt * np.sum(w * (y_track - r) ** 2))
    terminal = 0.0
    if y_tail is not None and cost.terminal_s > 0 and len(y_track):
        p, idx = energy_weights(cost, model)
        yt = np.asarray(y_tail, dtype=float)
        track_idx = [model.output_names.index(n) for n in cost.track]
        terminal = float(cost.terminal_s * (np.sum(w * (yt[track_idx] - r[-1]) ** 2) + np.sum(p * yt[idx])))
    effort = float(dt * np.sum(e * np.abs(u / s) ** cost.effort_exponent))
    du = np.diff(np.vstack([np.asarray(u_prev, dtype=float)[None, :], u]), axis=0) / s
    moves = float(np.sum(m * du**2))
    p, _ = energy_weights(cost, model)
    energy = float(dt * np.sum(p * np.asarray(y_energy, dtype=float))) if y_energy is not None and p.size else 0.0
    return {"tracking": tracking, "effort": effort, "moves": moves, "energy": energy, "terminal": terminal,
            "total": tracking + effort + moves + energy + terminal}


@dataclass
class Bounds:
    """Bounds of an OCP in the model's order (±inf where unbounded).

    Attributes
    ----------
    x_lo, x_hi : ndarray, shape (n_x,)
        States at nodes 1..N (the start is fixed).
    u_lo, u_hi : ndarray, shape (n_u,)
    y_lo, y_hi : ndarray, shape (n_y,)
        Path constraints on outputs at the end of each interval; an output named like a state
        is bounded through that state instead (the same inequality, as a bound on ``w``).
    """

    x_lo: np.ndarray
    x_hi: np.ndarray
    u_lo: np.ndarray
    u_hi: np.ndarray
    y_lo: np.ndarray
    y_hi: np.ndarray

    @classmethod
    def of_model(cls, model: Model) -> "Bounds":
        """The model's own signal bounds."""
        return cls(*model.bounds("states"), *model.bounds("inputs"), *model.bounds("outputs"))

    @classmethod
    def from_names(cls, model: Model, box: dict, *, base: "Bounds | None" = None) -> "Bounds":
        """``base`` (default: the model's bounds) intersected with ``box`` (name -> (lo, hi))."""
        b = base or cls.of_model(model)
        out = cls(*(a.astype(float).copy() for a in (b.x_lo, b.x_hi, b.u_lo, b.u_hi, b.y_lo, b.y_hi)))
        for names, lo, hi in ((model.state_names, out.x_lo, out.x_hi), (model.input_names, out.u_lo, out.u_hi),
                              (model.output_names, out.y_lo, out.y_hi)):
            for k, n in enumerate(names):
                if n in box:
                    a, z = box[n]
                    lo[k], hi[k] = max(lo[k], a), min(hi[k], z)
        return out

    def check(self, model: Model) -> None:
        for what, lo, hi, names in (("state", self.x_lo, self.x_hi, model.state_names),
                                    ("input", self.u_lo, self.u_hi, model.input_names),
                                    ("output", self.y_lo, self.y_hi, model.output_names)):
            if lo.shape != (len(names),) or hi.shape != (len(names),):
                raise ConfigError(f"OCP bounds: {what} bounds have shapes {lo.shape}, {hi.shape}, expected ({len(names)},)")
            bad = np.flatnonzero(~(lo <= hi))
            if bad.size:
                k = int(bad[0])
                raise ConfigError(f"OCP bounds: {what} {names[k]!r} has lower {lo[k]:g} > upper {hi[k]:g} (an empty range)")
        if not np.all(np.isfinite(self.u_lo) & np.isfinite(self.u_hi)):
            k = int(np.flatnonzero(~(np.isfinite(self.u_lo) & np.isfinite(self.u_hi)))[0])
            raise ConfigError(f"OCP bounds: input {model.input_names[k]!r} needs finite bounds")

    def to_dict(self, model: Model) -> dict:
        def pairs(names, lo, hi):
            return {n: [float(a), float(b)] for n, a, b in zip(names, lo, hi) if np.isfinite(a) or np.isfinite(b)}

        return {"states": pairs(model.state_names, self.x_lo, self.x_hi),
                "inputs": pairs(model.input_names, self.u_lo, self.u_hi),
                "outputs": pairs(model.output_names, self.y_lo, self.y_hi)}


# --- the RK4 sub-steps -----------------------------------------------------------------------
@dataclass
class SubstepChoice:
    """How M was chosen: the fewest RK4 sub-steps stable at every point checked."""

    substeps: int
    dt: float
    max_abs_eig: float
    where: str
    reason: str

    def to_dict(self) -> dict:
        return {"substeps": self.substeps, "dt": self.dt, "max_abs_eig": self.max_abs_eig, "where": self.where,
                "reason": self.reason}


def operating_points(model: Model, x0, d0, bounds: Bounds) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """Points where the fastest modes are looked for: the start, and the start with every input (and
    every actuator state ``<u>_act``) at its lower and at its upper bound, and at each corner of
    one input at a time."""
    x0, d0 = np.asarray(x0, float), np.asarray(d0, float)
    pts = []
    act = {i: model.state_names.index(f"{n}_act") for i, n in enumerate(model.input_names) if f"{n}_act" in model.state_names}

    def with_u(u, label):
        x = x0.copy()
        for i, k in act.items():
            x[k] = u[i]
        pts.append((label, x, u, d0))

    mid = 0.5 * (bounds.u_lo + bounds.u_hi)
    with_u(np.clip(x0[[act[i] for i in act]] if len(act) == model.nu else mid, bounds.u_lo, bounds.u_hi), "start")
    with_u(bounds.u_lo.copy(), "all inputs at lower bounds")
    with_u(bounds.u_hi.copy(), "all inputs at upper bounds")
    for i, n in enumerate(model.input_names):
        for side, val in (("lower", bounds.u_lo[i]), ("upper", bounds.u_hi[i])):
            u = bounds.u_hi.copy()
            u[i] = val
            with_u(u, f"{n} at {side}, others at upper")
    return pts


def choose_ocp_substeps(model: Model, dt: float, points) -> SubstepChoice:
    """The fewest RK4 sub-steps per interval ``dt`` stable (with margin) at every point, and at
    least the model's own (``meta["substeps"]`` per second, a plant's integration need)."""
    best, where, lam_max = 1, "", 0.0
    for label, x, u, d in points:
        lam = eigenvalues(model, x, u, d)
        m = choose_substeps(lam, dt)
        mag = float(np.max(np.abs(lam), initial=0.0))
        if m > best or (m == best and mag > lam_max):
            best, where, lam_max = m, label, max(lam_max, mag)
        lam_max = max(lam_max, mag)
    reason = (f"M = {best}: the fewest RK4 steps of Δt/M for which every eigenvalue λ of df/dx stays inside RK4's "
              f"stability region (with margin 0.8) at {len(points)} points of the input box (max |λ| = {lam_max:.3g} 1/s"
              f"{', at ' + where if where else ''}); Δt = {dt:g} s")
    own = model.meta.get("substeps")
    floor = math.ceil(float(own) * dt - 1e-9) if own else 1
    if floor > best:
        # a stable step can still overshoot at an RK4 stage: a pump lag commanded off passes below
        # 0 rpm at the last stage of a 2 s step, where the BEV plant's flows are NaN
        reason = (f"M = {floor}: the model's own {own:g} RK4 steps per second (meta substeps; the eigenvalues alone "
                  f"allow {best}: max |λ| = {lam_max:.3g} 1/s); Δt = {dt:g} s")
        best = floor
    return SubstepChoice(best, dt, lam_max, where, reason)


# --- warm starts and results -------------------------------------------------------------------
@dataclass
class WarmStart:
    """A primal-dual point of the NLP (scaled variables), as IPOPT returned it.

    Attributes
    ----------
    w : ndarray, shape (n_w,)
    lam_x : ndarray, shape (n_w,)
    lam_g : ndarray, shape (n_g,)
    """

    w: np.ndarray
    lam_x: np.ndarray
    lam_g: np.ndarray

    def shifted(self, ocp: "OCP", steps: int = 1) -> "WarmStart":
        """Shifted by ``steps`` intervals (for the next receding-horizon step): each node's values move
        ``steps`` nodes earlier, the last interval's are repeated at the end."""
        nb, N, nx = ocp.nx + ocp.nu, ocp.N, ocp.nx
        steps = min(int(steps), N)  # older than the horizon: every node is the last one's

        def shift_w(v):  # [x_k u_k] blocks, then x_N: the last block becomes [x_N u_{N-1}]
            blocks = v[: N * nb].reshape(N, nb)
            last = v[N * nb :]
            tail = np.repeat(np.r_[last, blocks[-1, nx:]][None, :], steps, axis=0)
            return np.r_[np.vstack([blocks[steps:], tail]).ravel(), last]

        def shift_g(v):  # the initial-state rows, then one block per interval
            blocks = v[nx:].reshape(N, ocp.ng_k)
            return np.r_[v[:nx], np.vstack([blocks[steps:], np.repeat(blocks[-1:], steps, axis=0)]).ravel()]

        return WarmStart(shift_w(self.w), shift_w(self.lam_x), shift_g(self.lam_g))


@dataclass(kw_only=True)
class OCPResult(SolveResult):
    """An OCP solve: IPOPT's raw ``return_status`` and the trajectories in physical units.

    Attributes
    ----------
    objective : float
        ``J`` (not divided by ``T``): the cost of the returned trajectory as the model predicts it.
    cost_terms : dict
        ``{tracking, effort, moves, total}`` of ``J``.
    t : ndarray, shape (N + 1,)
        Node times from 0.
    x : ndarray, shape (N + 1, n_x)
    u : ndarray, shape (N, n_u)
        Held over each interval.
    y : ndarray, shape (N + 1, n_y)
        ``h`` at each node (node k < N with ``u_k``, the last with ``u_{N−1}``).
    lam_continuity : ndarray, shape (N, n_x)
        Multipliers of the continuity constraints (scaled).
    lam_path : ndarray, shape (N, n_yc)
        Multipliers of the output path constraints.
    lam_x : ndarray, shape (n_w,)
        Multipliers of the bounds on ``w``.
    max_continuity : float
        Largest continuity residual of the returned point, in state units.
    warm : bool
        Whether the solve started from a warm start.
    options : dict
        The IPOPT options it ran with.
    relaxed : list of str
        Bounds relaxed to admit the start (:meth:`OCP.bounds_for`).
    """

    objective: float
    cost_terms: dict
    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    y: np.ndarray
    lam_continuity: np.ndarray
    lam_path: np.ndarray
    lam_x: np.ndarray
    max_continuity: float
    warm: bool
    options: dict
    w: np.ndarray = field(repr=False, default=None)
    lam_g: np.ndarray = field(repr=False, default=None)
    relaxed: list = field(default_factory=list)

    def warm_start(self) -> WarmStart:
        return WarmStart(self.w.copy(), self.lam_x.copy(), self.lam_g.copy())

    def to_dict(self) -> dict:
        """Scalars only, JSON-ready."""
        return {**SolveResult(self.success, self.status, self.iterations, self.wall_s, self.message).to_dict(),
                "objective": self.objective, "cost_terms": self.cost_terms, "max_continuity": self.max_continuity,
                "warm": self.warm, "relaxed": list(self.relaxed)}


# --- the problem -------------------------------------------------------------------------------
class OCP:
    """A direct-multiple-shooting OCP of a model, built once, solved many times.

    Parameters
    ----------
    model : Model
    horizon : float
        ``T`` in s.
    intervals : int
        ``N``.
    cost : Cost
    bounds : Bounds
    substeps : int, optional
        ``M``; chosen by :func:`choose_ocp_substeps` at ``substep_points`` when None.
    substep_points : list, optional
        ``(label, x, u, d)`` points for the choice (see :func:`operating_points`); default the
        model's own bounds' midpoint.
    scale : bool
        Scale states, inputs and constrained outputs to ``[0, 1]`` over their bounds (else unscaled:
        the thesis's formulation).
    derivatives : {"assembled", "casadi"}
        Jacobian, gradient and Hessian assembled from per-interval functions, or CasADi's own
        differentiation of the whole NLP.
    hessian : {"exact", "gauss-newton", "limited-memory"}
        The Hessian of the Lagrangian IPOPT gets (:data:`HESSIANS`); Gauss-Newton needs
        ``derivatives="assembled"``.
    options : dict, optional
        IPOPT options over :data:`IPOPT_DEFAULTS`.
    warm_options : dict, optional
        IPOPT options of a warm-started solve over :data:`WARM_START_OPTIONS` (and ``options``).
    jit : bool
        Compile the per-interval functions to C, cached on disk (:mod:`tmscal.models.compiled`; about
        13x faster to evaluate, tens of seconds to compile the first time); without a compiler they
        run in CasADi's virtual machine and :attr:`compile_report` says why.
    jit_flags : sequence of str

    Notes
    -----
    Parameters of the NLP: the initial state, the disturbances of each interval (held), the
    references at each interval's end and the previous input (for the first move), so
    :meth:`solve` never rebuilds anything.
    """

    def __init__(self, model: Model, *, horizon: float, intervals: int, cost: Cost, bounds: Bounds,
                 substeps: int | None = None, substep_points=None, scale: bool = True,
                 derivatives: str = "assembled", hessian: str = "exact", options: dict | None = None,
                 warm_options: dict | None = None, jit: bool = False,
                 jit_flags=DEFAULT_FLAGS):
        t0 = time.perf_counter()
        if not (horizon > 0 and int(intervals) >= 1):
            raise ConfigError(f"OCP: horizon must be > 0 and intervals >= 1, got T = {horizon}, N = {intervals}")
        if derivatives not in ("assembled", "casadi"):
            raise ConfigError(f"OCP: derivatives must be 'assembled' or 'casadi', got {derivatives!r}")
        if hessian not in HESSIANS:
            raise ConfigError(f"OCP: hessian must be one of {', '.join(HESSIANS)}, got {hessian!r}")
        if hessian == "gauss-newton" and derivatives != "assembled":
            raise ConfigError("OCP: hessian = 'gauss-newton' needs derivatives = 'assembled'")
        cost.check(model)
        bounds.check(model)
        self.model, self.T, self.N, self.cost, self.bounds = model, float(horizon), int(intervals), cost, bounds
        self.dt = self.T / self.N
        self.nx, self.nu, self.nd = model.nx, model.nu, model.nd
        self.scaled, self.derivatives, self.jit, self.jit_flags = bool(scale), derivatives, bool(jit), tuple(jit_flags)
        self.hessian = hessian
        if substeps is None:
            pts = substep_points or [("bounds midpoint", _mid(bounds.x_lo, bounds.x_hi, model.bounds("states")),
                                      0.5 * (bounds.u_lo + bounds.u_hi), np.zeros(model.nd))]
            self.substep_choice = choose_ocp_substeps(model, self.dt, pts)
        else:
            self.substep_choice = SubstepChoice(int(substeps), self.dt, float("nan"), "",
                                                f"M = {int(substeps)} given (Δt = {self.dt:g} s)")
        self.M = self.substep_choice.substeps
        self.tail = cost.terminal_s > 0
        self.tail_phi = self._tail_matrix(substep_points[0] if substep_points else None) if self.tail else None
        self.n_tail = self.nx * self.nx + self.nd if self.tail else 0
        self.options = {**IPOPT_DEFAULTS, **(options or {})}
        if hessian == "limited-memory":
            self.options["hessian_approximation"] = "limited-memory"
        self.warm_options = {**WARM_START_OPTIONS, **(warm_options or {})}
        self.track_w, self.track_idx, self.effort_w, self.move_w = cost_weights(cost, model)
        self.energy_p, self.energy_idx = energy_weights(cost, model)
        self.n_r = len(self.track_idx)
        self.s_u = cost.input_scale(model, bounds.u_lo, bounds.u_hi)
        self._set_scaling()
        self._build()
        self._solvers: dict[bool, ca.Function] = {}
        self.build_s = time.perf_counter() - t0

    def _tail_matrix(self, point, *, strict: bool = True) -> np.ndarray | None:
        """``Φ = ∫_0^{τ/2} e^{Js} ds`` with ``J = ∂f/∂x`` at ``point = (label, x, u, d)`` (default the
        bounds' midpoint), from the matrix exponential of ``[[J, I], [0, 0]]·τ/2``; shape (n_x, n_x).
        Not finite: :class:`ConfigError` (``strict``) or None."""
        from scipy.linalg import expm

        from tmscal.models.linearise import jacobian_function

        m, b = self.model, self.bounds
        if point is None:
            point = ("bounds midpoint", _mid(b.x_lo, b.x_hi, m.bounds("states")), 0.5 * (b.u_lo + b.u_hi), np.zeros(m.nd))
        _, x, u, d = point
        J = np.asarray(jacobian_function(m)(x, u, d, m.p)[2], dtype=float)
        nx = m.nx
        with np.errstate(all="ignore"):
            E = expm(np.block([[J, np.eye(nx)], [np.zeros((nx, 2 * nx))]]) * (0.5 * self.cost.terminal_s))
        phi = E[:nx, nx:]
        if not np.all(np.isfinite(phi)):
            if not strict:
                return None
            raise ConfigError(f"OCP: the terminal tail's matrix is not finite at {point[0]} (an unstable mode over "
                              f"{self.cost.terminal_s:g} s?); use a shorter cost.terminal_s")
        return phi

    def tail_parameters(self, x=None, u=None, d=None) -> np.ndarray | None:
        """The tail's NLP parameters ``[vec(Φ); d_tail]`` (:attr:`Cost.terminal_s`), shape (n_x² + n_d,):
        ``Φ`` linearised at ``(x, u, d)`` (the state, input and disturbance the plan ends with) and
        ``d_tail = d``. None without a tail, or when ``Φ`` is not finite there (the caller keeps the
        last good one)."""
        if not self.tail:
            return None
        d = np.zeros(self.nd) if d is None else np.asarray(d, float).reshape(self.nd)
        phi = self._tail_matrix(("plan end", np.asarray(x, float), np.asarray(u, float), d), strict=False)
        return None if phi is None else np.r_[phi.T.ravel(), d]

    # scaling -------------------------------------------------------------------------------
    def _set_scaling(self) -> None:
        b, m = self.bounds, self.model
        if self.scaled:
            self.x_off, self.x_sc = _affine(b.x_lo, b.x_hi, *m.bounds("states"))
            self.u_off, self.u_sc = _affine(b.u_lo, b.u_hi, b.u_lo, b.u_hi)
        else:
            self.x_off, self.x_sc = np.zeros(self.nx), np.ones(self.nx)
            self.u_off, self.u_sc = np.zeros(self.nu), np.ones(self.nu)
        states = set(m.state_names)
        self.yc_idx = np.array([k for k, n in enumerate(m.output_names)
                                if n not in states and (np.isfinite(b.y_lo[k]) or np.isfinite(b.y_hi[k]))], dtype=int)
        self.n_yc = len(self.yc_idx)
        if self.scaled:
            self.y_off, self.y_sc = _affine(b.y_lo[self.yc_idx], b.y_hi[self.yc_idx], b.y_lo[self.yc_idx], b.y_hi[self.yc_idx])
        else:
            self.y_off, self.y_sc = np.zeros(self.n_yc), np.ones(self.n_yc)

    # the NLP -----------------------------------------------------------------------------
    def _constants(self) -> np.ndarray:
        """What the per-interval functions take besides ``v`` and ``q``: step, scaling, weights and the
        model's parameters (inputs, not constants, so one compiled function serves every horizon,
        bound, weight and parameter set of a model)."""
        return np.concatenate([[self.dt, 1.0 / self.T], self.x_off, self.x_sc, self.u_off,
                               self.u_sc, self.y_off, self.y_sc, self.track_w, self.effort_w, self.s_u, self.model.p,
                               self.energy_p, [self.cost.terminal_s] if self.tail else []])

    def _interval_functions(self) -> dict:
        """Per-interval SX functions of ``v = [xs_k; us_k; xs_{k+1}]``, ``q = [d_k; r_k]`` and the
        constants: ``F -> ([c; yc], L)``, ``J = d[c; yc]/dv``, ``G = dL/dv``, ``H = triu ∇²(σL + λ·[c; yc])``."""
        m, nx, nu, nd, nyc, nr = self.model, self.nx, self.nu, self.nd, self.n_yc, self.n_r
        v = ca.SX.sym("v", 2 * nx + nu)
        q = ca.SX.sym("q", nd + nr + 1)
        k = ca.SX.sym("k", len(self._constants()) + self.n_tail)  # the tail's [vec(Φ); d_tail] last: NLP parameters
        parts, i = {}, 0
        for name, n in (("dt", 1), ("invT", 1), ("x_off", nx), ("x_sc", nx), ("u_off", nu), ("u_sc", nu),
                        ("y_off", nyc), ("y_sc", nyc), ("w", nr), ("e", nu), ("s", nu), ("p", len(m.p)),
                        ("price", len(self.energy_idx)), ("tau", int(self.tail)), ("phi", nx * nx if self.tail else 0),
                        ("d_tail", nd if self.tail else 0)):
            parts[name], i = k[i : i + n], i + n
        xs, us, xn_s = v[:nx], v[nx : nx + nu], v[nx + nu :]
        x = parts["x_off"] + parts["x_sc"] * xs
        u = parts["u_off"] + parts["u_sc"] * us
        xn = parts["x_off"] + parts["x_sc"] * xn_s
        d, r, tail = q[:nd], q[nd : nd + nr], q[nd + nr]  # tail: 1 on the last interval (Cost.terminal_s), else 0
        p = parts["p"]
        h = parts["dt"] / self.M
        xe = x
        for _ in range(self.M):
            k1 = m.f(xe, u, d, p)
            k2 = m.f(xe + h / 2 * k1, u, d, p)
            k3 = m.f(xe + h / 2 * k2, u, d, p)
            k4 = m.f(xe + h * k3, u, d, p)
            xe = xe + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        c = (xe - xn) / parts["x_sc"]
        y = m.h(xn, u, d, p)
        yc = (y[self.yc_idx.tolist()] - parts["y_off"]) / parts["y_sc"] if nyc else ca.SX(0, 1)
        err = y[self.track_idx.tolist()] - r
        L = parts["dt"] * ca.dot(parts["w"], err**2)
        if self.energy_idx.size:
            L += parts["dt"] * ca.dot(parts["price"], y[self.energy_idx.tolist()])
        if self.tail:
            d_tail = parts["d_tail"]
            x_mid = xn + ca.mtimes(ca.reshape(parts["phi"], nx, nx), m.f(xn, u, d_tail, p))
            y_mid = m.h(x_mid, u, d_tail, p)
            ell = ca.dot(parts["w"], (y_mid[self.track_idx.tolist()] - r) ** 2)
            if self.energy_idx.size:
                ell += ca.dot(parts["price"], y_mid[self.energy_idx.tolist()])
            L += tail * parts["tau"] * ell
        if np.any(self.effort_w):
            L += parts["dt"] * ca.dot(parts["e"], ca.constpow(ca.fabs(u / parts["s"]), float(self.cost.effort_exponent)))
        L = L * parts["invT"]
        gk = ca.vertcat(c, yc)
        lam = ca.SX.sym("lam", gk.numel())
        sigma = ca.SX.sym("sigma")
        if self.hessian == "gauss-newton":
            # 2·Jᵀ W J of the squared residuals, the effort's own (convex) curvature; no constraint
            # curvature and none of the priced outputs' (PSD, so IPOPT never regularises)
            Je = ca.jacobian(err, v)
            H = 2 * parts["dt"] * ca.mtimes(Je.T, ca.mtimes(ca.diag(parts["w"]), Je))
            if self.tail:
                Jm = ca.jacobian(y_mid[self.track_idx.tolist()], v)
                H += 2 * tail * parts["tau"] * ca.mtimes(Jm.T, ca.mtimes(ca.diag(parts["w"]), Jm))
            if np.any(self.effort_w):
                eff = parts["dt"] * ca.dot(parts["e"], ca.constpow(ca.fabs(u / parts["s"]), float(self.cost.effort_exponent)))
                H += ca.hessian(eff, v)[0]
            H = ca.triu(sigma * parts["invT"] * H)
        else:
            H = ca.triu(ca.hessian(sigma * L + ca.dot(lam, gk), v)[0])
        opts = {"cse": True}
        return {
            "F": ca.Function("ocp_interval", [v, q, k], [gk, L], opts),
            "J": ca.Function("ocp_interval_jac", [v, q, k], [ca.jacobian(gk, v)], opts),
            "G": ca.Function("ocp_interval_grad", [v, q, k], [ca.gradient(L, v)], opts),
            "H": ca.Function("ocp_interval_hess", [v, q, k, sigma, lam], [H], opts),
        }

    def _functions(self):
        """The per-interval functions (compiled when asked), built once per process for a model,
        sub-step count and structure: a sweep of horizons and bounds reuses them."""
        jit = self.jit and self.derivatives == "assembled"
        key = ("ocp-interval", self.M, self.hessian, tuple(self.yc_idx), tuple(self.track_idx), tuple(self.energy_idx), self.tail,
               bool(np.any(self.effort_w)), float(self.cost.effort_exponent), jit, self.jit_flags if jit else ())

        def build():
            fns = self._interval_functions()
            report = None
            if jit:
                compiled, report = compile_functions(fns, flags=self.jit_flags)
                fns.update({k: fn for k, fn in compiled.items() if fn is not None})
            return fns, report

        return cached(key, self.model, build)

    def _build(self) -> None:
        nx, nu, nd, N, nr = self.nx, self.nu, self.nd, self.N, self.n_r
        nb = nx + nu
        self.n_w = N * nb + nx
        self.ng_k = nx + self.n_yc
        self.n_g = nx + N * self.ng_k
        self.n_p = nx + N * nd + N * nr + nu + self.n_tail
        w = ca.MX.sym("w", self.n_w)
        P = ca.MX.sym("P", self.n_p)
        fns, self.compile_report = self._functions()
        self._fns = fns
        self._k = ca.DM(self._constants())
        if self.tail:  # the constants, then the tail's parameters from P
            self._k = ca.vertcat(self._k, P[self.n_p - self.n_tail :])
        V, Q = self._windows(w, P)
        G, L = fns["F"].map(N)(V, Q, self._k)
        x0 = P[:nx]
        g = ca.vertcat(w[:nx] - (x0 - self.x_off) / self.x_sc, ca.vec(G))
        f_move = self._move_cost(w, P)
        f = ca.sum2(L) + f_move
        nlp = {"x": w, "p": P, "f": f, "g": g}
        self._nlp = nlp
        self._custom = {}
        if self.derivatives == "assembled":
            self._custom = self._assembled(w, P, V, Q, g, f, f_move)
        self._f_fn = ca.Function("ocp_f", [w, P], [f])

    def _windows(self, w, P):
        nx, nu, nd, N, nr = self.nx, self.nu, self.nd, self.N, self.n_r
        nb = nx + nu
        Z = ca.reshape(w[: N * nb], nb, N)
        XN = w[N * nb :]
        Xnext = ca.horzcat(Z[:nx, 1:], XN) if N > 1 else XN
        V = ca.vertcat(Z, Xnext)
        D = ca.reshape(P[nx : nx + N * nd], nd, N)
        R = ca.reshape(P[nx + N * nd : nx + N * nd + N * nr], nr, N)
        tail = np.zeros((1, N))
        tail[0, -1] = 1.0
        return V, ca.vertcat(D, R, ca.DM(tail))

    def _move_cost(self, w, P):
        """``Σ_i m_i Σ_k ((u_k − u_{k−1})/s_i)² / T`` in the scaled variables."""
        nx, nu, N = self.nx, self.nu, self.N
        if not np.any(self.move_w):
            return ca.MX(0)
        nb = nx + nu
        U = ca.reshape(w[: N * nb], nb, N)[nx:, :]
        u_prev = P[self.n_p - self.n_tail - nu : self.n_p - self.n_tail]
        U0 = (u_prev - self.u_off) / self.u_sc
        dU = ca.horzcat(U[:, 0] - U0, U[:, 1:] - U[:, :-1]) if N > 1 else U[:, 0] - U0
        k = ca.DM(self.move_w * (self.u_sc / self.s_u) ** 2 / self.T)
        return ca.sum1(ca.sum2(ca.times(ca.repmat(k, 1, N), dU**2)))

    def _move_hessian(self) -> sp.coo_matrix:
        """The constant Hessian of :meth:`_move_cost` in ``w`` (upper triangle, COO)."""
        nx, nu, N = self.nx, self.nu, self.N
        nb = nx + nu
        rows, cols, vals = [], [], []
        k = self.move_w * (self.u_sc / self.s_u) ** 2 / self.T
        for i in range(nu):
            if k[i] == 0:
                continue
            idx = np.arange(N) * nb + nx + i
            diag = np.full(N, 4.0 * k[i])
            diag[-1] = 2.0 * k[i]
            rows += [idx, idx[:-1]]
            cols += [idx, idx[1:]]
            vals += [diag, np.full(N - 1, -2.0 * k[i])]
        if not rows:
            return sp.coo_matrix((self.n_w, self.n_w))
        return sp.coo_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(self.n_w, self.n_w))

    def _assembled(self, w, P, V, Q, g, f, f_move) -> dict:
        """``jac_g``, ``grad_f`` and ``hess_lag`` assembled from the per-interval functions."""
        nx, nu, N = self.nx, self.nu, self.N
        nb, ngk = nx + nu, self.ng_k
        fns = self._fns
        base = np.arange(N) * nb  # column of v_k's first entry in w
        # Jacobian of g: the identity of the initial-state rows, then each interval's block
        spJ = fns["J"].sparsity_out(0)
        jr, jc = _pattern(spJ)
        rows = np.concatenate([np.arange(nx), (nx + np.arange(N)[:, None] * ngk + jr[None, :]).ravel()])
        cols = np.concatenate([np.arange(nx), (base[:, None] + jc[None, :]).ravel()])
        spj, order = _ccs(rows, cols, self.n_g, self.n_w)
        JB = fns["J"].map(N)(V, Q, self._k)
        vals = ca.vertcat(ca.DM.ones(nx), _nz(JB))
        jac = ca.MX(spj, vals[order.tolist()])
        jac_g = ca.Function("nlp_jac_g", [w, P], [g, jac], ["x", "p"], ["g", "jac_g_x"])
        # gradient of f: per-interval gradients scattered (x_{k+1} is in blocks k and k+1)
        GB = fns["G"].map(N)(V, Q, self._k)
        head = ca.vertcat(ca.vec(GB[:nb, :]), ca.DM.zeros(nx))
        tail = ca.vertcat(ca.DM.zeros(nb), ca.vec(ca.vertcat(GB[nb:, :], ca.DM.zeros(nu, N))))[: self.n_w]
        grad = head + tail
        if np.any(self.move_w):
            grad = grad + ca.gradient(f_move, w)
        grad_f = ca.Function("nlp_grad_f", [w, P], [f, grad], ["x", "p"], ["f", "grad_f_x"])
        # Hessian of the Lagrangian (upper triangle): blocks summed where they overlap, plus moves
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        spH = fns["H"].sparsity_out(0)
        hr, hc = _pattern(spH)
        Hm = self._move_hessian()
        rows = np.concatenate([(base[:, None] + hr[None, :]).ravel(), Hm.row])
        cols = np.concatenate([(base[:, None] + hc[None, :]).ravel(), Hm.col])
        sph, S = _summing(rows, cols, self.n_w)
        LG = ca.reshape(lam_g[nx:], ngk, N)
        HB = fns["H"].map(N)(V, Q, self._k, lam_f, LG)
        contrib = ca.vertcat(_nz(HB), lam_f * ca.DM(Hm.data)) if Hm.nnz else _nz(HB)
        hess = ca.MX(sph, ca.mtimes(S, contrib))
        hess_lag = ca.Function("nlp_hess_l", [w, P, lam_f, lam_g], [hess], ["x", "p", "lam_f", "lam_g"],
                               ["triu_hess_gamma_x_x"])
        out = {"jac_g": jac_g, "grad_f": grad_f}
        if self.hessian != "limited-memory":
            out["hess_lag"] = hess_lag
        return out

    def solver(self, warm: bool = False) -> ca.Function:
        """The IPOPT solver (built on first use; a second one with warm-start options)."""
        if warm not in self._solvers:
            ipopt = {**self.options, **(self.warm_options if warm else {})}
            opts = {"ipopt": ipopt, "print_time": False, "error_on_fail": False, "calc_lam_p": False, **self._custom}
            self._solvers[warm] = ca.nlpsol(f"ocp{'_warm' if warm else ''}", "ipopt", self._nlp, opts)
        return self._solvers[warm]

    # solving -------------------------------------------------------------------------------
    def parameters(self, x0, d, r, u_prev=None, tail=None) -> np.ndarray:
        """The NLP's parameter vector ``[x0; d_0 … d_{N−1}; r_0 … r_{N−1}; u_prev]``, then with a tail
        its ``[vec(Φ); d_tail]`` (``tail``, :meth:`tail_parameters`; default :attr:`tail_phi` and ``d_{N−1}``)."""
        x0, d, r, u_prev = self._inputs(x0, d, r, u_prev)
        return np.concatenate([x0, d.reshape(-1), r.reshape(-1), u_prev, self._tail_vector(d, tail)])

    def _tail_vector(self, d, tail) -> np.ndarray:
        if not self.tail:
            return np.zeros(0)
        if tail is None:
            return np.r_[self.tail_phi.T.ravel(), d[-1] if self.nd else np.zeros(0)]
        tail = np.asarray(tail, dtype=float).reshape(-1)
        if tail.shape != (self.n_tail,) or not np.all(np.isfinite(tail)):
            raise ConfigError(f"OCP.solve: the tail's parameters must be {self.n_tail} finite numbers (vec(Φ), d_tail)")
        return tail

    def _inputs(self, x0, d, r, u_prev):
        N = self.N
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.shape != (self.nx,) or not np.all(np.isfinite(x0)):
            raise ConfigError(f"OCP.solve: x0 must be {self.nx} finite numbers ({', '.join(self.model.state_names)}), got {x0}")
        d = np.broadcast_to(np.asarray(d, dtype=float), (N, self.nd)) if self.nd else np.zeros((N, 0))
        r = np.broadcast_to(np.asarray(r, dtype=float), (N, self.n_r))
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(r))):
            raise ConfigError("OCP.solve: disturbances and references must be finite")
        u_prev = np.clip(np.asarray(u_prev, dtype=float).reshape(self.nu), self.bounds.u_lo, self.bounds.u_hi) \
            if u_prev is not None else 0.5 * (self.bounds.u_lo + self.bounds.u_hi)
        return x0, np.ascontiguousarray(d), np.ascontiguousarray(r), u_prev

    def bounds_for(self, x0, u_prev, d0):
        """``(lbw, ubw, lbg, ubg, relaxed)`` in the scaled NLP.

        Every bound is relaxed to admit the start (the initial state, and the outputs at it with
        the previous input) over the whole horizon: a start outside a box is what it is, and the
        model need not be able to leave it at once. ``relaxed`` names each bound relaxed, with the
        start's value.
        """
        b, N, nx = self.bounds, self.N, self.nx
        x_lo, x_hi = np.minimum(b.x_lo, x0), np.maximum(b.x_hi, x0)
        y0 = self.model.output(x0, u_prev, d0)[self.yc_idx] if self.n_yc else np.zeros(0)
        y_lo, y_hi = np.minimum(b.y_lo[self.yc_idx], y0), np.maximum(b.y_hi[self.yc_idx], y0)
        ynames = [self.model.output_names[k] for k in self.yc_idx]
        relaxed = [f"{n} {'lower' if v < lo else 'upper'} bound {lo if v < lo else hi:g} -> {v:g}"
                   for n, v, lo, hi in [*zip(self.model.state_names, x0, b.x_lo, b.x_hi),
                                        *zip(ynames, y0, b.y_lo[self.yc_idx], b.y_hi[self.yc_idx])] if v < lo or v > hi]
        xs_lo, xs_hi = (x_lo - self.x_off) / self.x_sc, (x_hi - self.x_off) / self.x_sc
        us_lo, us_hi = (b.u_lo - self.u_off) / self.u_sc, (b.u_hi - self.u_off) / self.u_sc
        free = np.full(nx, np.inf)
        lbw = np.concatenate([-free, us_lo, np.tile(np.r_[xs_lo, us_lo], N - 1), xs_lo])
        ubw = np.concatenate([free, us_hi, np.tile(np.r_[xs_hi, us_hi], N - 1), xs_hi])
        ys_lo, ys_hi = (y_lo - self.y_off) / self.y_sc, (y_hi - self.y_off) / self.y_sc
        lbg = np.concatenate([np.zeros(nx), np.tile(np.r_[np.zeros(nx), ys_lo], N)])
        ubg = np.concatenate([np.zeros(nx), np.tile(np.r_[np.zeros(nx), ys_hi], N)])
        return lbw, ubw, lbg, ubg, relaxed

    def guess(self, x0, d, u) -> np.ndarray:
        """A primal point from simulating the model with inputs ``u`` ((n_u,) held, or (N, n_u)),
        clipped into the bounds; scaled."""
        N = self.N
        u = np.clip(np.broadcast_to(np.asarray(u, dtype=float), (N, self.nu)), self.bounds.u_lo, self.bounds.u_hi)
        t = np.arange(N + 1) * self.dt
        sim = simulate(self.model, t, x0, np.vstack([u, u[-1:]]), np.vstack([d, d[-1:]]) if self.nd else None,
                       method="rk4", substeps=self.M, check_bounds=False)
        X = np.full((N + 1, self.nx), np.nan)
        X[: len(sim.t)] = sim.x
        X = np.where(np.isfinite(X), X, x0)  # a diverged simulation: the start held after it
        return self.pack(X, u, clip=True)

    def guess_from(self, t, x, u, d=None) -> np.ndarray:
        """A primal point (scaled) from a trajectory on another mesh or horizon (a coarser OCP's
        optimum, a shorter horizon's): states interpolated linearly at this OCP's nodes, each
        interval's input the source's over that interval's midpoint; past the source's horizon the
        last input held and the states simulated on from the source's last state.

        Parameters
        ----------
        t : array_like, shape (K + 1,)
            The source's node times from 0.
        x : array_like, shape (K + 1, n_x)
        u : array_like, shape (K, n_u)
            Held over each source interval.
        d : array_like, shape (N, n_d), optional
            This OCP's disturbances; needed only when its horizon is longer than the source's.
        """
        t, x, u = np.asarray(t, float), np.asarray(x, float), np.asarray(u, float)
        N, dt = self.N, self.dt
        k = np.clip(np.searchsorted(t, (np.arange(N) + 0.5) * dt, side="right") - 1, 0, len(u) - 1)
        U = u[k]
        tn = np.arange(N + 1) * dt
        n_in = int(np.searchsorted(tn, t[-1] + 1e-9 * dt, side="right"))
        X = np.empty((N + 1, self.nx))
        X[:n_in] = np.column_stack([np.interp(tn[:n_in], t, x[:, j]) for j in range(self.nx)])
        if n_in <= N:
            if self.nd and d is None:
                raise ConfigError("OCP.guess_from: the source is shorter than the horizon; give this OCP's disturbances d")
            k0 = n_in - 1
            dd = np.asarray(d, float)[k0:] if self.nd else None
            sim = simulate(self.model, tn[k0:] - tn[k0], X[k0], np.vstack([U[k0:], U[-1:]]),
                           np.vstack([dd, dd[-1:]]) if self.nd else None, method="rk4", substeps=self.M,
                           check_bounds=False)
            tailx = np.full((N + 1 - k0, self.nx), np.nan)
            tailx[: len(sim.t)] = sim.x
            X[k0:] = np.where(np.isfinite(tailx), tailx, X[k0])
        return self.pack(X, U, clip=True)

    def warm_start_from(self, res: OCPResult, d=None) -> WarmStart:
        """A primal-dual point from an optimum on another mesh or a shorter horizon (same bounds and
        scaling): the primal of :meth:`guess_from`; the continuity multipliers (a sampled costate,
        mesh-independent) interpolated at the node times; the bound and path multipliers (a density
        per interval) interpolated and scaled by the ratio of the interval lengths; past the source's
        horizon, zero."""
        w = self.guess_from(res.t, res.x, res.u, d)
        nx, nu, N, ratio = self.nx, self.nu, self.N, self.dt / float(res.t[1] - res.t[0])
        K = len(res.u)
        tn, tmid = np.arange(N + 1) * self.dt, (np.arange(N) + 0.5) * self.dt
        src_nodes, src_mid = res.t, 0.5 * (res.t[:-1] + res.t[1:])

        def at(t_new, t_src, v):  # (len(t_src), n) -> (len(t_new), n), zero past the source
            out = np.column_stack([np.interp(t_new, t_src, v[:, j]) for j in range(v.shape[1])]) if v.shape[1] \
                else np.zeros((len(t_new), 0))
            out[t_new > t_src[-1] + 1e-9 * self.dt] = 0.0
            return out

        nb = nx + nu
        lx = np.asarray(res.lam_x, float)
        LX = np.vstack([lx[: K * nb].reshape(K, nb)[:, :nx], lx[K * nb :][None, :]])
        LU = lx[: K * nb].reshape(K, nb)[:, nx:]
        lam_x = np.r_[np.hstack([at(tn[:-1], src_nodes, LX), at(tmid, src_mid, LU)]).ravel(),
                      at(tn[-1:], src_nodes, LX)[0]] * ratio
        cont = at(tn[1:], src_nodes[1:], np.asarray(res.lam_continuity, float))
        path = at(tn[1:], src_nodes[1:], np.asarray(res.lam_path, float)) * ratio
        lam_g = np.r_[np.asarray(res.lam_g, float)[:nx], np.hstack([cont, path]).ravel()]
        return WarmStart(w, lam_x, lam_g)

    def constant_guess(self, x0, u) -> np.ndarray:
        """The thesis's initial point: the initial state at every node, ``u`` at every interval."""
        N = self.N
        X = np.repeat(np.asarray(x0, float)[None, :], N + 1, axis=0)
        U = np.repeat(np.asarray(u, float).reshape(1, self.nu), N, axis=0)
        return self.pack(X, U, clip=False)

    def pack(self, X, U, clip: bool = False) -> np.ndarray:
        """``w`` (scaled) from states (N + 1, n_x) and inputs (N, n_u) in physical units."""
        Xs = (np.asarray(X, float) - self.x_off) / self.x_sc
        Us = (np.asarray(U, float) - self.u_off) / self.u_sc
        if clip:
            b = self.bounds
            Xs[1:] = np.clip(Xs[1:], (np.minimum(b.x_lo, X[0]) - self.x_off) / self.x_sc,
                             (np.maximum(b.x_hi, X[0]) - self.x_off) / self.x_sc)
            Us = np.clip(Us, (b.u_lo - self.u_off) / self.u_sc, (b.u_hi - self.u_off) / self.u_sc)
        return np.r_[np.hstack([Xs[:-1], Us]).ravel(), Xs[-1]]

    def unpack(self, w) -> tuple[np.ndarray, np.ndarray]:
        """States (N + 1, n_x) and inputs (N, n_u) in physical units from ``w``."""
        w = np.asarray(w, float).reshape(-1)
        nb = self.nx + self.nu
        blocks = w[: self.N * nb].reshape(self.N, nb)
        Xs = np.vstack([blocks[:, : self.nx], w[self.N * nb :][None, :]])
        return self.x_off + self.x_sc * Xs, self.u_off + self.u_sc * blocks[:, self.nx :]

    def solve(self, x0, d, r, u_prev=None, *, warm_start: WarmStart | None = None, guess=None,
              guess_inputs=None, tail=None) -> OCPResult:
        """Solve for the initial state ``x0`` (n_x,), disturbances ``d`` (N, n_d) or (n_d,) held over
        each interval, references ``r`` (N, n_r) or (n_r,) at each interval's end, previous input
        ``u_prev`` (n_u,).

        The initial point: ``warm_start`` (primal and dual), else ``guess`` (a ``w``), else a
        simulation with ``guess_inputs`` (default ``u_prev``, else the inputs' midpoints) held.
        ``tail``: the tail's parameters (:meth:`tail_parameters`; default :attr:`tail_phi` and ``d_{N−1}``).
        IPOPT's failures are results, never exceptions.
        """
        t0 = time.perf_counter()
        x0, d, r, u_prev = self._inputs(x0, d, r, u_prev)
        P = self.parameters(x0, d, r, u_prev, tail)
        lbw, ubw, lbg, ubg, relaxed = self.bounds_for(x0, u_prev, d[0] if self.nd else np.zeros(0))
        args = {"p": P, "lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": ubg}
        warm = warm_start is not None
        if warm:
            args.update(x0=np.clip(warm_start.w, lbw, ubw), lam_x0=warm_start.lam_x, lam_g0=warm_start.lam_g)
        elif guess is not None:
            args["x0"] = np.asarray(guess, float)
        else:
            args["x0"] = self.guess(x0, d, u_prev if guess_inputs is None else guess_inputs)
        solver = self.solver(warm)
        sol = solver(**args)
        stats = solver.stats()
        res = self._result(sol, stats, x0, d, r, u_prev, warm, time.perf_counter() - t0, P[self.n_p - self.n_tail :])
        res.relaxed = relaxed
        return res

    def _result(self, sol, stats, x0, d, r, u_prev, warm, wall, tail=None) -> OCPResult:
        status = str(stats.get("return_status", "unknown"))
        w = np.asarray(sol["x"]).reshape(-1)
        lam_g = np.asarray(sol["lam_g"]).reshape(-1)
        X, U = self.unpack(w)
        ok = np.all(np.isfinite(X)) and np.all(np.isfinite(U))
        Y = np.full((self.N + 1, self.model.ny), np.nan)
        if ok:
            hm = self.model.h.map(self.N + 1)
            Uy = np.vstack([U, U[-1:]])
            Dy = np.vstack([d, d[-1:]]) if self.nd else np.zeros((self.N + 1, 0))
            Y = np.asarray(hm(X.T, Uy.T, Dy.T, np.repeat(self.model.p[:, None], self.N + 1, axis=1))).T
        lam_blocks = lam_g[self.nx :].reshape(self.N, self.ng_k)
        g = np.asarray(sol["g"]).reshape(-1)
        cont = g[self.nx :].reshape(self.N, self.ng_k)[:, : self.nx] * self.x_sc
        y_tail = None
        if ok and self.tail:
            phi, d_tail = tail[: self.nx**2].reshape(self.nx, self.nx).T, tail[self.nx**2 :]
            x_mid = X[-1] + phi @ self.model.rhs(X[-1], U[-1], d_tail)
            y_tail = self.model.output(x_mid, U[-1], d_tail)
        terms = evaluate_cost(self.cost, self.model, self.dt, Y[1:, self.track_idx], U, r, u_prev, self.s_u,
                              Y[1:, self.energy_idx], y_tail) if ok else \
            {"tracking": math.nan, "effort": math.nan, "moves": math.nan, "energy": math.nan, "terminal": math.nan,
             "total": math.nan}
        iters = int(stats.get("iter_count", 0))
        return OCPResult(
            success=status in IPOPT_SUCCESS, status=status, iterations=iters, wall_s=wall,
            message=f"IPOPT {status} after {iters} iterations ({wall:.2f} s)",
            objective=float(terms["total"]), cost_terms=terms, t=np.arange(self.N + 1) * self.dt, x=X, u=U, y=Y,
            lam_continuity=lam_blocks[:, : self.nx], lam_path=lam_blocks[:, self.nx :],
            lam_x=np.asarray(sol["lam_x"]).reshape(-1), max_continuity=float(np.max(np.abs(cont), initial=0.0)),
            warm=warm, options=dict(self.options), w=w, lam_g=lam_g,
        )

    def describe(self) -> dict:
        """The NLP's size and settings, JSON-ready."""
        return {"horizon_s": self.T, "intervals": self.N, "dt": self.dt, "substeps": self.M,
                "substeps_reason": self.substep_choice.reason, "n_w": self.n_w, "n_g": self.n_g,
                "n_path_constraints": self.n_yc * self.N, "scaled": self.scaled, "derivatives": self.derivatives,
                "hessian": self.hessian, "compiled": self.compile_report.to_dict() if self.compile_report else None,
                "ipopt": dict(self.options), "ipopt_warm": {**self.options, **self.warm_options}, "build_s": self.build_s}


# --- helpers ---------------------------------------------------------------------------------
def _mid(lo, hi, model_bounds):
    """Midpoints of the bounds (the model's where these are infinite), else the finite side, else 0."""
    mlo, mhi = model_bounds
    a = np.where(np.isfinite(lo), lo, mlo)
    b = np.where(np.isfinite(hi), hi, mhi)
    out = np.zeros(len(a))
    both, only_a, only_b = np.isfinite(a) & np.isfinite(b), np.isfinite(a) & ~np.isfinite(b), ~np.isfinite(a) & np.isfinite(b)
    out[both] = 0.5 * (a[both] + b[both])
    out[only_a], out[only_b] = a[only_a], b[only_b]
    return out


def _affine(lo, hi, lo2, hi2):
    """``(offset, scale)`` mapping ``[0, 1]`` onto ``[lo, hi]`` (else the fallback interval, else (0, 1))."""
    lo, hi, lo2, hi2 = (np.asarray(a, float) for a in (lo, hi, lo2, hi2))
    a = np.where(np.isfinite(lo) & np.isfinite(hi), lo, np.where(np.isfinite(lo2) & np.isfinite(hi2), lo2, 0.0))
    b = np.where(np.isfinite(lo) & np.isfinite(hi), hi, np.where(np.isfinite(lo2) & np.isfinite(hi2), hi2, 1.0))
    sc = b - a
    sc = np.where(sc > 0, sc, np.maximum(np.abs(a), 1.0))
    return a, sc


def _pattern(spx: ca.Sparsity) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each nonzero of a CasADi sparsity, in its (column-major) order."""
    r, c = spx.get_triplet()
    return np.asarray(r, dtype=int), np.asarray(c, dtype=int)


def _ccs(rows, cols, n_rows, n_cols) -> tuple[ca.Sparsity, np.ndarray]:
    """The sparsity of distinct ``(rows, cols)`` and, per nonzero in its order, the entry it comes from."""
    order = np.lexsort((rows, cols))
    r, c = rows[order], cols[order]
    colind = np.searchsorted(c, np.arange(n_cols + 1))
    return ca.Sparsity(n_rows, n_cols, colind.tolist(), r.tolist()), order


def _summing(rows, cols, n) -> tuple[ca.Sparsity, ca.DM]:
    """The sparsity of the distinct ``(rows, cols)`` and the 0/1 matrix summing entries into its nonzeros."""
    key = cols.astype(np.int64) * n + rows
    uniq, inv = np.unique(key, return_inverse=True)  # sorted by column, then row: CasADi's order
    ur, uc = uniq % n, uniq // n
    colind = np.searchsorted(uc, np.arange(n + 1))
    spx = ca.Sparsity(n, n, colind.tolist(), ur.tolist())
    S = sp.csc_matrix((np.ones(len(key)), (inv, np.arange(len(key)))), shape=(len(uniq), len(key)))
    S.sum_duplicates()
    S.sort_indices()
    Sdm = ca.DM(ca.Sparsity(S.shape[0], S.shape[1], S.indptr.tolist(), S.indices.tolist()), S.data)
    return spx, Sdm


def _nz(m: ca.MX) -> ca.MX:
    """The nonzeros of ``m`` as a column, in CasADi's (column-major) order."""
    return ca.vec(m.nz[:])
