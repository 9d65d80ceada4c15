"""Output-error (simulation-error) estimation of the parameters ``p`` of any protocol model.

:func:`estimate` fits the parameters of a :class:`~tmscal.models.protocol.Model` to recorded
cases by minimising the error of its **free runs** over segments, multiple-shooting style:

* a segment is ``L = segment_samples`` consecutive samples of one case; it starts at the
  case's state ``x(t_s)`` (measured, or the caller's estimate; the states listed in
  ``free_x0`` are estimated per segment) and is simulated with fixed-step RK4 (``substeps``
  per sample, inputs and disturbances held per sample as in
  :func:`tmscal.models.simulate.simulate`);
* its residual is ``(z_sim(t_k) - z_meas(t_k)) / scale`` for the ``L - 1`` samples after the
  start, where ``z`` is the state (``outputs=None``) or the selected outputs ``h(x, u, d, p)``
  against the case's ``y``, ``scale`` per channel (default: its standard deviation over the
  cases, 1 for a constant one);
* ``n_segments`` segments are drawn (seeded) among all start samples of all cases, without
  replacement.

The cost is ``mean(residual²) + ridge · Σ ((p - p₀)/s)²`` with ``s`` the parameters' scales
(``|p₀|``, 1 where ``p₀ = 0``, unless given): the ridge pulls toward ``p₀`` in relative terms.
It is minimised by :func:`scipy.optimize.least_squares` (trust-region reflective, optional
bounds on ``p``) in the variables ``δ = (p - p₀)/s``, with the exact Jacobian from CasADi.

The Jacobian is built **once** for one segment: the RK4 sample step's forward sensitivity
``S_{k+1} = ∂x_{k+1}/∂x_k · S_k + ∂x_{k+1}/∂q`` (CasADi ``jtimes`` of the step, ``mapaccum``
over the ``L - 1`` samples; ``q`` the parameters and the segment's free initial states), then
``map``-ped over the segments. Its size is ``n_segments × (L - 1) × n_z × n_q`` doubles, held
once, written by CasADi straight into the array least_squares uses (the trust-region solver
makes about three more of that size); choose ``n_segments`` and ``L`` so this fits
(:func:`jacobian_bytes`). A Jacobian of the whole multi-segment graph taken naively grows far
beyond that.

The result keeps the Jacobian of the scaled residuals at the optimum
(:attr:`EstimateResult.jacobian`), from which :meth:`EstimateResult.covariance` gives the
parameters' covariance ``σ² (JᵀJ)⁻¹`` (``σ²`` the residual variance) and
:meth:`EstimateResult.ci95` their 95 % half-widths.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from tmscal.errors import ConfigError, DataError, SolverError
from tmscal.models.casadi_tools import symbols
from tmscal.models.protocol import Model
from tmscal.models.simulate import choose_substeps, eigenvalues, step_function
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
        States: measured, or the caller's estimates of those not measured (only the segment
        starts are read when ``y`` is given).
    u : ndarray, shape (n, n_u)
    d : ndarray, shape (n, n_d)
    name : str
    y : ndarray, shape (n, n_z), optional
        Measured outputs, the targets of :func:`estimate` with ``outputs`` given.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    d: np.ndarray
    name: str = ""
    y: np.ndarray | None = None

    def __post_init__(self):
        t = np.asarray(self.t, dtype=float).reshape(-1)
        n = t.size
        arrays = {}
        for key in ("x", "u", "d", "y"):
            a = getattr(self, key)
            if a is None:
                continue
            a = np.asarray(a, dtype=float)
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
class EstimateResult(SolveResult):
    """The outcome of :func:`estimate`.

    ``status`` is scipy's ``least_squares`` status by name (:data:`LEAST_SQUARES_STATUS`),
    ``iterations`` its Jacobian evaluations (one per accepted trust-region step).

    Attributes
    ----------
    p, p0 : ndarray, shape (n_p,)
        Estimated and starting parameters.
    names : list of str
        The parameters' names (the model's ``params``).
    channels : list of str
        The residual's channels: the states, or the selected outputs.
    cost_before, cost_after : float
        Mean squared scaled segment residual at ``p0`` and at ``p``.
    rmse_before, rmse_after : ndarray, shape (n_z,)
        Segment RMSE per channel, in the channels' units.
    residual : ndarray, shape (m,)
        Scaled residuals at ``p`` (segment by segment, sample by sample, channel by channel).
    jacobian : ndarray, shape (m, n_p + n_segments·n_free), or None
        ``∂ residual / ∂ (p, x0_free)`` at ``p`` (None with ``keep_jacobian=False``); the
        free initial states' columns are segment by segment.
    x0 : ndarray, shape (n_segments, n_x)
        Each segment's initial state (the free ones as estimated).
    free_x0 : list of int
        States whose initial values were estimated per segment.
    segments : ndarray of int, shape (n_segments, 2)
        ``(case index, start sample)`` of each segment used.
    n_dropped : int
        Drawn segments left out because the model is already non-finite on them at ``p0``.
    segment_samples, substeps : int
    scale : ndarray, shape (n_z,)
    jacobian_bytes : int
        Size of the Jacobian held during the fit.
    nfev : int
        Residual evaluations.
    """

    p: np.ndarray
    p0: np.ndarray
    names: list = field(default_factory=list)
    channels: list = field(default_factory=list)
    cost_before: float
    cost_after: float
    rmse_before: np.ndarray
    rmse_after: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray | None = None
    x0: np.ndarray
    free_x0: list = field(default_factory=list)
    segments: np.ndarray
    n_dropped: int
    segment_samples: int
    substeps: int
    scale: np.ndarray
    jacobian_bytes: int
    nfev: int

    @property
    def dof(self) -> int:
        """Residuals less unknowns (parameters and free initial states)."""
        n_q = self.p.size + len(self.segments) * len(self.free_x0)
        return int(self.residual.size - n_q)

    def covariance(self) -> np.ndarray:
        """Covariance of ``p``, ``σ² [(JᵀJ)⁺]_pp`` with ``σ² = Σ r² / dof`` (the free initial
        states' columns are part of ``J`` and so widen it; pseudo-inverse where ``JᵀJ`` is
        singular, whose directions the data cannot tell apart).

        Returns
        -------
        ndarray, shape (n_p, n_p)
        """
        if self.jacobian is None:
            raise ConfigError("estimate: the Jacobian was not kept (keep_jacobian=False)")
        if self.dof <= 0:
            raise ConfigError(f"estimate: {self.residual.size} residuals for {self.residual.size - self.dof} unknowns")
        sigma2 = float(self.residual @ self.residual) / self.dof
        cov = np.linalg.pinv(self.jacobian.T @ self.jacobian)
        return sigma2 * cov[: self.p.size, : self.p.size]

    def ci95(self) -> np.ndarray:
        """Half-widths of the parameters' 95 % intervals (normal approximation), shape (n_p,)."""
        return 1.959964 * np.sqrt(np.clip(np.diag(self.covariance()), 0.0, None))

    def to_dict(self) -> dict:
        """JSON-ready facts (no arrays of the size of the data)."""
        return {
            **SolveResult(self.success, self.status, self.iterations, self.wall_s, self.message).to_dict(),
            "cost_before": self.cost_before,
            "cost_after": self.cost_after,
            "rmse_before": self.rmse_before.tolist(),
            "rmse_after": self.rmse_after.tolist(),
            "n_theta": int(self.p.size),
            "n_segments": int(len(self.segments)),
            "n_dropped": self.n_dropped,
            "segment_samples": self.segment_samples,
            "substeps": self.substeps,
            "state_scale": self.scale.tolist(),
            "jacobian_bytes": self.jacobian_bytes,
            "nfev": self.nfev,
        }


