"""Fitness of actuator settings of an over-actuated loop (Vermillion, Sun & Butts, eqs. 28-35).

A loop holds one output (the engine outlet temperature) with a fast input (the mixing valve's
bypass ratio) and a slow one (the heater power). At an operating condition ``d0`` and setpoint,
every candidate setting puts the slow input on a grid level and trims the fast one so the output
sits on the setpoint at steady state (:class:`~tmscal.calibrate.trim.Trim`); a candidate whose fast
input falls outside its limits is dropped. From the steady state, four open-loop responses over a
horizon ``T`` (10 τ by default)::

    u+ / u-   every loop actuator stepped to the limit that raises / lowers the output
    d+ / d-   every condition disturbance stepped by its magnitude, in the direction that
              raises / lowers the output (clipped to the disturbance's range)

give the weighted integrals ``I(δy) = ∫_0^T w(t) δy(t) dt``, ``w(t) = exp(-t/τ)`` (32), of
``δy_u+ = y(u+) - y_ss``, ``δy_u- = y_ss - y(u-)`` (29, 30) and likewise for ``d`` (33, 34), and::

    F_r = min(I_u-, I_u+)                           (31)
    F_d = min(I_u- / I_d+, I_u+ / I_d-)             (35)
    F   = F_r · F_d^η                               (28)

The candidate of largest ``F`` is the optimal setting. "Raises" is decided by the sign of the
weighted gain at the candidate (:func:`_weighted_gains`; the method assumes no gain reversal). Everything here works on
any :class:`~tmscal.models.protocol.Model`; :func:`fitness_grid` spreads conditions over a
:class:`~tmscal.parallel.Executor`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tmscal.calibrate.trim import SplitChannel, Trim, state_guess
from tmscal.errors import ConfigError
from tmscal.models.casadi_tools import cached
from tmscal.models.compiled import jit_options
from tmscal.models.linearise import linearise
from tmscal.models.protocol import Model, casadi_name
from tmscal.models.simulate import choose_substeps, step_function
from tmscal.progress import Progress

CLASS_OFF, CLASS_ON, CLASS_BETWEEN = 0, 1, 2
MAX_RESPONSE = 1e3
"""A response moving the output further than this from its steady state has diverged (counted)."""
CLASS_NAMES = {CLASS_OFF: "S0", CLASS_ON: "S1", CLASS_BETWEEN: "S2"}


@dataclass(frozen=True)
class HeldLoop:
    """Another loop of the same model, held at its setpoint by its valve and heater in split range
    (§III: one loop designed at a time, the other's outlet at its setpoint; see
    :class:`~tmscal.calibrate.trim.SplitChannel`)."""

    output: str
    valve: str
    heater: str
    setpoint: float
    valve_limits: tuple[float, float] = (0.05, 0.95)
    heater_limits: tuple[float, float] = (0.0, 4.5)

    def channel(self) -> SplitChannel:
        return SplitChannel(self.output, self.valve, self.heater, self.valve_limits, self.heater_limits)


@dataclass(frozen=True)
class LoopSpec:
    """The signals of one over-actuated loop.

    Attributes
    ----------
    output : str
        The controlled output.
    fast, slow : str
        The fast input (trimmed to the setpoint) and the slow one (set on a grid).
    fast_limits, slow_limits : (float, float)
        Their usable ranges: candidates whose trimmed fast input falls outside ``fast_limits``
        are dropped; the ``u+``/``u-`` steps go to these limits.
    slow_levels : int
        Grid levels of the slow input over ``slow_limits`` (both ends included).
    condition : tuple of str
        The disturbances that make an operating condition ``d0``.
    steps : tuple of float
        Step magnitude of each condition disturbance for ``d+``/``d-`` (0: not stepped).
    directions : tuple of int, optional
        Per condition disturbance, +1 if increasing it raises the output, -1 if it lowers it,
        0 to decide at each candidate from the sign of its weighted gain. Fixed directions keep
        the fitness continuous over the candidates where a disturbance's effect changes sign
        (a speed step raises the heat and the flows: its net effect can be near zero).
    held : tuple of HeldLoop
        Other loops trimmed to their setpoints with their own inputs.
    """

    output: str
    fast: str
    slow: str
    fast_limits: tuple[float, float]
    slow_limits: tuple[float, float]
    condition: tuple[str, ...]
    steps: tuple[float, ...]
    slow_levels: int = 10
    held: tuple[HeldLoop, ...] = ()
    directions: tuple[int, ...] | None = None

    def levels(self) -> np.ndarray:
        """The slow input's candidate levels, shape (slow_levels,)."""
        return np.linspace(self.slow_limits[0], self.slow_limits[1], self.slow_levels)


