"""Simulate a :class:`~tmscal.models.protocol.Model` over a sampled time grid.

Inputs ``u`` and disturbances ``d`` are held constant over each sample interval
``[t_k, t_k+1)`` (zero-order hold). Two integrators:

* ``"rk4"``: fixed-step classical Runge-Kutta with ``substeps`` steps per sample. Unless the
  caller fixes it, ``substeps`` is the smallest number for which every eigenvalue ``λ`` of
  ``df/dx`` at the start point ``(x0, u[0], d[0])`` satisfies ``|R(hλ / margin)| <= 1``, with
  ``R(z) = 1 + z + z²/2 + z³/6 + z⁴/24`` the RK4 stability polynomial, ``h = dt / substeps``
  and ``margin = 0.8`` (on the real axis: ``|λ|·h <= 0.8 · 2.785``). An unstable mode
  (``Re λ > 0``) has no stability region; it gets ``|λ|·h <= 0.8 · 2.785`` for accuracy.
* ``"cvodes"``: SUNDIALS CVODES (BDF, Newton) through :func:`casadi.integrator`, for stiff models.

``"auto"`` uses RK4 unless it would need more than :data:`MAX_RK4_SUBSTEPS` sub-steps.

Speed: one CasADi Function advances a chunk of :data:`CHUNK` samples (``mapaccum`` of the
sample step), so a simulation is a handful of calls; the functions are cached per model, step
and sub-steps, so repeated simulations of one model do not rebuild them. The state bounds and
finiteness are checked after each chunk; the first offending sample stops the run with
``status="diverged"`` and the trajectory up to the last good sample.
"""

from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tmscal.errors import ConfigError
from tmscal.models.casadi_tools import cached, symbols
from tmscal.models.compiled import jit_options
from tmscal.models.linearise import linearise
from tmscal.models.protocol import Model, casadi_name
from tmscal.results import SolveResult

RK4_REAL_LIMIT = 2.785
"""Where RK4's stability region meets the negative real axis (≈ 2.7853)."""
STABILITY_MARGIN = 0.8
"""Eigenvalues are kept inside this fraction of RK4's stability region."""
MAX_RK4_SUBSTEPS = 50
"""``method="auto"`` switches to CVODES above this many RK4 sub-steps per sample."""
CHUNK = 200
"""Samples advanced per CasADi call; bounds and NaN are checked between chunks."""
CVODES_OPTIONS = {
    "abstol": 1e-10,
    "reltol": 1e-10,
    "max_num_steps": 10_000,
    "disable_internal_warnings": True,
    "show_eval_warnings": False,
}

# Radii of RK4's stability region in the closed left half-plane: min and max over directions.
_RK4_R_INNER = 2.615
_RK4_R_OUTER = 2.961