def jacobian_bytes(n_segments: int, segment_samples: int, n_z: int, n_q: int) -> int:
    """Bytes of the segment Jacobian :func:`estimate` holds: ``n_segments·(L-1)·n_z·n_q`` doubles."""
    return 8 * n_segments * (segment_samples - 1) * n_z * n_q


def sample_segments(cases: Sequence[Case], segment_samples: int, n_segments: int, seed: int = 0) -> np.ndarray:
    """Draw ``n_segments`` distinct segment starts among all cases (all of them if fewer exist).

    Returns
    -------
    ndarray of int, shape (n_segments, 2)
        ``(case index, start sample)``, sorted.

    Raises
    ------
    ConfigError
        No case is as long as one segment.
    """
    n_starts = np.array([max(0, len(c.t) - segment_samples + 1) for c in cases])
    total = int(n_starts.sum())
    if total == 0:
        longest = max(len(c.t) for c in cases)
        raise ConfigError(f"no case has {segment_samples} samples for one segment (the longest has {longest})")
    rng = np.random.default_rng(seed)
    flat = np.arange(total) if n_segments >= total else np.sort(rng.choice(total, size=n_segments, replace=False))
    ends = np.cumsum(n_starts)
    case = np.searchsorted(ends, flat, side="right")
    start = flat - (ends[case] - n_starts[case])
    return np.column_stack([case, start]).astype(int)


