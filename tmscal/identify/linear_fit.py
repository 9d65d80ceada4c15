"""A linear model ``dx/dt = A(x − x̄) + B(u − ū) + E(d − d̄) + c`` fitted to recorded cases.

Two stages on the cases' measured states ``x`` (the model predicts what was measured), both on the
sampled model ``x_{k+1} − x̄ = Φ(x_k − x̄) + Γ w_k`` with ``w_k = [u_k − ū; d_k − d̄; 1]`` (inputs
held per sample):

1. **Least squares, one step ahead**, over every sample of every case (regressors scaled to unit
   spread, a small ridge).
2. **Output error** (``refine``): ``Φ, Γ`` refitted on the free-run error over ``n_segments``
   segments of ``segment_samples`` samples (each started at its measured state): what an MPC
   predicting ``N_p`` steps ahead needs, where least squares weighs only the next sample.
   Gauss-Newton (:func:`scipy.optimize.least_squares`, trust region) with the exact Jacobian from
   the sensitivity recursion ``S_{k+1} = Φ S_k + ∂(Φ x_k + Γ w_k)/∂θ``, vectorised over the
   segments in numpy. (The generic :func:`tmscal.identify.estimate.estimate` fits any model this
   way through CasADi's forward sensitivities of an RK4 step; with the ~100 entries of a
   four-state, six-input model that took ~3 s per Jacobian here, this recursion ~0.05 s.) Kept
   only where it lowers the free-run error over the whole cases.

The sampled model is made continuous by the matrix logarithm of the zero-order-hold block
``[[Φ, Γ], [0, I]] = expm([[A, [B E c]], [0, 0]]·dt)`` (exact for inputs held per sample; when
``Φ`` has eigenvalues the logarithm cannot take, forward Euler's inverse ``A = (Φ − I)/dt``). The
fit is judged by each channel's free-run RMSE over whole cases against holding the first sample
(the naive prediction).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from scipy.linalg import expm, logm
from scipy.optimize import least_squares

from tmscal.errors import ConfigError
from tmscal.identify.estimate import LEAST_SQUARES_STATUS, Case, sample_segments
from tmscal.models.linear import linear_model, matrices
from tmscal.models.protocol import Model, Signal
from tmscal.models.simulate import simulate
from tmscal.results import SolveResult


@dataclass(kw_only=True)
class LinearFit(SolveResult):
    """The outcome of :func:`fit_linear`.

    ``status`` is ``"ok"``, or ``"unstable"`` when the fitted ``A`` has an eigenvalue with a
    positive real part (the model is still returned; its use is the caller's decision).

    Attributes
    ----------
    model : Model
    method : {"least_squares", "output_error"}
        Which stage gave :attr:`model`.
    rmse : dict of str to float
        Free-run RMSE per channel over the cases (units of the channel).
    rmse_least_squares : dict of str to float
        The same for the least-squares stage.
    rmse_hold : dict of str to float
        Holding each case's first sample: the prediction without a model.
    eigenvalues : ndarray, shape (n_x,)
        Of ``A``, 1/s.
    refine : dict or None
        The output-error stage: its status, evaluations, cost before and after.
    notes : list of str
    """

    model: Model
    method: str
    rmse: dict
    rmse_least_squares: dict
    rmse_hold: dict
    eigenvalues: np.ndarray
    refine: dict | None = None
    notes: list = field(default_factory=list)

    def to_dict(self) -> dict:
        A, B, E, c = matrices(self.model)
        m = self.model
        return {
            **SolveResult(self.success, self.status, self.iterations, self.wall_s, self.message).to_dict(),
            "method": self.method, "rmse": self.rmse, "rmse_least_squares": self.rmse_least_squares,
            "rmse_hold": self.rmse_hold, "eigenvalues": [[float(v.real), float(v.imag)] for v in self.eigenvalues],
            "time_constants_s": sorted(float(-1 / v.real) for v in self.eigenvalues if v.real < 0),
            "states": m.state_names, "inputs": m.input_names, "disturbances": m.disturbance_names,
            "A": A.tolist(), "B": B.tolist(), "E": E.tolist(), "c": c.tolist(),
            "x_ref": m.meta["x_ref"], "u_ref": m.meta["u_ref"], "d_ref": m.meta["d_ref"],
            "refine": self.refine, "notes": list(self.notes),
        }


@dataclass
class _Data:
    """The cases in deviations: ``X`` per case (n, n_x) and ``W`` per case (n, n_w) = ``[u − ū, d − d̄, 1]``."""

    X: list
    W: list
    x_ref: np.ndarray
    u_ref: np.ndarray
    d_ref: np.ndarray

    @classmethod
    def of(cls, cases: Sequence[Case]) -> "_Data":
        x_ref = np.mean([c.x[0] for c in cases], axis=0)
        u_ref = np.mean([c.u[0] for c in cases], axis=0)
        d_ref = np.mean([c.d[0] for c in cases], axis=0)
        X = [c.x - x_ref for c in cases]
        W = [np.hstack([c.u - u_ref, c.d - d_ref, np.ones((len(c.t), 1))]) for c in cases]
        return cls(X, W, x_ref, u_ref, d_ref)


def one_step_least_squares(data: _Data, ridge: float = 1e-8) -> tuple[np.ndarray, np.ndarray]:
    """``(Φ, Γ)`` minimising the one-step error over every sample (stage 1)."""
    Z = np.vstack([np.hstack([X[:-1], W[:-1]]) for X, W in zip(data.X, data.W)])
    Y = np.vstack([X[1:] for X in data.X])
    nx = Y.shape[1]
    spread = Z.std(axis=0)
    spread[spread <= 0] = 1.0
    spread[-1] = 1.0
    Zs = Z / spread
    G = Zs.T @ Zs
    theta = np.linalg.solve(G + ridge * np.trace(G) / len(G) * np.eye(len(G)), Zs.T @ Y).T / spread
    return theta[:, :nx], theta[:, nx:]


def _segments(data: _Data, L: int, n_segments: int, seed: int):
    """Stacked segment data: starts (S, n_x), inputs (L−1, S, n_w), targets (L−1, S, n_x)."""
    lengths = [len(X) for X in data.X]
    fake = [type("C", (), {"t": np.empty(n)})() for n in lengths]
    idx = sample_segments(fake, L, n_segments, seed)
    x0 = np.array([data.X[c][s] for c, s in idx])
    W = np.stack([data.W[c][s:s + L - 1] for c, s in idx], axis=1)
    T = np.stack([data.X[c][s + 1:s + L] for c, s in idx], axis=1)
    return x0, W, T


def _free_run(Phi, Gamma, x0, W, sens: bool):
    """States over the segments (L−1, S, n_x) and, with ``sens``, their Jacobian (L−1, S, n_x, n_θ)."""
    nx, nw = Gamma.shape
    steps, S = W.shape[0], x0.shape[0]
    X = np.empty((steps, S, nx))
    J = np.empty((steps, S, nx, nx * nx + nx * nw)) if sens else None
    x, Sx = x0, np.zeros((S, nx, nx * nx + nx * nw))
    eye = np.eye(nx)
    for k in range(steps):
        if sens:
            # ∂(Φx + Γw)/∂Φ_ij = e_i x_j, ∂/∂Γ_ij = e_i w_j, plus Φ times the carried sensitivity
            direct = np.concatenate([np.einsum("ab,sj->sabj", eye, x).reshape(S, nx, nx * nx),
                                     np.einsum("ab,sj->sabj", eye, W[k]).reshape(S, nx, nx * nw)], axis=2)
            Sx = np.einsum("ab,sbq->saq", Phi, Sx) + direct
            J[k] = Sx
        x = x @ Phi.T + W[k] @ Gamma.T
        X[k] = x
    return X, J


def output_error(data: _Data, Phi0, Gamma0, segment_samples: int, n_segments: int, max_iter: int, seed: int):
    """``(Φ, Γ, facts)`` refitted on the segment free-run error (stage 2)."""
    nx, nw = Gamma0.shape
    L = int(min(segment_samples, max(len(X) for X in data.X)))
    x0, W, T = _segments(data, L, n_segments, seed)
    scale = np.concatenate(data.X).std(axis=0)
    scale[scale <= 0] = 1.0
    n = T.size

    def split(theta):
        return theta[:nx * nx].reshape(nx, nx), theta[nx * nx:].reshape(nx, nw)

    def fun(theta):
        X, _ = _free_run(*split(theta), x0, W, False)
        r = ((X - T) / scale).ravel() / np.sqrt(n)
        return np.where(np.isfinite(r), r, 1e6)

    def jac(theta):
        _, J = _free_run(*split(theta), x0, W, True)
        return (J / scale[None, None, :, None]).reshape(n, -1) / np.sqrt(n)

    theta0 = np.concatenate([Phi0.ravel(), Gamma0.ravel()])
    cost0 = float(np.sum(fun(theta0) ** 2))
    sol = least_squares(fun, theta0, jac=jac, method="trf", x_scale="jac", max_nfev=int(max_iter))
    Phi, Gamma = split(sol.x)
    return Phi, Gamma, {"status": LEAST_SQUARES_STATUS.get(int(sol.status), str(sol.status)), "nfev": int(sol.nfev),
                        "njev": int(sol.njev or 0), "cost_before": cost0, "cost_after": float(2 * sol.cost),
                        "segments": int(len(x0)), "segment_samples": L}


def continuous(Phi: np.ndarray, Gamma: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, str]:
    """``(A, G, how)`` with ``expm([[A, G], [0, 0]]·dt) = [[Φ, Γ], [0, I]]`` (``how = "zoh"``), else
    forward Euler's inverse (``how = "euler"``)."""
    nx, ng = Gamma.shape
    M = np.eye(nx + ng)
    M[:nx, :nx], M[:nx, nx:] = Phi, Gamma
    lam = np.linalg.eigvals(Phi)
    if np.all(np.abs(lam) > 1e-6) and not np.any((np.abs(lam.imag) < 1e-12) & (lam.real < 0)):
        with np.errstate(all="ignore"):
            Lg = logm(M)
        if np.all(np.isfinite(Lg)) and np.max(np.abs(np.imag(Lg))) < 1e-8 * max(1.0, np.max(np.abs(Lg))):
            Lg = np.real(Lg) / dt
            if np.allclose(expm(Lg * dt), M, atol=1e-8, rtol=1e-6):
                return Lg[:nx, :nx], Lg[:nx, nx:], "zoh"
    return (Phi - np.eye(nx)) / dt, Gamma / dt, "euler"


def free_run_rmse(model: Model, cases: Sequence[Case]) -> tuple[np.ndarray, bool]:
    """Per-channel RMSE of ``model``'s free runs from each case's first sample, and whether all stayed finite."""
    err, ok = [], True
    for c in cases:
        sim = simulate(model, c.t, c.x[0], c.u, c.d, check_bounds=False, method="rk4")
        if len(sim.t) < len(c.t) or not np.all(np.isfinite(sim.x)):
            ok = False
            err.append(np.full_like(c.x, 1e6))
            continue
        err.append(sim.x - c.x)
    return np.sqrt(np.mean(np.vstack(err) ** 2, axis=0)), ok


def fit_linear(
    cases: Sequence[Case],
    states: Sequence[Signal],
    inputs: Sequence[Signal],
    disturbances: Sequence[Signal],
    *,
    name: str = "linear",
    refine: bool = True,
    segment_samples: int = 300,
    n_segments: int = 60,
    max_iter: int = 30,
    seed: int = 0,
    meta: dict | None = None,
) -> LinearFit:
    """Fit a linear model to ``cases`` (see the module docstring).

    Parameters
    ----------
    cases : sequence of Case
        ``x`` (n, n_x) the measured states, ``u`` (n, n_u), ``d`` (n, n_d); one sample step.
    states, inputs, disturbances : sequence of Signal
        Names and units of the columns of ``x``, ``u`` and ``d``.
    name : str
    refine : bool
        Refit on the free-run error (stage 2).
    segment_samples, n_segments, max_iter, seed
        Stage 2's segments (drawn, seeded) and its evaluations allowed.
    meta : dict, optional
        Stored with the model (where the data came from).

    Returns
    -------
    LinearFit
    """
    t0 = time.perf_counter()
    if not cases:
        raise ConfigError(f"{name}: no cases to fit")
    states, inputs, disturbances = tuple(states), tuple(inputs), tuple(disturbances)
    for c in cases:
        if c.x.shape[1] != len(states) or c.u.shape[1] != len(inputs) or c.d.shape[1] != len(disturbances):
            raise ConfigError(f"{name}: case {c.name!r} has (x, u, d) columns {(c.x.shape[1], c.u.shape[1], c.d.shape[1])}, "
                              f"the model {(len(states), len(inputs), len(disturbances))}")
    dts = {round(c.dt, 12) for c in cases}
    if len(dts) != 1:
        raise ConfigError(f"{name}: the cases have different sample steps {sorted(dts)}")
    dt, nu, nd = cases[0].dt, len(inputs), len(disturbances)
    data = _Data.of(cases)

    def model_of(Phi, Gamma, how):
        A, G, inverse = continuous(Phi, Gamma, dt)
        return linear_model(name, states, inputs, disturbances, A, G[:, :nu], G[:, nu:nu + nd], G[:, -1],
                            data.x_ref, data.u_ref, data.d_ref, {**(meta or {}), "fit": how, "continuous_from": inverse})

    Phi, Gamma = one_step_least_squares(data)
    ls_model = model_of(Phi, Gamma, "least_squares")
    chan = [s.name for s in states]
    rmse_ls, ok_ls = free_run_rmse(ls_model, cases)
    hold = np.sqrt(np.mean(np.vstack([c.x - c.x[0] for c in cases]) ** 2, axis=0))
    model, method, rmse, refined, iters, notes = ls_model, "least_squares", rmse_ls, None, 0, []
    if not ok_ls:
        notes.append("the least-squares model's free run diverges on some case")
    if refine:
        Phi2, Gamma2, refined = output_error(data, Phi, Gamma, segment_samples, n_segments, max_iter, seed)
        iters = refined["njev"]
        oe_model = model_of(Phi2, Gamma2, "output_error")
        rmse_oe, ok_oe = free_run_rmse(oe_model, cases)
        rel = lambda r: float(np.sum((r / np.where(hold > 0, hold, 1.0)) ** 2))  # noqa: E731
        if ok_oe and rel(rmse_oe) < rel(rmse_ls):
            model, method, rmse = oe_model, "output_error", rmse_oe
        else:
            notes.append("the output-error refit did not lower the free-run error over the cases; the least-squares model is kept")
    lam = np.linalg.eigvals(matrices(model)[0])
    unstable = bool(np.any(lam.real > 0))
    return LinearFit(
        success=True, status="unstable" if unstable else "ok", iterations=iters, wall_s=time.perf_counter() - t0,
        message="A has an eigenvalue with positive real part" if unstable else "",
        model=model, method=method, rmse=dict(zip(chan, map(float, rmse))), rmse_least_squares=dict(zip(chan, map(float, rmse_ls))),
        rmse_hold=dict(zip(chan, map(float, hold))), eigenvalues=lam, refine=refined, notes=notes,
    )