@dataclass(frozen=True)
class FitnessSpec:
    """Settings of the fitness (defaults: the paper's η = 1, τ = 30 s, horizon 10 τ).

    ``substeps``: RK4 sub-steps per ``dt`` of the responses; None takes the model's own
    (``meta["substeps"]``, where its author states what is stable), else the fewest that are
    stable at each condition's runs. ``jit`` compiles the response function with the C compiler
    (about five times faster; a second or two to build per process)."""

    tau: float = 30.0
    eta: float = 1.0
    horizon_taus: float = 10.0
    dt: float = 1.0
    substeps: int | None = None
    jit: bool = False

    @property
    def horizon(self) -> float:
        return self.horizon_taus * self.tau

    @property
    def n_steps(self) -> int:
        return int(round(self.horizon / self.dt))


@dataclass
class FitnessProblem:
    """A model, one of its loops and the fitness settings, with defaults for everything a
    condition does not set. Picklable (a job item of :func:`fitness_grid`).

    Attributes
    ----------
    model : Model
    loop : LoopSpec
    spec : FitnessSpec
    u_default : ndarray, shape (n_u,)
        Inputs that are neither the loop's nor a held loop's stay here.
    d_default : ndarray, shape (n_d,)
        Disturbances outside ``loop.condition``.
    x_guess : ndarray, shape (n_x,), optional
        Start of the first trim of each condition; default every state at the setpoint.
    d_bounds : (ndarray, ndarray), optional
        Ranges the ``d+``/``d-`` steps are clipped to, shape (n_d,) each; default the model's.
    """

    model: Model
    loop: LoopSpec
    spec: FitnessSpec = field(default_factory=FitnessSpec)
    u_default: np.ndarray | None = None
    d_default: np.ndarray | None = None
    x_guess: np.ndarray | None = None
    d_bounds: tuple | None = None

    def __post_init__(self):
        m, lp = self.model, self.loop
        names = [lp.output] + [h.output for h in lp.held]
        missing = [n for n in names if n not in m.output_names]
        missing += [n for n in [lp.fast, lp.slow] + [v for h in lp.held for v in (h.valve, h.heater)] if n not in m.input_names]
        missing += [n for n in lp.condition if n not in m.disturbance_names]
        if missing:
            raise ConfigError(
                f"loop of model {m.name!r}: {missing} are not among its outputs {m.output_names}, "
                f"inputs {m.input_names} or disturbances {m.disturbance_names}"
            )
        if len(lp.steps) != len(lp.condition):
            raise ConfigError(f"loop: {len(lp.steps)} disturbance steps for {len(lp.condition)} condition disturbances")
        if lp.directions is not None and (len(lp.directions) != len(lp.condition) or any(v not in (-1, 0, 1) for v in lp.directions)):
            raise ConfigError(f"loop: directions {lp.directions} must give -1, 0 or +1 for each of {list(lp.condition)}")
        lo, hi = m.bounds("inputs")
        self.u_default = np.where(np.isfinite(lo), lo, 0.0) if self.u_default is None else np.asarray(self.u_default, float)
        self.d_default = np.zeros(m.nd) if self.d_default is None else np.asarray(self.d_default, float)
        self.x_guess = None if self.x_guess is None else np.asarray(self.x_guess, float)
        if self.d_bounds is None:
            self.d_bounds = m.bounds("disturbances")
        self.i_y = m.output_names.index(lp.output)
        self.i_fast = m.input_names.index(lp.fast)
        self.i_slow = m.input_names.index(lp.slow)
        self.i_cond = np.array([m.disturbance_names.index(n) for n in lp.condition], dtype=int)

    def trim(self) -> Trim:
        lp = self.loop
        return Trim(self.model, lp.output, lp.fast, lp.fast_limits, [h.channel() for h in lp.held])

    def disturbances(self, values) -> np.ndarray:
        """The full disturbance vector (n_d,) of a condition's ``values`` (n_condition,)."""
        d = self.d_default.copy()
        d[self.i_cond] = np.asarray(values, dtype=float).reshape(len(self.i_cond))
        return d


