"""Simulation-error refinement of a sparse fit (the step the thesis lacked), and a stability check.

The sparse regression chooses the terms by fitting derivatives; a model that fits
derivatives well can still drift or diverge in free run. :func:`refine` keeps the chosen
terms and moves their coefficients to minimise the free-run error over **segments** of the
training cases, multiple-shooting style:

* a segment is ``L = segment_samples`` consecutive samples of one case; it starts at the
  measured state ``x(t_s)`` and is simulated with fixed-step RK4 (``substeps`` per sample,
  inputs and disturbances held per sample as in :func:`tmscal.models.simulate.simulate`);
* its residual is ``(x_sim(t_k) - x_meas(t_k)) / scale`` for the ``L - 1`` samples after the
  start, ``scale`` per state (default: the state's standard deviation over the training
  cases, 1 for a constant state);
* ``n_segments`` segments are drawn (seeded) among all start samples of all cases, without
  replacement;
* the unknowns are the active state coefficients ``θ`` (:attr:`SindyModel.theta`); algebraic
  output equations and inactive terms are kept as they are.

The cost is ``mean(residual²) + ridge · Σ ((θ - θ₀)/|θ₀|)²``: the ridge pulls toward the
sparse-fit coefficients ``θ₀`` in relative terms. It is minimised by
:func:`scipy.optimize.least_squares` (trust-region reflective, optional bounds on θ), in the
variables ``δ = (θ - θ₀)/|θ₀|``, with the exact Jacobian from CasADi.

The Jacobian is built **once** for one segment: the RK4 sample step's forward sensitivity
``S_{k+1} = ∂x_{k+1}/∂x_k · S_k + ∂x_{k+1}/∂θ`` (CasADi ``jtimes`` of the step, ``mapaccum``
over the ``L - 1`` samples), then ``map``-ped over the segments. Its size is
``n_segments × (L - 1) × n_x × n_θ`` doubles, held once, written by CasADi straight into the
array least_squares uses (the trust-region solver makes about three more of that size); choose
``n_segments`` and ``L`` so this fits (:func:`jacobian_bytes`). A Jacobian of the whole
multi-segment graph taken naively grows far beyond that.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from tmscal import metrics
from tmscal.errors import ConfigError, DataError, SolverError
from tmscal.identify.sindy_model import SindyModel
from tmscal.models.protocol import Model
from tmscal.models.simulate import SimulationResult, choose_substeps, eigenvalues, simulate, step_function
from tmscal.progress import Progress, of
from tmscal.results import SolveResult

LEAST_SQUARES_STATUS = {
    -1: "improper_input",
    0: "max_nfev",
    1: "gtol",
    2: "ftol",
    3: "xtol",
    4: "ftol_xtol",
}
"""scipy ``least_squares`` status codes by the names of its documentation."""


@dataclass(frozen=True)
class Case:
    """One recorded case.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Uniform sample times.
    x : ndarray, shape (n, n_x)
        Measured states.
    u : ndarray, shape (n, n_u)
    d : ndarray, shape (n, n_d)
    name : str
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    d: np.ndarray
    name: str = ""

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float).reshape(-1)
        n = t.size
        arrays = {}
        for key in ("x", "u", "d"):
            a = np.asarray(getattr(self, key), dtype=float)
            if a.size == 0:
                a = np.zeros((n, 0))
            elif a.ndim == 1 and a.size == n:
                a = a[:, None]
            if a.ndim != 2 or a.shape[0] != n:
                raise DataError(f"case {self.name!r}: {key} has shape {a.shape}, expected ({n}, n_{key}), one row per sample")
            if not np.isfinite(a).all():
                row, col = np.argwhere(~np.isfinite(a))[0]
                raise DataError(f"case {self.name!r}: {key}[{row}, {col}] is {a[row, col]}, expected a finite number")
            arrays[key] = a
        if n < 2 or not np.allclose(np.diff(t), t[1] - t[0], rtol=1e-9, atol=0) or not t[1] > t[0]:
            raise DataError(f"case {self.name!r}: t must hold >= 2 increasing, uniformly spaced times")
        object.__setattr__(self, "t", t)
        for key, a in arrays.items():
            object.__setattr__(self, key, a)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0])