def _segment_function(model: Model, dt: float, substeps: int, L: int, inv_scale: np.ndarray, jacobian: bool,
                      outputs: Sequence[int] | None = None, free_x0: Sequence[int] = ()):
    """One segment: ``(p, x0, U[n_u, L-1], D[n_d, L-1], Un, Dn, Z[n_z, L-1]) -> r[(L-1) n_z]``
    (and ``Jᵀ[n_q, (L-1) n_z]`` with ``jacobian``), ``r`` ordered sample by sample. ``Un, Dn``
    are the inputs at the samples after each step (what the outputs read); ``Z`` the targets:
    the states (``outputs`` None) or the selected outputs. ``q`` is ``p`` then the free
    initial states."""
    n_x, n_u, n_d, n_p = model.nx, model.nu, model.nd, len(model.params)
    n_f = len(free_x0)
    n_q = n_p + n_f
    n_z = n_x if outputs is None else len(outputs)
    step = step_function(model, dt, substeps)
    sym = type(symbols(model)[0])
    x, u, d, th = sym.sym("x", n_x), sym.sym("u", n_u), sym.sym("d", n_d), sym.sym("th", n_p)
    opts = {"cse": True} if sym is ca.SX else {}
    xn = step(x, u, d, th)
    dq = ca.horzcat(ca.DM.eye(n_p), ca.DM.zeros(n_p, n_f)) if n_p else ca.DM(0, n_q)
    if jacobian:
        St = sym.sym("St", n_q, n_x)  # the sensitivity dx/dq, transposed
        Sn = ca.jtimes(xn, ca.vertcat(x, th), ca.vertcat(St.T, dq))
        one = ca.Function("sens_step", [x, St, u, d, th], [xn, Sn.T], opts)
        acc = one.mapaccum("sens_seg", L - 1, [0, 1], [0, 1])
    else:
        one = ca.Function("step", [x, u, d, th], [xn], opts)
        acc = one.mapaccum("seg", L - 1, [0], [0])
    if outputs is not None:
        yx = model.h(x, u, d, th)[list(outputs)]
        if jacobian:
            Yt = ca.jtimes(yx, ca.vertcat(x, th), ca.vertcat(St.T, dq)).T
            out_map = ca.Function("out_sens", [x, St, u, d, th], [yx, Yt], opts).map(L - 1)
        else:
            out_map = ca.Function("out", [x, u, d, th], [yx], opts).map(L - 1)
    S0 = np.zeros((n_q, n_x))
    for i, k in enumerate(free_x0):
        S0[n_p + i, k] = 1.0
    TH, x0 = ca.MX.sym("theta", n_p), ca.MX.sym("x0", n_x)
    Us, Ds, Xm = ca.MX.sym("U", n_u, L - 1), ca.MX.sym("D", n_d, L - 1), ca.MX.sym("Z", n_z, L - 1)
    Un, Dn = ca.MX.sym("Un", n_u, L - 1), ca.MX.sym("Dn", n_d, L - 1)
    THs = ca.repmat(TH, 1, L - 1)
    w = ca.DM(inv_scale)
    if jacobian:
        Xs, Jt = acc(x0, ca.DM(S0), Us, Ds, THs)
        if outputs is not None:
            Xs, Jt = out_map(Xs, Jt, Un, Dn, THs)
        outs = [ca.vec((Xs - Xm) * ca.repmat(w, 1, L - 1)), Jt * ca.repmat(w.T, n_q, L - 1)]
    else:
        Xs = acc(x0, Us, Ds, THs)
        if outputs is not None:
            Xs = out_map(Xs, Un, Dn, THs)
        outs = [ca.vec((Xs - Xm) * ca.repmat(w, 1, L - 1))]
    return ca.Function("segment", [TH, x0, Us, Ds, Un, Dn, Xm], outs)


