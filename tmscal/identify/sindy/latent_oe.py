"""A start for the latent rung from a linear output-error fit of the measured states and ``n`` latent states.

The latent fit (:func:`tmscal.identify.sindy.latent.fit`) refines every coefficient on free-run
error, from a start. Started from the lower rung with uncoupled latent states, or from a
least-squares fit of noisy derivatives, it can end far from what its structure reaches: a
wall's heat flux through two latent states, whose three linear modes a hand output-error fit
brings to 0.14 W/m², came out at 1.5 W/m². This module fits that linear structure directly,
in discrete time (inputs held per sample),

    x_{k+1} = Φ x_k + Γ w_k + K z_k,      z_{k+1} = diag(φ) z_k + G u_k,

``w = [u; d; 1]`` (the logged inputs, the disturbances, a constant), ``u`` the logged inputs
(the latent states follow the commands, as in the rung), ``φ_i = exp(-dt/τ_i)``, by
:func:`scipy.optimize.least_squares` on the free-run error of the measured states over the whole
training pieces (each started at its first measured state, the latent states run over the
inputs before it from rest). Each simulation is a handful of :func:`scipy.signal.lfilter` calls
on the modes, so the finite-difference Jacobian is cheap. Started from the one-step least
squares fit at a few spreads of ``τ``.

The fit is made continuous (:func:`tmscal.identify.linear_fit.continuous`); its latent block
``(A, B)`` gives the rung's latent dynamics, and its derivatives along the training pieces are
the targets the rung's coefficients are regressed on (:func:`tmscal.identify.sindy.latent.regressed`),
so the start is the lower rung's library reproducing this linear model where it can.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import lfilter

from tmscal.identify.linear_fit import continuous
from tmscal.identify.pieces import Piece

MAX_NFEV = 100
"""Residual evaluations of each start's fit (each its Jacobian's columns too: ~20 of them)."""


def _modes_run(Phi: np.ndarray, drive: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """``x_{k+1} = Φ x_k + drive_k`` from ``x0``, shape (n, n_x): mode by mode (``lfilter`` each),
    or step by step where ``Φ`` is too close to defective to diagonalise."""
    lam, V = np.linalg.eig(Phi)
    x = np.empty((len(drive), len(x0)))
    x[0] = x0
    if not np.all(np.isfinite(lam)) or np.linalg.cond(V) > 1e10:
        for k in range(len(drive) - 1):
            x[k + 1] = Phi @ x[k] + drive[k]
        return x
    Vi = np.linalg.inv(V)
    q0, qd = Vi @ x0, drive[:-1] @ Vi.T
    q = np.empty((len(drive) - 1, len(lam)), dtype=complex)
    for i, mu in enumerate(lam):
        q[:, i] = lfilter([1.0], [1.0, -mu], qd[:, i], zi=[mu * q0[i]])[0]
    x[1:] = np.real(q @ V.T)
    return x


class _Problem:
    """The training pieces as the fit sees them: measured states, ``w``, the commands with their lead-in."""

    def __init__(self, pieces: list[Piece], n_in: int, n: int, dt: float):
        self.n, self.dt, self.n_in = n, dt, n_in
        self.X = [p.x for p in pieces]
        self.U = []
        self.W = []
        self.n_lead = []
        for p in pieces:
            u = (p.u_cmd if p.u_cmd is not None else p.u)[:, :n_in]
            lead = p.u_lead[:, :n_in] if p.u_lead is not None and len(p.u_lead) else np.zeros((0, n_in))
            self.U.append(np.vstack([lead, u]))
            self.n_lead.append(len(lead))
            self.W.append(np.hstack([u, p.d, np.ones((p.n, 1))]))
        self.n_x = self.X[0].shape[1]
        self.n_w = self.W[0].shape[1]
        allx = np.vstack(self.X)
        s = allx.std(axis=0)
        self.scale = np.where(s > 0, s, 1.0)

    # θ = [vec Φ, vec Γ, vec K, log τ, vec G]
    def unpack(self, th):
        nx, nw, n, m = self.n_x, self.n_w, self.n, self.n_in
        i = 0
        Phi = th[i:i + nx * nx].reshape(nx, nx)
        i += nx * nx
        Gam = th[i:i + nx * nw].reshape(nx, nw)
        i += nx * nw
        K = th[i:i + nx * n].reshape(nx, n)
        i += nx * n
        tau = np.exp(th[i:i + n])
        i += n
        G = th[i:i + n * m].reshape(n, m)
        return Phi, Gam, K, tau, G

    def latent(self, tau, G, j):
        """``z`` over piece ``j``, shape (n_j, n): run from rest for its first command over the lead-in."""
        phi = np.exp(-self.dt / tau)
        U = self.U[j]
        drive = U @ G.T
        z = np.empty((len(U), self.n))
        for i in range(self.n):
            z0 = drive[0, i] / max(1.0 - phi[i], 1e-12)
            y, _ = lfilter([1.0], [1.0, -phi[i]], drive[:-1, i], zi=[phi[i] * z0])
            z[0, i], z[1:, i] = z0, y
        return z[self.n_lead[j]:]

    def simulate(self, th, j):
        Phi, Gam, K, tau, G = self.unpack(th)
        z = self.latent(tau, G, j)
        drive = self.W[j] @ Gam.T + z @ K.T
        with np.errstate(all="ignore"):
            return _modes_run(Phi, drive, self.X[j][0]), z

    def residual(self, th):
        out = []
        for j in range(len(self.X)):
            x, _ = self.simulate(th, j)
            r = (x - self.X[j]) / self.scale
            out.append(np.where(np.isfinite(r), r, 1e6).ravel())
        return np.concatenate(out)

    def start(self, tau):
        """θ of the one-step least squares fit with the latent states at ``tau`` (each following the inputs' mean)."""
        m = self.n_in
        G = np.tile(((1.0 - np.exp(-self.dt / tau)) / m)[:, None], (1, m))
        rows, nxt = [], []
        for j in range(len(self.X)):
            z = self.latent(tau, G, j)
            rows.append(np.hstack([self.X[j][:-1], self.W[j][:-1], z[:-1]]))
            nxt.append(self.X[j][1:])
        Z, Y = np.vstack(rows), np.vstack(nxt)
        colscale = np.where(Z.std(axis=0) > 0, Z.std(axis=0), np.maximum(np.abs(Z).max(axis=0), 1.0))
        sol = np.linalg.lstsq(Z / colscale, Y, rcond=None)[0] / colscale[:, None]  # (n_x + n_w + n, n_x)
        nx, nw = self.n_x, self.n_w
        Phi, Gam, K = sol[:nx].T, sol[nx:nx + nw].T, sol[nx + nw:].T
        return np.concatenate([Phi.ravel(), Gam.ravel(), K.ravel(), np.log(tau), G.ravel()])


def fit(pieces: list[Piece], n_in: int, n: int, dt: float, tau_spreads: list[np.ndarray]):
    """The linear output-error model of the measured states and ``n`` latent states on ``pieces``.

    Parameters
    ----------
    pieces : list of Piece
        Training pieces (filtered states ``x`` (n_j, n_x), disturbances ``d``; the commands are
        the first ``n_in`` columns of ``u_cmd`` or ``u``).
    tau_spreads : list of ndarray, each shape (n,)
        The latent time constants each start is tried at, s.

    Returns
    -------
    dict or None
        ``A`` (n_x + n, n_x + n) and ``B`` (n_x + n, n_w) continuous, ``w = [u; d; 1]``; ``cost``
        (mean square scaled free-run error), ``tau`` (s), ``nfev``; None when no start gave a
        finite stable fit.
    """
    prob = _Problem(pieces, n_in, n, dt)
    best = None
    for tau in tau_spreads:
        th0 = prob.start(np.asarray(tau, dtype=float))
        if not np.all(np.isfinite(th0)):
            continue
        try:
            res = least_squares(prob.residual, th0, method="trf", x_scale="jac", max_nfev=MAX_NFEV)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if np.isfinite(res.cost) and (best is None or res.cost < best.cost):
            best = res
    if best is None:
        return None
    Phi, Gam, K, tau, G = prob.unpack(best.x)
    nx = prob.n_x
    Pf = np.zeros((nx + n, nx + n))
    Pf[:nx, :nx], Pf[:nx, nx:], Pf[nx:, nx:] = Phi, K, np.diag(np.exp(-dt / tau))
    Gf = np.zeros((nx + n, prob.n_w))
    Gf[:nx], Gf[nx:, :n_in] = Gam, G
    if np.any(np.abs(np.linalg.eigvals(Pf)) >= 1.0):
        return None
    A, B, how = continuous(Pf, Gf, dt)
    return {"A": A, "B": B, "how": how, "cost": float(2 * best.cost / best.fun.size), "tau": tau.tolist(),
            "nfev": int(best.nfev), "prob": prob, "theta": best.x}