@dataclass(kw_only=True)
class RefineResult(SolveResult):
    """The outcome of :func:`refine`: the solver facts and the refined model.

    ``status`` is scipy's ``least_squares`` status by name (:data:`LEAST_SQUARES_STATUS`),
    ``iterations`` its Jacobian evaluations (one per accepted trust-region step).

    Attributes
    ----------
    model : SindyModel
        The refined model (the sparse fit's terms, refined coefficients).
    cost_before, cost_after : float
        Mean squared scaled segment residual at the sparse-fit and refined coefficients.
    rmse_before, rmse_after : ndarray, shape (n_x,)
        Segment RMSE per state, in the states' units.
    theta_before, theta_after : ndarray, shape (n_theta,)
    theta_names : list of str
    segments : ndarray of int, shape (n_segments, 2)
        ``(case index, start sample)`` of each segment used.
    n_dropped : int
        Drawn segments left out because the sparse fit already diverges (non-finite) on them.
    segment_samples, substeps : int
    state_scale : ndarray, shape (n_x,)
    jacobian_bytes : int
        Size of the Jacobian held.
    nfev : int
        Residual evaluations.
    """

    model: SindyModel
    cost_before: float
    cost_after: float
    rmse_before: np.ndarray
    rmse_after: np.ndarray
    theta_before: np.ndarray
    theta_after: np.ndarray
    theta_names: list = field(default_factory=list)
    segments: np.ndarray
    n_dropped: int
    segment_samples: int
    substeps: int
    state_scale: np.ndarray
    jacobian_bytes: int
    nfev: int

    def to_dict(self) -> dict:
        """JSON-ready facts (no model)."""
        return {
            **SolveResult(self.success, self.status, self.iterations, self.wall_s, self.message).to_dict(),
            "cost_before": self.cost_before,
            "cost_after": self.cost_after,
            "rmse_before": self.rmse_before.tolist(),
            "rmse_after": self.rmse_after.tolist(),
            "n_theta": int(self.theta_after.size),
            "n_segments": int(len(self.segments)),
            "n_dropped": self.n_dropped,
            "segment_samples": self.segment_samples,
            "substeps": self.substeps,
            "state_scale": self.state_scale.tolist(),
            "jacobian_bytes": self.jacobian_bytes,
            "nfev": self.nfev,
        }


def jacobian_bytes(n_segments: int, segment_samples: int, n_x: int, n_theta: int) -> int:
    """Bytes of the segment Jacobian :func:`refine` holds: ``n_segments·(L-1)·n_x·n_θ`` doubles."""
    return 8 * n_segments * (segment_samples - 1) * n_x * n_theta


def sample_segments(cases: Sequence[Case], segment_samples: int, n_segments: int, seed: int = 0) -> np.ndarray:
    """Draw ``n_segments`` distinct segment starts among all cases (all of them if fewer exist).

    Returns
    -------
    ndarray of int, shape (n_segments, 2)
        ``(case index, start sample)``, sorted.
    """
    n_starts = np.array([max(0, len(c.t) - segment_samples + 1) for c in cases])
    total = int(n_starts.sum())
    if total == 0:
        raise ConfigError(f"refine: no case has {segment_samples} samples for one segment")
    rng = np.random.default_rng(seed)
    flat = np.arange(total) if n_segments >= total else np.sort(rng.choice(total, size=n_segments, replace=False))
    ends = np.cumsum(n_starts)
    case = np.searchsorted(ends, flat, side="right")
    start = flat - (ends[case] - n_starts[case])
    return np.column_stack([case, start]).astype(int)