class _Segments:
    """The stacked segment data and the mapped residual / Jacobian evaluations.

    Arrays are C-ordered numpy blocks that CasADi reads as its column-major matrices
    (``(S, n_x)`` numpy is CasADi's ``(n_x, S)``), so nothing is copied per evaluation.
    ``targets`` is ``"x"`` (the states) or ``"y"`` (the cases' measured outputs).
    """

    def __init__(self, functions: tuple[ca.Function, ca.Function], n_z: int, cases, segments, L: int, targets: str = "x"):
        self.L, self.n = L, len(segments)
        self.x0 = np.ascontiguousarray([cases[c].x[s] for c, s in segments])
        self.U = np.ascontiguousarray(np.concatenate([cases[c].u[s : s + L - 1] for c, s in segments]))
        self.D = np.ascontiguousarray(np.concatenate([cases[c].d[s : s + L - 1] for c, s in segments]))
        self.Un = np.ascontiguousarray(np.concatenate([cases[c].u[s + 1 : s + L] for c, s in segments]))
        self.Dn = np.ascontiguousarray(np.concatenate([cases[c].d[s + 1 : s + L] for c, s in segments]))
        self.X = np.ascontiguousarray(np.concatenate([getattr(cases[c], targets)[s + 1 : s + L] for c, s in segments]))
        self.m = (L - 1) * n_z * self.n
        # p (input 0) is shared by all segments, not repeated per segment
        self._res_fn, self._jac_fn = (fn.map(f"{fn.name()}_map", "serial", self.n, [0], []) for fn in functions)

    def _evaluate(self, fn, theta, x0, outs):
        buf, run = fn.buffer()
        theta = np.ascontiguousarray(theta, dtype=float)
        x0 = self.x0 if x0 is None else np.ascontiguousarray(x0, dtype=float)
        for i, a in enumerate((theta, x0, self.U, self.D, self.Un, self.Dn, self.X)):
            buf.set_arg(i, memoryview(a))
        for i, a in enumerate(outs):
            buf.set_res(i, memoryview(a))
        run()

    def residual(self, theta, x0=None) -> np.ndarray:
        """Scaled residuals, shape (m,), segment by segment, sample by sample, channel by channel."""
        r = np.empty(self.m)
        self._evaluate(self._res_fn, theta, x0, [r])
        return r

    def jacobian_into(self, theta, r: np.ndarray, J: np.ndarray, x0=None) -> None:
        """Write the residuals (m,) into ``r`` and their Jacobian (m, n_q) into ``J`` (C-ordered)."""
        self._evaluate(self._jac_fn, theta, x0, [r, J])


def _scale(Z: np.ndarray, scale, what: str) -> np.ndarray:
    if scale is None:
        std = Z.std(axis=0)
        return np.where(std > 0, std, 1.0)
    scale = np.broadcast_to(np.asarray(scale, dtype=float), (Z.shape[1],)).copy()
    if not (np.isfinite(scale).all() and (scale > 0).all()):
        raise ConfigError(f"{what}: scale must be finite and positive, got {scale}")
    return scale