@dataclass(kw_only=True)
class SimulationResult(SolveResult):
    """A simulated trajectory; a :class:`~tmscal.results.SolveResult` with the arrays.

    ``status`` is ``"ok"``, ``"diverged"`` (left the state bounds or became NaN/inf) or
    ``"failed"`` (CVODES could not advance and no divergence was found); ``iterations`` counts
    integrator steps (RK4 steps, or sample intervals for CVODES).

    Attributes
    ----------
    t : ndarray, shape (n_t,)
        Sample times up to the last good sample (shorter than the input grid after a divergence).
    x : ndarray, shape (n_t, n_x)
    y : ndarray, shape (n_t, n_y)
        ``h(x_k, u_k, d_k, p)`` at each sample.
    method : str
        ``"rk4"`` or ``"cvodes"`` (what ran, after ``"auto"`` chose).
    substeps : int or None
        RK4 sub-steps per sample (None for CVODES).
    h : float or None
        RK4 step ``dt / substeps``.
    max_abs_eig : float
        Largest ``|λ|`` of ``df/dx`` at the start point.
    substeps_reason : str
        How the integrator and sub-steps were chosen.
    t_diverged : float or None
        Time of the first offending sample (NaN/inf or out of bounds).
    state_diverged : str or None
        Name of the state (or output) that left.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    method: str
    substeps: int | None
    h: float | None
    max_abs_eig: float
    substeps_reason: str
    t_diverged: float | None = None
    state_diverged: str | None = None

    @property
    def solve(self) -> SolveResult:
        """The plain :class:`SolveResult` (for a :class:`~tmscal.results.SolverTally`)."""
        return SolveResult(self.success, self.status, self.iterations, self.wall_s, self.message)

    def to_dict(self) -> dict:
        """The scalar facts (no arrays), JSON-ready."""
        return {
            **self.solve.to_dict(),
            "method": self.method,
            "substeps": self.substeps,
            "h": self.h,
            "max_abs_eig": self.max_abs_eig,
            "substeps_reason": self.substeps_reason,
            "t_diverged": self.t_diverged,
            "state_diverged": self.state_diverged,
            "n_samples": int(self.t.shape[0]),
        }


# --- sub-step choice -----------------------------------------------------------------
def rk4_amplification(z) -> np.ndarray:
    """``|R(z)|`` for the RK4 stability polynomial ``R(z) = 1 + z + z²/2 + z³/6 + z⁴/24``."""
    z = np.asarray(z, dtype=complex)
    return np.abs(1 + z * (1 + z * (1 / 2 + z * (1 / 6 + z / 24))))


def rk4_step_ok(eigvals, h: float, margin: float = STABILITY_MARGIN) -> bool:
    """Whether the RK4 step ``h`` keeps every eigenvalue inside the margin-scaled region."""
    lam = np.asarray(eigvals, dtype=complex).reshape(-1)
    stable = lam.real <= 0
    ok_stable = np.all(rk4_amplification(h * lam[stable] / margin) <= 1 + 1e-12)
    ok_unstable = np.all(np.abs(h * lam[~stable]) <= margin * RK4_REAL_LIMIT)
    return bool(ok_stable and ok_unstable)


def choose_substeps(eigvals, dt: float, margin: float = STABILITY_MARGIN) -> int:
    """Fewest RK4 sub-steps per sample ``dt`` for which :func:`rk4_step_ok` holds.

    Parameters
    ----------
    eigvals : array_like, shape (n,)
        Eigenvalues of ``df/dx`` (complex allowed).
    dt : float
        Sample step.
    """
    lam = np.asarray(eigvals, dtype=complex).reshape(-1)
    if not np.all(np.isfinite(lam)):
        raise ConfigError(f"cannot choose RK4 sub-steps: df/dx at the start point has eigenvalues {lam}")
    r = dt * float(np.max(np.abs(lam), initial=0.0)) / margin
    n_lo = max(1, math.ceil(r / _RK4_R_OUTER))
    n_hi = max(n_lo, math.ceil(r / min(_RK4_R_INNER, RK4_REAL_LIMIT)))
    for n in range(n_lo, n_hi + 1):
        if rk4_step_ok(lam, dt / n, margin):
            return n
    return n_hi


# --- CasADi function builders (cached) -------------------------------------------------
def _rk4(model: Model, x, u, d, p, dt: float, substeps: int):
    h = dt / substeps
    for _ in range(substeps):
        k1 = model.f(x, u, d, p)
        k2 = model.f(x + h / 2 * k1, u, d, p)
        k3 = model.f(x + h / 2 * k2, u, d, p)
        k4 = model.f(x + h * k3, u, d, p)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _fn_options(x, jit: bool) -> dict:
    """Common-subexpression elimination for SX; ``jit`` compiles with the C compiler."""
    opts = {"cse": True} if isinstance(x, ca.SX) else {}
    if jit:
        opts.update(jit_options(["-O3"]))
    return opts


def step_function(model: Model, dt: float, substeps: int, *, jit: bool = False) -> ca.Function:
    """The sample step ``x_{k+1} = F(x_k, u_k, d_k, p)``: ``substeps`` RK4 steps over ``dt``.

    Cached per model, ``dt`` and ``substeps``; ``jit=True`` compiles it with the C compiler
    (about 3x faster to evaluate, a fraction of a second to build).
    """
    dt, substeps = float(dt), int(substeps)
    if substeps < 1 or not dt > 0:
        raise ConfigError(f"step_function needs dt > 0 and substeps >= 1, got dt={dt}, substeps={substeps}")

    def build():
        x, u, d, p = symbols(model)
        return ca.Function(
            casadi_name(model.name, "step"), [x, u, d, p], [_rk4(model, x, u, d, p, dt, substeps)],
            ["x", "u", "d", "p"], ["x_next"], _fn_options(x, jit),
        )

    return cached(("step", dt, substeps, jit), model, build)


def _rk4_chunk(model: Model, dt: float, substeps: int, chunk: int, jit: bool) -> ca.Function:
    """``(x0, U[n_u, chunk], D[n_d, chunk], p) -> (X[n_x, chunk], Y[n_y, chunk])``.

    ``X[:, j]`` is the state after sample ``j``; ``Y[:, j] = h`` at the state before it.
    """

    def build():
        x, u, d, p = symbols(model)
        sample = ca.Function(
            "sample", [x, u, d, p], [_rk4(model, x, u, d, p, dt, substeps), model.h(x, u, d, p)], _fn_options(x, jit)
        )
        acc = sample.mapaccum("acc", chunk, [0], [0])
        x0, U, D = ca.MX.sym("x0", model.nx), ca.MX.sym("U", model.nu, chunk), ca.MX.sym("D", model.nd, chunk)
        P = ca.MX.sym("p", len(model.params))
        return ca.Function(casadi_name(model.name, "rk4_chunk"), [x0, U, D, P], acc(x0, U, D, ca.repmat(P, 1, chunk)))

    return cached(("rk4chunk", dt, substeps, chunk, jit), model, build)


def _cvodes_interval(model: Model, dt: float) -> ca.Function:
    """CVODES over one sample: ``(x0, p=[u; d; p]) -> xf``; re-initialised at every sample."""

    def build():
        x, u, d, p = symbols(model)
        dae = {"x": x, "p": ca.vertcat(u, d, p), "ode": model.f(x, u, d, p)}
        return ca.integrator(casadi_name(model.name, "cvodes"), "cvodes", dae, 0.0, dt, dict(CVODES_OPTIONS))

    return cached(("cvodes", dt), model, build)


def _cvodes_chunk(model: Model, dt: float, chunk: int) -> ca.Function:
    """``(x0, U[n_u, chunk], D[n_d, chunk], p) -> X[n_x, chunk]`` with CVODES, inputs held per sample."""

    def build():
        one = _cvodes_interval(model, dt)
        x0, U, D = ca.MX.sym("x0", model.nx), ca.MX.sym("U", model.nu, chunk), ca.MX.sym("D", model.nd, chunk)
        P = ca.MX.sym("p", len(model.params))
        xk, ud = ca.MX.sym("x", model.nx), ca.MX.sym("ud", model.nu + model.nd + len(model.params))
        sample = ca.Function("sample", [xk, ud], [one(x0=xk, p=ud)["xf"]])
        X = sample.mapaccum("acc", chunk, [0], [0])(x0, ca.vertcat(U, D, ca.repmat(P, 1, chunk)))
        return ca.Function(casadi_name(model.name, "cvodes_chunk"), [x0, U, D, P], [X])

    return cached(("cvodeschunk", dt, chunk), model, build)


def _output_map(model: Model, chunk: int) -> ca.Function:
    return cached(("hmap", chunk), model, lambda: model.h.map(chunk))


def eigenvalues(model: Model, x, u, d, p=None) -> np.ndarray:
    """Eigenvalues of ``df/dx`` at ``(x, u, d, p)``, shape (n_x,), complex."""
    return np.linalg.eigvals(linearise(model, x, u, d, p).A)


# --- the simulation ----------------------------------------------------------------------
def _check_inputs(model: Model, t, x0, u, d, p):
    t = np.asarray(t, dtype=float).reshape(-1)
    if t.size < 1:
        raise ConfigError("simulate: t is empty")
    dt = float(t[1] - t[0]) if t.size > 1 else 1.0
    if t.size > 1 and (not dt > 0 or not np.allclose(np.diff(t), dt, rtol=1e-9, atol=1e-12 * abs(t[-1]))):
        raise ConfigError(f"simulate: t must be increasing with a uniform step, got steps {np.unique(np.diff(t))[:5]}")
    x0 = np.asarray(x0, dtype=float).reshape(-1)
    if x0.shape != (model.nx,):
        raise ConfigError(f"simulate: x0 has shape {x0.shape}, model {model.name!r} has {model.nx} states")
    arrays = []
    for label, a, sig in (("u", u, model.inputs), ("d", d, model.disturbances)):
        a = np.zeros((t.size, 0)) if a is None and not sig else np.asarray(a, dtype=float)
        if a.ndim == 1 and len(sig) == 1:
            a = a[:, None]
        if a.shape != (t.size, len(sig)):
            raise ConfigError(f"simulate: {label} has shape {a.shape}, expected ({t.size}, {len(sig)}) (n_t, n_{label})")
        bad = ~np.isfinite(a)
        if bad.any():
            row, col = np.argwhere(bad)[0]
            raise ConfigError(f"simulate: {label}[{row}, {sig[col].name!r}] is {a[row, col]}, expected a finite number")
        arrays.append(a)
    p = model.p if p is None else np.asarray(p, dtype=float).reshape(-1)
    if p.shape != (len(model.params),):
        raise ConfigError(f"simulate: p has shape {p.shape}, model {model.name!r} has {len(model.params)} parameters")
    return t, dt, x0, arrays[0], arrays[1], p


def _first_bad(model: Model, X: np.ndarray, lo, hi, check_bounds: bool):
    """Index of the first row of ``X`` (n, n_x) that is non-finite or out of bounds, and why."""
    nonfinite = ~np.isfinite(X)
    bad = nonfinite.copy()
    if check_bounds:
        with np.errstate(invalid="ignore"):
            bad |= (X < lo) | (X > hi)
    rows = np.flatnonzero(bad.any(axis=1))
    if rows.size == 0:
        return None
    j = int(rows[0])
    col = int(np.flatnonzero(bad[j])[0])
    name, value = model.states[col].name, X[j, col]
    if nonfinite[j, col]:
        return j, name, f"state {name!r} became {value}"
    return j, name, f"state {name!r} = {value:.6g} left its bounds [{lo[col]:g}, {hi[col]:g}]"


def _choose_method(model, method, substeps, dt, x0, u0, d0, p):
    lam = eigenvalues(model, x0, u0, d0, p)
    max_eig = float(np.max(np.abs(lam), initial=0.0))
    needed = choose_substeps(lam, dt)
    bound = f"|R(hλ/{STABILITY_MARGIN})| <= 1 for every eigenvalue λ of df/dx at the start (max |λ| = {max_eig:.4g} 1/s)"
    if method not in ("auto", "rk4", "cvodes"):
        raise ConfigError(f"simulate: method must be 'auto', 'rk4' or 'cvodes', got {method!r}")
    if method == "cvodes" or (method == "auto" and substeps is None and needed > MAX_RK4_SUBSTEPS):
        why = "requested" if method == "cvodes" else f"RK4 would need {needed} sub-steps (> {MAX_RK4_SUBSTEPS})"
        return "cvodes", None, max_eig, f"CVODES (BDF): {why}"
    if substeps is not None:
        n = int(substeps)
        ok = rk4_step_ok(lam, dt / n)
        return "rk4", n, max_eig, (
            f"RK4 with {n} sub-steps given by the caller; {bound} {'holds' if ok else 'FAILS'} (needs {needed})"
        )
    return "rk4", needed, max_eig, f"RK4 with {needed} sub-steps (h = {dt / needed:.4g} s), the fewest for which {bound}"


def simulate(
    model: Model,
    t,
    x0,
    u,
    d,
    p=None,
    method: str = "auto",
    substeps: int | None = None,
    check_bounds: bool = True,
    *,
    jit: bool = False,
) -> SimulationResult:
    """Simulate ``model`` on the grid ``t`` with inputs held per sample.

    Parameters
    ----------
    model : Model
    t : array_like, shape (n_t,)
        Increasing, uniform sample times.
    x0 : array_like, shape (n_x,)
        State at ``t[0]``.
    u : array_like, shape (n_t, n_u)
        Inputs; ``u[k]`` acts on ``[t[k], t[k+1])``. May be None when ``n_u == 0``.
    d : array_like, shape (n_t, n_d)
        Measured disturbances, held like ``u``. May be None when ``n_d == 0``.
    p : array_like, shape (n_p,), optional
        Parameters; the model's nominal ``p`` when None.
    method : {"auto", "rk4", "cvodes"}
    substeps : int, optional
        RK4 sub-steps per sample; chosen from the start point's eigenvalues when None.
    check_bounds : bool
        Stop when a state leaves its bounds (NaN/inf always stops).
    jit : bool
        Compile the RK4 step to C (see :func:`step_function`).

    Returns
    -------
    SimulationResult
    """
    start = time.perf_counter()
    t, dt, x0, u, d, p = _check_inputs(model, t, x0, u, d, p)
    lo, hi = model.bounds("states")
    if not np.all(np.isfinite(x0)):
        raise ConfigError(f"simulate: x0 = {x0} is not finite")
    if check_bounds and np.any((x0 < lo) | (x0 > hi)):
        col = int(np.flatnonzero((x0 < lo) | (x0 > hi))[0])
        raise ConfigError(
            f"simulate: x0[{model.states[col].name!r}] = {x0[col]:g} is outside its bounds [{lo[col]:g}, {hi[col]:g}]"
        )
    method, n_sub, max_eig, reason = _choose_method(model, method, substeps, dt, x0, u[0], d[0], p)

    n_t = t.size
    X = np.empty((n_t, model.nx))
    Y = np.empty((n_t, model.ny))
    X[0] = x0
    run = _run_rk4 if method == "rk4" else _run_cvodes
    n_good, iterations, failure = run(model, dt, n_sub, jit, X, Y, u, d, p, lo, hi, check_bounds)
    if n_good == n_t:
        Y[-1] = model.output(X[-1], u[-1], d[-1], p)
    status, t_div, state_div, message = "ok", None, None, f"simulated {n_t} samples"
    if failure is not None:
        j_time, state_div, why, status = failure
        t_div = float(t[0] + j_time * dt)
        message = f"{why} at t = {t_div:g} s; trajectory kept up to t = {t[n_good - 1]:g} s"
        t_div = t_div if status == "diverged" else None
    bad_y = _first_bad_output(model, Y[:n_good])
    if bad_y is not None and status == "ok":
        k, name = bad_y
        status, t_div, state_div = "diverged", float(t[k]), name
        message = f"output {name!r} became {Y[k, model.output_names.index(name)]} at t = {t[k]:g} s"
        n_good = k
    return SimulationResult(
        success=status == "ok",
        status=status,
        iterations=int(iterations),
        wall_s=time.perf_counter() - start,
        message=message,
        t=t[:n_good].copy(),
        x=X[:n_good].copy() if n_good < n_t else X,
        y=Y[:n_good].copy() if n_good < n_t else Y,
        method=method,
        substeps=n_sub,
        h=dt / n_sub if n_sub else None,
        max_abs_eig=max_eig,
        substeps_reason=reason,
        t_diverged=t_div,
        state_diverged=state_div,
    )


def _first_bad_output(model: Model, Y: np.ndarray):
    rows = np.flatnonzero(~np.isfinite(Y).all(axis=1))
    if rows.size == 0:
        return None
    k = int(rows[0])
    return k, model.outputs[int(np.flatnonzero(~np.isfinite(Y[k]))[0])].name


def _padded(a: np.ndarray, k: int, chunk: int) -> np.ndarray:
    """Rows ``k .. k+chunk`` of ``a``, C-contiguous, the last row repeated past the end.

    As CasADi reads memory column-major, this ``(chunk, n)`` block is its ``(n, chunk)`` matrix.
    """
    block = a[k : k + chunk]
    if block.shape[0] < chunk:
        block = np.vstack([block, np.repeat(a[-1:], chunk - block.shape[0], axis=0)])
    return np.ascontiguousarray(block)


def _run_rk4(model, dt, n_sub, jit, X, Y, u, d, p, lo, hi, check_bounds):
    """Fill ``X`` and ``Y`` chunk by chunk; return (n_good, steps, failure or None).

    Evaluates through CasADi's buffer interface: a C-ordered ``(CHUNK, n)`` numpy block is the
    column-major ``(n, CHUNK)`` matrix CasADi expects, so nothing is converted or copied.
    """
    n_t = X.shape[0]
    buf, evaluate = _rk4_chunk(model, dt, n_sub, CHUNK, jit).buffer()
    x_start, p = np.empty(model.nx), np.ascontiguousarray(p)
    Xc, Yc = np.empty((CHUNK, model.nx)), np.empty((CHUNK, model.ny))
    buf.set_arg(0, memoryview(x_start))
    buf.set_arg(3, memoryview(p))
    buf.set_res(0, memoryview(Xc))
    buf.set_res(1, memoryview(Yc))
    k = 0
    while k < n_t - 1:
        m = min(CHUNK, n_t - 1 - k)
        x_start[:] = X[k]
        U, D = _padded(u, k, CHUNK), _padded(d, k, CHUNK)
        buf.set_arg(1, memoryview(U))
        buf.set_arg(2, memoryview(D))
        evaluate()
        Y[k : k + m] = Yc[:m]
        bad = _first_bad(model, Xc[:m], lo, hi, check_bounds)
        if bad is not None:
            j, name, why = bad
            X[k + 1 : k + 1 + j] = Xc[:j]
            return k + 1 + j, (k + j + 1) * n_sub, (k + j + 1, name, why, "diverged")
        X[k + 1 : k + 1 + m] = Xc[:m]
        k += m
    return n_t, (n_t - 1) * n_sub, None


def _run_cvodes(model, dt, _n_sub, _jit, X, Y, u, d, p, lo, hi, check_bounds):
    """As :func:`_run_rk4` with CVODES; a failing chunk is redone sample by sample to find where."""
    n_t = X.shape[0]
    fn = _cvodes_chunk(model, dt, CHUNK)
    k = 0
    while k < n_t - 1:
        m = min(CHUNK, n_t - 1 - k)
        try:
            Xc = np.asarray(fn(X[k], _padded(u, k, CHUNK).T, _padded(d, k, CHUNK).T, p)).T[:m]
        except RuntimeError:
            return _cvodes_locate(model, dt, X, Y, u, d, p, lo, hi, check_bounds, k)
        Y[k : k + m] = _outputs(model, np.vstack([X[k : k + 1], Xc[:-1]]), u[k : k + m], d[k : k + m], p)
        bad = _first_bad(model, Xc, lo, hi, check_bounds)
        if bad is not None:
            j, name, why = bad
            X[k + 1 : k + 1 + j] = Xc[:j]
            return k + 1 + j, k + j + 1, (k + j + 1, name, why, "diverged")
        X[k + 1 : k + 1 + m] = Xc
        k += m
    return n_t, n_t - 1, None


def _outputs(model, Xs, U, D, p) -> np.ndarray:
    """``h`` at the rows of ``Xs`` (n, n_x) with inputs ``U`` (n, n_u), ``D`` (n, n_d)."""
    n = Xs.shape[0]
    hm = _output_map(model, CHUNK)
    P = np.tile(p[:, None], (1, CHUNK))
    return np.asarray(hm(_padded(Xs, 0, CHUNK).T, _padded(U, 0, CHUNK).T, _padded(D, 0, CHUNK).T, P)).T[:n]


def _cvodes_locate(model, dt, X, Y, u, d, p, lo, hi, check_bounds, k0):
    """CVODES failed in the chunk from sample ``k0``: step sample by sample to the failing one,
    then integrate that sample finely with RK4 to see whether and where the state leaves."""
    one = _cvodes_interval(model, dt)
    for k in range(k0, X.shape[0] - 1):
        Y[k] = model.output(X[k], u[k], d[k], p)
        try:
            x_next = np.asarray(one(x0=X[k], p=np.concatenate([u[k], d[k], p]))["xf"]).reshape(-1)
        except RuntimeError as err:
            return k + 1, k, _diagnose_interval(model, dt, X[k], u[k], d[k], p, lo, hi, check_bounds, k, err)
        bad = _first_bad(model, x_next[None, :], lo, hi, check_bounds)
        if bad is not None:
            return k + 1, k + 1, (k + 1, bad[1], bad[2], "diverged")
        X[k + 1] = x_next
    return X.shape[0], X.shape[0] - 1, None


def _diagnose_interval(model, dt, xk, uk, dk, p, lo, hi, check_bounds, k, err):
    """Classify a CVODES failure on ``[t_k, t_k+1)``: diverged if a fine RK4 run leaves, else failed."""
    n_fine = CHUNK
    lam = eigenvalues(model, xk, uk, dk, p)
    n_sub = min(choose_substeps(lam, dt / n_fine), MAX_RK4_SUBSTEPS) if np.all(np.isfinite(lam)) else MAX_RK4_SUBSTEPS
    Xf, _ = _rk4_chunk(model, dt / n_fine, n_sub, n_fine, False)(
        xk, np.repeat(uk[:, None], n_fine, 1), np.repeat(dk[:, None], n_fine, 1), p
    )
    bad = _first_bad(model, np.asarray(Xf).T, lo, hi, check_bounds)
    flag = next(iter(re.findall(r'"(CV_[A-Z_]+)"', str(err))), str(err).strip().splitlines()[-1])
    if bad is not None:
        j, name, why = bad
        return k + (j + 1) / n_fine, name, f"{why} (CVODES stopped: {flag})", "diverged"
    return k, None, f"CVODES could not advance the sample ({flag})", "failed"