def _segment_function(model: Model, dt: float, substeps: int, L: int, inv_scale: np.ndarray, jacobian: bool):
    """One segment: ``(θ, x0, U[n_u, L-1], D[n_d, L-1], X[n_x, L-1]) -> r[(L-1) n_x]`` (and
    ``Jᵀ[n_θ, (L-1) n_x]`` with ``jacobian``), ``r`` ordered sample by sample."""
    n_x, n_u, n_d, n_th = model.nx, model.nu, model.nd, len(model.params)
    step = step_function(model, dt, substeps)
    x, u, d, th = ca.SX.sym("x", n_x), ca.SX.sym("u", n_u), ca.SX.sym("d", n_d), ca.SX.sym("th", n_th)
    xn = step(x, u, d, th)
    if jacobian:
        St = ca.SX.sym("St", n_th, n_x)  # the sensitivity dx/dθ, transposed
        Sn = ca.jtimes(xn, ca.vertcat(x, th), ca.vertcat(St.T, ca.SX.eye(n_th)))
        one = ca.Function("sens_step", [x, St, u, d, th], [xn, Sn.T], {"cse": True})
        acc = one.mapaccum("sens_seg", L - 1, [0, 1], [0, 1])
    else:
        one = ca.Function("step", [x, u, d, th], [xn], {"cse": True})
        acc = one.mapaccum("seg", L - 1, [0], [0])
    TH, x0 = ca.MX.sym("theta", n_th), ca.MX.sym("x0", n_x)
    Us, Ds, Xm = ca.MX.sym("U", n_u, L - 1), ca.MX.sym("D", n_d, L - 1), ca.MX.sym("X", n_x, L - 1)
    w = ca.DM(inv_scale)
    if jacobian:
        Xs, Jt = acc(x0, ca.DM.zeros(n_th, n_x), Us, Ds, ca.repmat(TH, 1, L - 1))
        outs = [ca.vec((Xs - Xm) * ca.repmat(w, 1, L - 1)), Jt * ca.repmat(w.T, n_th, L - 1)]
    else:
        Xs = acc(x0, Us, Ds, ca.repmat(TH, 1, L - 1))
        outs = [ca.vec((Xs - Xm) * ca.repmat(w, 1, L - 1))]
    return ca.Function("segment", [TH, x0, Us, Ds, Xm], outs)


class _Segments:
    """The stacked segment data and the mapped residual / Jacobian evaluations.

    Arrays are C-ordered numpy blocks that CasADi reads as its column-major matrices
    (``(S, n_x)`` numpy is CasADi's ``(n_x, S)``), so nothing is copied per evaluation.
    """

    def __init__(self, functions: tuple[ca.Function, ca.Function], n_x: int, cases, segments, L: int):
        self.L, self.n = L, len(segments)
        self.x0 = np.ascontiguousarray([cases[c].x[s] for c, s in segments])
        self.U = np.ascontiguousarray(np.concatenate([cases[c].u[s : s + L - 1] for c, s in segments]))
        self.D = np.ascontiguousarray(np.concatenate([cases[c].d[s : s + L - 1] for c, s in segments]))
        self.X = np.ascontiguousarray(np.concatenate([cases[c].x[s + 1 : s + L] for c, s in segments]))
        self.m = (L - 1) * n_x * self.n
        # θ (input 0) is shared by all segments, not repeated per segment
        self._res_fn, self._jac_fn = (fn.map(f"{fn.name()}_map", "serial", self.n, [0], []) for fn in functions)

    def _evaluate(self, fn, theta, outs):
        buf, run = fn.buffer()
        theta = np.ascontiguousarray(theta, dtype=float)
        for i, a in enumerate((theta, self.x0, self.U, self.D, self.X)):
            buf.set_arg(i, memoryview(a))
        for i, a in enumerate(outs):
            buf.set_res(i, memoryview(a))
        run()

    def residual(self, theta) -> np.ndarray:
        """Scaled residuals, shape (m,), segment by segment, sample by sample, state by state."""
        r = np.empty(self.m)
        self._evaluate(self._res_fn, theta, [r])
        return r

    def jacobian_into(self, theta, r: np.ndarray, J: np.ndarray) -> None:
        """Write the residuals (m,) into ``r`` and their Jacobian (m, n_θ) into ``J`` (C-ordered)."""
        self._evaluate(self._jac_fn, theta, [r, J])


def _state_scale(cases: Sequence[Case], scale) -> np.ndarray:
    X = np.concatenate([c.x for c in cases])
    if scale is None:
        std = X.std(axis=0)
        return np.where(std > 0, std, 1.0)
    scale = np.broadcast_to(np.asarray(scale, dtype=float), (X.shape[1],)).copy()
    if not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ConfigError(f"refine: state_scale must be finite and positive, got {scale}")
    return scale