def _check_cases(model: Model, cases: Sequence[Case], n_z: int | None, what: str) -> float:
    if not cases:
        raise ConfigError(f"{what}: no cases")
    sizes = (model.nx, model.nu, model.nd)
    for c in cases:
        got = (c.x.shape[1], c.u.shape[1], c.d.shape[1])
        if got != sizes:
            raise DataError(f"case {c.name!r}: (n_x, n_u, n_d) = {got}, the model has {sizes}")
        if n_z is not None and (c.y is None or c.y.shape[1] != n_z):
            raise DataError(f"case {c.name!r}: y has {None if c.y is None else c.y.shape[1]} columns, {n_z} outputs are fitted")
    dts = np.array([c.dt for c in cases])
    if not np.allclose(dts, dts[0], rtol=1e-9):
        raise ConfigError(f"{what}: all cases must share one sample step, got {np.unique(dts)}")
    return float(dts[0])


def _substeps(model: Model, cases, segments, dt: float, p) -> int:
    """Fewest RK4 sub-steps that keep every segment start's linearisation inside RK4's
    stability region (see :func:`tmscal.models.simulate.choose_substeps`)."""
    n = 1
    for c, s in segments:
        case = cases[c]
        lam = eigenvalues(model, case.x[s], case.u[s], case.d[s], p)
        if np.all(np.isfinite(lam)):
            n = max(n, choose_substeps(lam, dt))
    return n


def _output_indices(model: Model, outputs) -> list[int] | None:
    if outputs is None:
        return None
    names = model.output_names
    idx = []
    for o in outputs:
        if isinstance(o, str):
            if o not in names:
                raise ConfigError(f"estimate: {o!r} is not an output of model {model.name!r} ({names})")
            idx.append(names.index(o))
        else:
            idx.append(int(o))
    return idx


def _free_indices(model: Model, free_x0) -> list[int]:
    names = model.state_names
    out = []
    for s in free_x0:
        if isinstance(s, str):
            if s not in names:
                raise ConfigError(f"estimate: free_x0 {s!r} is not a state of model {model.name!r} ({names})")
            out.append(names.index(s))
        else:
            out.append(int(s))
    return out