@dataclass
class ConditionFitness:
    """Fitness of every candidate setting at one condition.

    Attributes
    ----------
    condition : ndarray, shape (n_condition,)
    setpoint : float
    slow : ndarray, shape (n_levels,)
        Candidate slow-input levels.
    fast : ndarray, shape (n_levels,)
        Trimmed fast input (NaN where the trim failed).
    feasible : ndarray of bool, shape (n_levels,)
    I_u_plus, I_u_minus, I_d_plus, I_d_minus : ndarray, shape (n_levels,)
        Weighted response integrals (NaN where not feasible).
    F_r, F_d, F : ndarray, shape (n_levels,)
    best : int
        Index of the optimal candidate; -1 when none is feasible.
    side : str
        When none is feasible: ``"above"`` (the setpoint is above what the loop reaches: heat as
        much as possible) or ``"below"``; else ``""``.
    n_trim_failed : int
        Candidates whose trim failed (neither feasible nor infeasible: counted apart).
    wall_s : float
    """

    condition: np.ndarray
    setpoint: float
    slow: np.ndarray
    fast: np.ndarray
    feasible: np.ndarray
    I_u_plus: np.ndarray
    I_u_minus: np.ndarray
    I_d_plus: np.ndarray
    I_d_minus: np.ndarray
    F_r: np.ndarray
    F_d: np.ndarray
    F: np.ndarray
    best: int
    side: str = ""
    n_trim_failed: int = 0
    n_sim_failed: int = 0
    wall_s: float = 0.0

    @property
    def optimal_class(self) -> int:
        """S0 (slow input optimally at its lowest level), S1 (highest) or S2 (between).

        With no feasible candidate, the saturated setting: S1 when the setpoint is above what the
        loop can reach (all heat), S0 otherwise."""
        if self.best < 0:
            return CLASS_ON if self.side == "above" else CLASS_OFF
        if self.best == 0:
            return CLASS_OFF
        if self.best == len(self.slow) - 1:
            return CLASS_ON
        return CLASS_BETWEEN

    @property
    def optimal_setting(self) -> tuple[float, float]:
        """``(slow, fast)`` of the optimal candidate (NaN fast when none is feasible)."""
        if self.best < 0:
            return float(self.slow[-1] if self.side == "above" else self.slow[0]), math.nan
        return float(self.slow[self.best]), float(self.fast[self.best])


def weighted_integral(t: np.ndarray, dy: np.ndarray, tau: float) -> np.ndarray:
    """``∫ exp(-t/τ) δy(t) dt`` by the trapezoidal rule; ``dy`` shape (..., n_t) -> (...)."""
    w = np.exp(-np.asarray(t) / tau)
    return np.trapezoid(w * dy, t, axis=-1)


def fitness_values(I_u_plus, I_u_minus, I_d_plus, I_d_minus, eta: float):
    """``(F_r, F_d, F)`` from the four weighted integrals, eqs. (31), (35), (28).

    A disturbance integral that is not positive (the disturbance cannot move the output that way)
    imposes nothing: its ratio is +inf, and where neither can, ``F_d`` and ``F`` are +inf (such a
    candidate is the best there is; :func:`best_candidate` ranks those by ``F_r``). ``F_r`` below
    zero (an actuator already beyond its limit) is clipped to 0. NaN integrals give NaN."""
    I_u_plus, I_u_minus, I_d_plus, I_d_minus = (np.asarray(v, dtype=float) for v in (I_u_plus, I_u_minus, I_d_plus, I_d_minus))
    with np.errstate(divide="ignore", invalid="ignore"):
        r1 = np.where(I_d_plus > 0, I_u_minus / I_d_plus, np.where(np.isnan(I_d_plus), np.nan, np.inf))
        r2 = np.where(I_d_minus > 0, I_u_plus / I_d_minus, np.where(np.isnan(I_d_minus), np.nan, np.inf))
        F_r = np.maximum(np.minimum(I_u_minus, I_u_plus), 0.0)
        F_d = np.maximum(np.minimum(r1, r2), 0.0)
        F = np.where(np.isinf(F_d), np.where(F_r > 0, np.inf, 0.0), F_r * F_d**eta)
    return F_r, F_d, F