def _check_cases(model: SindyModel, cases: Sequence[Case]) -> float:
    if not cases:
        raise ConfigError("refine: no cases")
    sizes = (len(model.states), len(model.inputs), len(model.disturbances))
    for c in cases:
        got = (c.x.shape[1], c.u.shape[1], c.d.shape[1])
        if got != sizes:
            raise DataError(f"case {c.name!r}: (n_x, n_u, n_d) = {got}, the model has {sizes}")
    dts = np.array([c.dt for c in cases])
    if not np.allclose(dts, dts[0], rtol=1e-9):
        raise ConfigError(f"refine: all cases must share one sample step, got {np.unique(dts)}")
    return float(dts[0])


def _substeps(pm: Model, cases, segments, dt: float) -> int:
    """Fewest RK4 sub-steps that keep every segment start's linearisation inside RK4's
    stability region (see :func:`tmscal.models.simulate.choose_substeps`)."""
    n = 1
    for c, s in segments:
        case = cases[c]
        lam = eigenvalues(pm, case.x[s], case.u[s], case.d[s], pm.p)
        if np.all(np.isfinite(lam)):
            n = max(n, choose_substeps(lam, dt))
    return n


def refine(
    model: SindyModel,
    cases: Sequence[Case],
    *,
    segment_samples: int = 120,
    n_segments: int = 100,
    seed: int = 0,
    max_iter: int = 50,
    ridge: float = 0.0,
    bounds: tuple | None = None,
    state_scale=None,
    substeps: int | None = None,
    progress: Progress | None = None,
) -> RefineResult:
    """Refine the active state coefficients of ``model`` on segment free-run error.

    Parameters
    ----------
    model : SindyModel
        The sparse fit; its active masks are kept.
    cases : sequence of Case
        Training cases, one sample step for all.
    segment_samples : int
        ``L``, samples per segment including its start (``(L-1)·dt`` seconds simulated).
    n_segments : int
        Segments drawn (seeded) among all start samples; all of them if there are fewer.
    seed : int
    max_iter : int
        Residual evaluations allowed (least_squares ``max_nfev``; each trust-region iteration
        takes at least one).
    ridge : float
        Weight of ``Σ ((θ - θ₀)/|θ₀|)²`` against the mean squared scaled residual.
    bounds : (lower, upper), optional
        Bounds on θ, each a scalar or shape (n_theta,); θ₀ must lie within them.
    state_scale : array_like, shape (n_x,), optional
        Residual scale per state; the states' standard deviation over ``cases`` by default.
    substeps : int, optional
        RK4 sub-steps per sample; by default the fewest that keep every segment start's
        eigenvalues inside RK4's stability region at θ₀.
    progress : Progress, optional

    Returns
    -------
    RefineResult

    Raises
    ------
    SolverError
        The sparse fit diverges on every drawn segment.
    """
    start_time = time.perf_counter()
    dt = _check_cases(model, cases)
    L = int(segment_samples)
    if L < 2:
        raise ConfigError(f"refine: segment_samples must be >= 2, got {segment_samples}")
    if not ridge >= 0:
        raise ConfigError(f"refine: ridge must be >= 0, got {ridge}")
    theta0 = model.theta
    if theta0.size == 0:
        raise ConfigError("refine: the model has no active state terms")
    pm = model.to_model(f"{model.meta.get('name', 'sindy')}_refine", parametric=True)
    scale = _state_scale(cases, state_scale)
    segments = sample_segments(cases, L, n_segments, seed)
    n_sub = int(substeps) if substeps is not None else _substeps(pm, cases, segments, dt)

    functions = tuple(_segment_function(pm, dt, n_sub, L, 1.0 / scale, jacobian=j) for j in (False, True))
    seg = _Segments(functions, pm.nx, cases, segments, L)
    # segments on which the sparse fit is already non-finite cannot be fitted: drop them
    r0 = seg.residual(theta0)
    finite = np.isfinite(r0.reshape(len(segments), -1)).all(axis=1)
    if not finite.any():
        raise SolverError(f"refine: the sparse fit is not finite on any of the {len(segments)} segments")
    if not finite.all():
        segments = segments[finite]
        seg = _Segments(functions, pm.nx, cases, segments, L)
        r0 = seg.residual(theta0)

    s = np.where(theta0 != 0, np.abs(theta0), 1.0)
    lower, upper = _delta_bounds(bounds, theta0, s)
    n_res = seg.m
    root_n, root_ridge = np.sqrt(n_res), np.sqrt(ridge)
    n_rows = n_res + (theta0.size if ridge > 0 else 0)
    J = np.zeros((n_rows, theta0.size))
    r_buf = np.empty(n_res)

    def fun(delta):
        r = seg.residual(theta0 + s * delta) / root_n
        return np.concatenate([r, root_ridge * delta]) if ridge > 0 else r

    with of(progress).task("refinement", total=max_iter) as advance:

        def jac(delta):
            seg.jacobian_into(theta0 + s * delta, r_buf, J[:n_res])
            J[:n_res] *= s / root_n
            if ridge > 0:
                J[n_res:] = root_ridge * np.eye(theta0.size)
            advance(1)
            return J

        sol = least_squares(
            fun, np.zeros(theta0.size), jac=jac, bounds=(lower, upper), method="trf", x_scale="jac",
            max_nfev=int(max_iter), tr_solver="exact",
        )
    theta1 = theta0 + s * sol.x
    r1 = seg.residual(theta1)
    refined = model.with_theta(theta1)
    refined.meta.update({"refined": True, "refine_segments": int(len(segments)), "refine_segment_samples": L})
    return RefineResult(
        success=bool(sol.success),
        status=LEAST_SQUARES_STATUS.get(int(sol.status), str(sol.status)),
        iterations=int(sol.njev or 0),
        wall_s=time.perf_counter() - start_time,
        message=str(sol.message),
        model=refined,
        cost_before=float(np.mean(r0**2)),
        cost_after=float(np.mean(r1**2)),
        rmse_before=_rmse(r0, scale),
        rmse_after=_rmse(r1, scale),
        theta_before=theta0,
        theta_after=theta1,
        theta_names=model.theta_names,
        segments=segments,
        n_dropped=int((~finite).sum()),
        segment_samples=L,
        substeps=n_sub,
        state_scale=scale,
        jacobian_bytes=int(J.nbytes),
        nfev=int(sol.nfev),
    )