def estimate(
    model: Model,
    p0,
    cases: Sequence[Case],
    bounds: tuple | None = None,
    *,
    outputs: Sequence | None = None,
    free_x0: Sequence = (),
    segment_samples: int = 120,
    n_segments: int = 100,
    seed: int = 0,
    max_iter: int = 50,
    ridge: float = 0.0,
    p_scale=None,
    scale=None,
    substeps: int | None = None,
    keep_jacobian: bool = True,
    progress: Progress | None = None,
    what: str = "estimate",
) -> EstimateResult:
    """Fit the parameters ``p`` of ``model`` on segment free-run error.

    Parameters
    ----------
    model : Model
        Any protocol model; its ``f`` (and ``h`` with ``outputs``) take ``p``.
    p0 : array_like, shape (n_p,)
        The starting parameters.
    cases : sequence of Case
        Recorded cases, one sample step for all.
    bounds : (lower, upper), optional
        Bounds on ``p``, each a scalar or shape (n_p,); ``p0`` must lie within them.
    outputs : sequence of str or int, optional
        Fit these outputs of ``h`` to each case's ``y`` (same order); by default the states
        to each case's ``x``.
    free_x0 : sequence of str or int
        States whose initial value is estimated per segment (unmeasured states); the others
        start at the case's ``x`` at the segment's start (so do the free ones, as a guess).
    segment_samples : int
        ``L``, samples per segment including its start (``(L-1)·dt`` seconds simulated).
    n_segments : int
        Segments drawn (seeded) among all start samples; all of them if there are fewer.
    seed : int
    max_iter : int
        Residual evaluations allowed (least_squares ``max_nfev``; each trust-region iteration
        takes at least one).
    ridge : float
        Weight of ``Σ ((p - p₀)/s)²`` against the mean squared scaled residual.
    p_scale : array_like, shape (n_p,), optional
        The parameters' scales ``s`` (default ``|p₀|``, 1 where ``p₀ = 0``).
    scale : array_like, shape (n_z,), optional
        Residual scale per channel; the targets' standard deviation over ``cases`` by default.
    substeps : int, optional
        RK4 sub-steps per sample; by default the fewest that keep every segment start's
        eigenvalues inside RK4's stability region at ``p0``.
    keep_jacobian : bool
        Keep the Jacobian at the optimum in the result (for :meth:`EstimateResult.covariance`).
    progress : Progress, optional
    what : str
        The caller's name for itself in error messages.

    Returns
    -------
    EstimateResult

    Raises
    ------
    ConfigError
        Bad settings, or no case long enough for one segment.
    SolverError
        The model is non-finite at ``p0`` on every drawn segment.
    """
    start_time = time.perf_counter()
    out_idx = _output_indices(model, outputs)
    free = _free_indices(model, free_x0)
    dt = _check_cases(model, cases, None if out_idx is None else len(out_idx), what)
    L = int(segment_samples)
    if L < 2:
        raise ConfigError(f"{what}: segment_samples must be >= 2, got {segment_samples}")
    if not ridge >= 0:
        raise ConfigError(f"{what}: ridge must be >= 0, got {ridge}")
    p0 = np.asarray(p0, dtype=float).reshape(-1)
    if p0.shape != (len(model.params),):
        raise ConfigError(f"{what}: p0 has {p0.size} entries, model {model.name!r} has {len(model.params)} parameters")
    if p0.size == 0 and not free:
        raise ConfigError(f"{what}: nothing to estimate (no parameters, no free initial states)")
    targets = "x" if out_idx is None else "y"
    Z = np.concatenate([getattr(c, targets) for c in cases])
    sc = _scale(Z, scale, what)
    n_z = sc.size
    try:
        segments = sample_segments(cases, L, n_segments, seed)
    except ConfigError as exc:
        raise ConfigError(f"{what}: {exc}") from None
    n_sub = int(substeps) if substeps is not None else _substeps(model, cases, segments, dt, p0)

    functions = tuple(_segment_function(model, dt, n_sub, L, 1.0 / sc, j, out_idx, free) for j in (False, True))
    seg = _Segments(functions, n_z, cases, segments, L, targets)
    # segments on which the model is already non-finite at p0 cannot be fitted: drop them
    r0 = seg.residual(p0)
    finite = np.isfinite(r0.reshape(len(segments), -1)).all(axis=1)
    if not finite.any():
        raise SolverError(f"{what}: the model is not finite at the starting parameters on any of the {len(segments)} segments")
    if not finite.all():
        segments = segments[finite]
        seg = _Segments(functions, n_z, cases, segments, L, targets)
        r0 = seg.residual(p0)

    n_p, n_f, n_seg = p0.size, len(free), len(segments)
    s_p = np.where(p0 != 0, np.abs(p0), 1.0) if p_scale is None else np.broadcast_to(np.asarray(p_scale, float), p0.shape).copy()
    if not (np.isfinite(s_p).all() and (s_p > 0).all()):
        raise ConfigError(f"{what}: p_scale must be finite and positive, got {s_p}")
    x0_init = seg.x0[:, free].copy()
    s_x = np.tile(_scale(np.concatenate([c.x for c in cases])[:, free], None, what), n_seg) if n_f else np.zeros(0)
    s = np.concatenate([s_p, s_x])
    lower, upper = _delta_bounds(bounds, p0, s_p, what)
    if n_f:
        lower = np.concatenate([np.broadcast_to(lower, (n_p,)), np.full(n_seg * n_f, -np.inf)])
        upper = np.concatenate([np.broadcast_to(upper, (n_p,)), np.full(n_seg * n_f, np.inf)])
    n_res = seg.m
    n_unknown = n_p + n_seg * n_f
    root_n, root_ridge = np.sqrt(n_res), np.sqrt(ridge)
    n_rows = n_res + (n_p if ridge > 0 else 0)
    J = np.zeros((n_rows, n_unknown))
    J_seg = np.zeros((n_res, n_p + n_f)) if n_f else None  # each segment's own columns, before scattering
    r_buf = np.empty(n_res)

    def unpack(delta):
        q = delta * s
        p = p0 + q[:n_p]
        if not n_f:
            return p, None
        x0 = seg.x0.copy()
        x0[:, free] = x0_init + q[n_p:].reshape(n_seg, n_f)
        return p, x0

    def fun(delta):
        p, x0 = unpack(delta)
        r = seg.residual(p, x0) / root_n
        return np.concatenate([r, root_ridge * delta[:n_p]]) if ridge > 0 else r

    rows = n_res // max(n_seg, 1)

    with of(progress).task("output-error fit", total=max_iter) as advance:

        def jac(delta):
            p, x0 = unpack(delta)
            if n_f:
                seg.jacobian_into(p, r_buf, J_seg, x0)
                J[:n_res, :n_p] = J_seg[:, :n_p]
                for i in range(n_seg):
                    J[i * rows : (i + 1) * rows, n_p + i * n_f : n_p + (i + 1) * n_f] = J_seg[i * rows : (i + 1) * rows, n_p:]
            else:
                seg.jacobian_into(p, r_buf, J[:n_res])
            J[:n_res] *= s / root_n
            if ridge > 0:
                J[n_res:, :n_p] = root_ridge * np.eye(n_p)
            advance(1)
            return J

        sol = least_squares(
            fun, np.zeros(n_unknown), jac=jac, bounds=(lower, upper), method="trf", x_scale="jac",
            max_nfev=int(max_iter), tr_solver="exact",
        )
    p1, x0_1 = unpack(sol.x)
    r1 = seg.residual(p1, x0_1)
    jacobian = None
    if keep_jacobian:
        jacobian = np.asarray(sol.jac)[:n_res]
        jacobian *= root_n / s  # in place: ∂r/∂(p, x0) of the scaled (not averaged) residuals
    return EstimateResult(
        success=bool(sol.success),
        status=LEAST_SQUARES_STATUS.get(int(sol.status), str(sol.status)),
        iterations=int(sol.njev or 0),
        wall_s=time.perf_counter() - start_time,
        message=str(sol.message),
        p=p1,
        p0=p0,
        names=[q.name for q in model.params],
        channels=model.state_names if out_idx is None else [model.output_names[k] for k in out_idx],
        cost_before=float(np.mean(r0**2)),
        cost_after=float(np.mean(r1**2)),
        rmse_before=_rmse(r0, sc),
        rmse_after=_rmse(r1, sc),
        residual=r1,
        jacobian=jacobian,
        x0=seg.x0 if x0_1 is None else x0_1,
        free_x0=free,
        segments=segments,
        n_dropped=int((~finite).sum()),
        segment_samples=L,
        substeps=n_sub,
        scale=sc,
        jacobian_bytes=int(J.nbytes),
        nfev=int(sol.nfev),
    )


def _rmse(r: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Per-channel RMSE in the channels' units from scaled residuals ordered channel-fastest."""
    return np.sqrt(np.mean(r.reshape(-1, scale.size) ** 2, axis=0)) * scale


def _delta_bounds(bounds, p0: np.ndarray, s: np.ndarray, what: str):
    if bounds is None:
        return -np.inf, np.inf
    lo, hi = (np.broadcast_to(np.asarray(b, dtype=float), p0.shape) for b in bounds)
    if np.any(p0 < lo) or np.any(p0 > hi):
        k = int(np.flatnonzero((p0 < lo) | (p0 > hi))[0])
        raise ConfigError(f"{what}: parameter {k} = {p0[k]:g} of the start lies outside its bounds [{lo[k]:g}, {hi[k]:g}]")
    return (lo - p0) / s, (hi - p0) / s