def best_candidate(F, F_r) -> int:
    """Index of the largest ``F`` (NaN: not a candidate), shape (n,) each; among candidates of
    infinite ``F`` (no disturbance can move the output either way) the largest ``F_r``; -1 when
    there is none."""
    F, F_r = np.asarray(F, dtype=float), np.asarray(F_r, dtype=float)
    inf = np.isposinf(F)
    if inf.any():
        return int(np.flatnonzero(inf)[np.argmax(F_r[inf])])
    return int(np.nanargmax(F)) if np.any(np.isfinite(F)) else -1


def _response_function(model: Model, dt: float, substeps: int, n_steps: int, m: int, jit: bool = False) -> ca.Function:
    """``(X0[n_x, m], U[n_u, m], D[n_d, m], p) -> Y[n_y, (n_steps + 1) m]``: every output of ``m``
    open-loop runs from ``X0`` with inputs held, at samples ``0, dt, ..., n_steps dt`` (column
    block ``k`` of ``m`` columns is sample ``k``). One function serves every loop of the model."""

    def build():
        step = step_function(model, dt, substeps).map(m)
        out = model.h.map(m)
        X = ca.MX.sym("X", model.nx, m)
        U, D = ca.MX.sym("U", model.nu, m), ca.MX.sym("D", model.nd, m)
        P = ca.MX.sym("p", len(model.params))
        Pm = ca.repmat(P, 1, m)
        one = ca.Function("one", [X, U, D, P], [step(X, U, D, Pm), out(X, U, D, Pm)])
        acc = one.mapaccum("acc", n_steps + 1, [0], [0])
        _, Y = acc(X, ca.repmat(U, 1, n_steps + 1), ca.repmat(D, 1, n_steps + 1), ca.repmat(P, 1, n_steps + 1))
        opts = jit_options(["-O2"]) if jit else {}
        return ca.Function(casadi_name(model.name, "responses"), [X, U, D, P], [Y], opts)

    return cached(("responses", float(dt), int(substeps), int(n_steps), int(m), bool(jit)), model, build)