def _rmse(r: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Per-state RMSE in state units from scaled residuals ordered state-fastest."""
    return np.sqrt(np.mean(r.reshape(-1, scale.size) ** 2, axis=0)) * scale


def _delta_bounds(bounds, theta0: np.ndarray, s: np.ndarray):
    if bounds is None:
        return -np.inf, np.inf
    lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), theta0.shape) for b in bounds)
    if np.any(theta0 < lo) or np.any(theta0 > hi):
        k = int(np.flatnonzero((theta0 < lo) | (theta0 > hi))[0])
        raise ConfigError(f"refine: coefficient {k} = {theta0[k]:g} of the sparse fit lies outside its bounds [{lo[k]:g}, {hi[k]:g}]")
    return (lo - theta0) / s, (hi - theta0) / s


# --- stability --------------------------------------------------------------------------------
@dataclass
class StabilityReport:
    """Free runs of a model over cases.

    Attributes
    ----------
    names : list of str
        Case names.
    results : list of SimulationResult
    rmse : ndarray, shape (n_cases, n_x)
        Free-run RMSE per case and state against the case's measured states; NaN where the
        run diverged.
    """

    names: list
    results: list
    rmse: np.ndarray

    @property
    def diverged(self) -> list[str]:
        """Names of the cases whose free run diverged (or failed)."""
        return [n for n, r in zip(self.names, self.results) if not r.success]

    @property
    def n_diverged(self) -> int:
        return len(self.diverged)

    @property
    def stable(self) -> bool:
        return self.n_diverged == 0


def check_stability(
    model: SindyModel | Model, cases: Sequence[Case], *, method: str = "auto", substeps: int | None = None
) -> StabilityReport:
    """Simulate ``model`` in free run over each case from its measured initial state, with its
    measured inputs and disturbances (:func:`tmscal.models.simulate.simulate`, whose guard stops
    a run that leaves the state bounds or becomes non-finite), and report which diverge."""
    m = model.to_model("free_run") if isinstance(model, SindyModel) else model
    results: list[SimulationResult] = []
    rmse = np.full((len(cases), m.nx), np.nan)
    for k, c in enumerate(cases):
        res = simulate(m, c.t, c.x[0], c.u, c.d, method=method, substeps=substeps)
        results.append(res)
        if res.success:
            rmse[k] = metrics.rmse(c.x, res.x)
    return StabilityReport(names=[c.name or str(k) for k, c in enumerate(cases)], results=results, rmse=rmse)