def _weighted_gains(model: Model, x, u, d, i_y: int, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """``τ G(1/τ)``: the ``exp(-t/τ)``-weighted integral of output ``i_y``'s response to a unit step
    in each input and disturbance, of the model linearised at ``(x, u, d)`` (the Laplace transform
    of the step response at ``s = 1/τ``). Its sign says which way a step moves the output in the
    transient the fitness weighs; near-zero gains then flip direction with negligible effect,
    where the steady-state gain's sign can disagree with the transient (a speed step changes the
    flows at once and the heat slowly)."""
    lin = linearise(model, x, u, d)
    s = 1.0 / tau
    G = lin.C[i_y] @ np.linalg.solve(s * np.eye(model.nx) - lin.A, np.c_[lin.B, lin.Bd]) + np.c_[lin.D, lin.Dd][i_y]
    G = tau * G
    return G[: model.nu], G[model.nu :]


def evaluate_condition(problem: FitnessProblem, values, setpoint: float, trim: Trim | None = None) -> ConditionFitness:
    """Fitness of every candidate setting of ``problem.loop`` at one condition.

    Parameters
    ----------
    problem : FitnessProblem
    values : array_like, shape (n_condition,)
        The condition disturbances, in ``problem.loop.condition`` order.
    setpoint : float
    trim : Trim, optional
        Reused across calls (built from the problem when None).
    """
    t0 = time.perf_counter()
    m, lp, spec = problem.model, problem.loop, problem.spec
    trim = trim or problem.trim()
    d0 = problem.disturbances(values)
    levels = lp.levels()
    K = len(levels)
    targets = [setpoint] + [h.setpoint for h in lp.held]
    fast = np.full(K, np.nan)
    feasible = np.zeros(K, dtype=bool)
    states, inputs, sides = [None] * K, [None] * K, []
    x_guess = problem.x_guess if problem.x_guess is not None else state_guess(m, float(setpoint))
    n_failed = 0
    guess_fast = 0.5 * (lp.fast_limits[0] + lp.fast_limits[1])
    s_guess = None
    for k, level in enumerate(levels):
        u = problem.u_default.copy()
        u[problem.i_slow] = level
        res = trim.solve(u, d0, targets, x_guess, u_guess=guess_fast, s_guess=s_guess)
        if res.status == "failed":
            n_failed += 1
            continue
        sides.append(res.side)
        if res.side == "below":  # too hot with this much heat: more heat is hotter still (monotonic)
            sides += ["below"] * (K - 1 - k)
            break
        if res.feasible:
            feasible[k] = True
            fast[k] = res.u[problem.i_fast]
            states[k], inputs[k] = res.x, res.u
            x_guess, guess_fast, s_guess = res.x, fast[k], res.s

    nan = np.full(K, np.nan)
    I = {key: nan.copy() for key in ("u+", "u-", "d+", "d-")}
    n_sim_failed = 0
    if feasible.any():
        I, n_sim_failed = _integrals(problem, d0, states, inputs, feasible, I)
        feasible &= np.isfinite(I["u+"]) & np.isfinite(I["u-"]) & np.isfinite(I["d+"]) & np.isfinite(I["d-"])
    F_r, F_d, F = fitness_values(I["u+"], I["u-"], I["d+"], I["d-"], spec.eta)
    F = np.where(feasible, F, np.nan)
    best = best_candidate(F, F_r)
    side = ""
    if best < 0:
        # the infeasible candidates agree on a side unless the loop is not monotonic: take the majority
        above = sum(s == "above" for s in sides)
        side = "above" if above * 2 >= max(len(sides), 1) and above else "below"
    return ConditionFitness(
        condition=np.asarray(values, dtype=float).copy(), setpoint=float(setpoint), slow=levels, fast=fast, feasible=feasible,
        I_u_plus=I["u+"], I_u_minus=I["u-"], I_d_plus=I["d+"], I_d_minus=I["d-"], F_r=F_r, F_d=F_d, F=F, best=best,
        side=side, n_trim_failed=n_failed, n_sim_failed=n_sim_failed, wall_s=time.perf_counter() - t0,
    )


def _integrals(problem: FitnessProblem, d0, states, inputs, feasible, I):
    """The four weighted integrals of every feasible candidate, from one batched simulation."""
    m, lp, spec = problem.model, problem.loop, problem.spec
    ks = np.flatnonzero(feasible)
    K = len(feasible)
    d_lo, d_hi = (np.asarray(b, dtype=float) for b in problem.d_bounds)
    X0, U, D = [], [], []
    y_ss = np.empty(len(ks))
    for j, k in enumerate(ks):
        x, u = states[k], inputs[k]
        y_ss[j] = m.output(x, u, d0)[problem.i_y]
        g_u, g_d = _weighted_gains(m, x, u, d0, problem.i_y, spec.tau)
        u_plus, u_minus = u.copy(), u.copy()
        for i, (lo, hi) in ((problem.i_fast, lp.fast_limits), (problem.i_slow, lp.slow_limits)):
            up = g_u[i] >= 0
            u_plus[i], u_minus[i] = (hi, lo) if up else (lo, hi)
        step = np.zeros(m.nd)
        sign = np.sign(g_d[problem.i_cond])
        if lp.directions is not None:
            fixed = np.asarray(lp.directions)
            sign = np.where(fixed != 0, fixed, sign)
        step[problem.i_cond] = sign * np.asarray(lp.steps, dtype=float)
        d_plus, d_minus = np.clip(d0 + step, d_lo, d_hi), np.clip(d0 - step, d_lo, d_hi)
        X0 += [x] * 4
        U += [u_plus, u_minus, u, u]
        D += [d0, d0, d_plus, d_minus]
    # pad to a fixed batch of 4 K runs, so one compiled function serves every condition
    n_runs = 4 * K
    while len(X0) < n_runs:
        X0.append(X0[0]), U.append(U[0]), D.append(D[0])
    substeps = spec.substeps or m.meta.get("substeps")
    if not substeps:
        # the fastest of the runs: actuators stepped to their limits change the flows
        lam = np.concatenate([np.linalg.eigvals(linearise(m, X0[i], U[i], D[i]).A) for i in range(4 * len(ks))])
        substeps = choose_substeps(lam, spec.dt)
    fn = _response_function(m, spec.dt, int(substeps), spec.n_steps, n_runs, spec.jit)
    Y_all = np.asarray(fn(np.array(X0).T, np.array(U).T, np.array(D).T, m.p))  # (n_y, (n_steps + 1) n_runs)
    Y = Y_all[problem.i_y].reshape(spec.n_steps + 1, n_runs)
    t = np.arange(spec.n_steps + 1) * spec.dt
    n_failed = 0
    for j, k in enumerate(ks):
        y = Y[:, 4 * j : 4 * j + 4].T  # u+, u-, d+, d-
        if not np.all(np.isfinite(y)) or np.max(np.abs(y - y_ss[j])) > MAX_RESPONSE:
            n_failed += 1
            continue
        dy = np.stack([y[0] - y_ss[j], y_ss[j] - y[1], y[2] - y_ss[j], y_ss[j] - y[3]])
        vals = weighted_integral(t, dy, spec.tau)
        for key, v in zip(("u+", "u-", "d+", "d-"), vals):
            I[key][k] = v
    return I, n_failed


# -- grids of conditions -------------------------------------------------------------------
@dataclass
class FitnessGrid:
    """Optimal settings over a set of conditions.

    Attributes
    ----------
    conditions : ndarray, shape (n, n_condition)
    setpoints : ndarray, shape (n,)
    results : list of ConditionFitness
    """

    conditions: np.ndarray
    setpoints: np.ndarray
    results: list[ConditionFitness]

    @property
    def classes(self) -> np.ndarray:
        """Optimal class (S0 = 0, S1 = 1, S2 = 2) per condition, shape (n,)."""
        return np.array([r.optimal_class for r in self.results], dtype=int)

    @property
    def optimal_slow(self) -> np.ndarray:
        return np.array([r.optimal_setting[0] for r in self.results])

    @property
    def optimal_fast(self) -> np.ndarray:
        return np.array([r.optimal_setting[1] for r in self.results])

    @property
    def n_infeasible(self) -> int:
        return sum(r.best < 0 for r in self.results)

    @property
    def n_trim_failed(self) -> int:
        return sum(r.n_trim_failed for r in self.results)

    @property
    def n_sim_failed(self) -> int:
        return sum(r.n_sim_failed for r in self.results)

    def class_shares(self) -> dict[str, float]:
        c = self.classes
        return {CLASS_NAMES[k]: float(np.mean(c == k)) if len(c) else 0.0 for k in CLASS_NAMES}


def _evaluate_chunk(item) -> list[ConditionFitness]:
    """Job of :func:`fitness_grid`: ``(problem, conditions (n, n_c), setpoints (n,))``."""
    problem, conditions, setpoints = item
    trim = problem.trim()
    return [evaluate_condition(problem, c, s, trim) for c, s in zip(conditions, setpoints)]


def fitness_grid(problem: FitnessProblem, conditions, setpoints, executor=None, progress: Progress | None = None,
                 chunk: int = 10, description: str = "fitness grid") -> FitnessGrid:
    """:func:`evaluate_condition` at every condition, in chunks of ``chunk`` conditions per job.

    Parameters
    ----------
    conditions : array_like, shape (n, n_condition)
    setpoints : array_like, shape (n,) or float
    executor : tmscal.parallel.Executor, optional
        Serial when None. The result does not depend on the executor or the chunk size.
    """
    from tmscal.parallel import Executor

    conditions = np.atleast_2d(np.asarray(conditions, dtype=float))
    setpoints = np.broadcast_to(np.asarray(setpoints, dtype=float), (len(conditions),)).copy()
    items = [(problem, conditions[i : i + chunk], setpoints[i : i + chunk]) for i in range(0, len(conditions), chunk)]
    executor = executor or Executor()
    chunks = executor.map(_evaluate_chunk, items, progress=progress, description=description)
    return FitnessGrid(conditions, setpoints, [r for c in chunks for r in c])
