"""§VI: recalibration for a new engine from its closed-loop logs.

The feedforward map is a function of the heat the engine rejects and of the flows
(``svm.features = "heat_flow"``), not of the engine, so a new engine only needs its
heat-rejection coefficients; with them the same map, fed the new engine's heat, gives the new
feedforward, and the feedback is redesigned on the model with the new coefficients.

The coefficients come from recursive least squares (44)-(45) on the engine block of the
identified model, driven by what the logs measure: the engine inlet temperatures and flows,
speed and load. With the flows given, the block is linear in its states and in the heat it
receives, so its outlet temperatures are exactly affine in the coefficients::

    T_out(t) = T_free(t) + Σ_k a_k φ_k(t)

with ``T_free`` its response to the inlet temperatures and the fixed part of the heat (``a_0``,
kept at the old engine's value, as the paper assumes) and ``φ_k`` its response to ``∂Q/∂a_k``
(speed, load, their product) from rest. The block is taken from the model's own ``f``: its
states keep their equations, and the states the recipe names as mixed into each loop's inlet
are set to the measured inlet temperature (the inlet is a convex mix of them). The first
``burn_in_s`` seconds, where the unknown initial block temperatures still matter, are left out.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
from scipy.optimize import least_squares, minimize_scalar

from tmscal.calibrate.rls import RecursiveLeastSquares, RLSResult
from tmscal.errors import ConfigError, DataError
from tmscal.models.protocol import Model
from tmscal.models.simulate import choose_substeps


@dataclass
class EngineBlock:
    """The engine block of a model, with the loops' inlet temperatures as inputs.

    Attributes
    ----------
    model : Model
    states : list of str
        The block's states.
    outputs : list of str
        The loops' outlet-temperature states (among ``states``), one per loop.
    coefficients : list of str
        Parameter names of the coefficients identified (``a_k``).
    f : casadi.Function
        ``(x_E, T_in, d, p) -> dx_E/dt``.
    """

    model: Model
    states: list[str]
    outputs: list[str]
    coefficients: list[str]
    f: ca.Function
    jac_x: ca.Function
    jac_a: ca.Function

    def _runner(self, dt: float, sub: int, n: int) -> ca.Function:
        """``(z0, T_in[n_l, n], T_in_next[n_l, n], D[n_d, n], p) -> Z[n_z, n]``: ``n`` samples of the
        block and its sensitivities (``z = [x; vec(S)]``, ``S`` column-major), RK4 with ``sub``
        sub-steps, the inlet temperatures linear between samples, speed and load held."""
        key = (float(dt), int(sub), int(n))
        cache = self.__dict__.setdefault("_runners", {})
        if key in cache:
            return cache[key]
        nE, nc = len(self.states), len(self.coefficients) + len(self.states)
        nl = self.f.size1_in(1)
        z, ti0, ti1 = ca.SX.sym("z", nE * (1 + nc)), ca.SX.sym("ti0", nl), ca.SX.sym("ti1", nl)
        d, p = ca.SX.sym("d", self.f.size1_in(2)), ca.SX.sym("p", self.f.size1_in(3))

        def rhs(zz, frac):
            x, S = zz[:nE], ca.reshape(zz[nE:], nE, nc)
            ti = ti0 + frac * (ti1 - ti0)
            A, B = self.jac_x(x, ti, d, p), self.jac_a(x, ti, d, p)
            dS = ca.mtimes(A, S) + ca.horzcat(B, ca.SX.zeros(nE, nE))
            return ca.vertcat(self.f(x, ti, d, p), ca.reshape(dS, -1, 1))

        h = dt / sub
        zz = z
        for j in range(sub):
            a, b, c = j / sub, (j + 0.5) / sub, (j + 1) / sub
            k1 = rhs(zz, a)
            k2 = rhs(zz + h / 2 * k1, b)
            k3 = rhs(zz + h / 2 * k2, b)
            k4 = rhs(zz + h * k3, c)
            zz = zz + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        step = ca.Function("engine_block_step", [z, ti0, ti1, d, p], [zz])
        z0 = ca.MX.sym("z0", z.numel())
        T0, T1, Dm, P = ca.MX.sym("T0", nl, n), ca.MX.sym("T1", nl, n), ca.MX.sym("D", d.numel(), n), ca.MX.sym("P", p.numel())
        acc = step.mapaccum("acc", n)
        cache[key] = ca.Function("engine_block_run", [z0, T0, T1, Dm, P], [acc(z0, T0, T1, Dm, ca.repmat(P, 1, n))])
        return cache[key]

    @classmethod
    def of(cls, model: Model, states, outputs, inlet_states, coefficients) -> "EngineBlock":
        names = model.state_names
        pnames = [s.name for s in model.params]
        missing = [n for n in list(states) + list(outputs) + [s for ss in inlet_states for s in ss] if n not in names]
        missing += [c for c in coefficients if c not in pnames]
        if missing:
            raise ConfigError(f"engine block of model {model.name!r}: {missing} are not among its states or parameters")
        iE = [names.index(n) for n in states]
        xE, Tin = ca.SX.sym("xE", len(iE)), ca.SX.sym("Tin", len(inlet_states))
        d, p = ca.SX.sym("d", model.nd), ca.SX.sym("p", len(pnames))
        lo, hi = model.bounds("inputs")
        u = ca.DM(np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0))
        parts = [ca.SX(0.0)] * model.nx
        for k, i in enumerate(iE):
            parts[i] = xE[k]
        for j, ss in enumerate(inlet_states):
            for s in ss:
                parts[names.index(s)] = Tin[j]
        # the block's rows must not depend on the inputs once the inlet states are set (the inputs
        # only act through the inlet mix): checked numerically below
        x_full = ca.vertcat(*parts)
        fE = model.f(x_full, u, d, p)[iE]
        ut = ca.SX.sym("u", model.nu)
        probe = ca.Function("probe", [xE, Tin, d, p, ut], [ca.jacobian(model.f(x_full, ut, d, p)[iE], ut)])
        rng = np.random.default_rng(0)
        J = np.asarray(probe(rng.uniform(60, 110, len(iE)), rng.uniform(60, 110, len(inlet_states)),
                             np.where(np.isfinite(model.bounds("disturbances")[1]), 0.5 * model.bounds("disturbances")[1], 1.0),
                             model.p, np.asarray(u).reshape(-1)))
        if np.max(np.abs(J)) > 1e-9:
            raise ConfigError(f"engine block of model {model.name!r}: its equations still depend on the inputs once the inlet "
                              "states are set; [analysis] inlet_states must name every state mixed into each loop's inlet")
        ia = [pnames.index(c) for c in coefficients]
        f = ca.Function("engine_block", [xE, Tin, d, p], [fE])
        jx = ca.Function("engine_block_jx", [xE, Tin, d, p], [ca.jacobian(fE, xE)])
        ja = ca.Function("engine_block_ja", [xE, Tin, d, p], [ca.jacobian(fE, p)[:, ia]])
        return cls(model, list(states), list(outputs), list(coefficients), f, jx, ja)

    def simulate(self, t, T_in, D, p, x0) -> tuple[np.ndarray, np.ndarray]:
        """Response and sensitivities over a log: ``(X (n, n_E), S (n, n_E, n_a + n_E))``.

        RK4 with sub-steps from the fastest eigenvalue over the log. ``S[:, :, k]`` for
        ``k < n_a`` is the response to coefficient ``k`` from rest, the last ``n_E`` columns the
        response to the initial state (the block is affine in both)."""
        n, nE, na = len(t), len(self.states), len(self.coefficients)
        dt = float(t[1] - t[0])
        X = np.empty((n, nE))
        S = np.zeros((n, nE, na + nE))
        x = np.asarray(x0, dtype=float).copy()
        s = np.zeros((nE, na + nE))
        s[:, na:] = np.eye(nE)
        lam = []
        for k in np.linspace(0, n - 1, min(n, 20)).astype(int):
            lam.append(np.linalg.eigvals(np.asarray(self.jac_x(x, T_in[k], D[k], p))))
        sub = choose_substeps(np.concatenate(lam), dt)
        run = self._runner(dt, sub, n)
        Tin = np.asarray(T_in, dtype=float)
        Tin_next = np.vstack([Tin[1:], Tin[-1:]])
        Z = np.asarray(run(np.r_[x, s.T.reshape(-1)], Tin.T, Tin_next.T, np.asarray(D, dtype=float).T, p))  # (n_z, n)
        X[1:] = Z[:nE, :-1].T
        S[1:] = Z[nE:, :-1].T.reshape(n - 1, na + nE, nE).transpose(0, 2, 1)
        X[0], S[0] = x, s
        return X, S


@dataclass
class HeatRejectionFit:
    """The identified coefficients with the estimator's record.

    Attributes
    ----------
    coefficients : list of str
    old, identified, std_error : ndarray, shape (n_a,)
    sensor_lag : float
        The thermocouple lag (s) the regression assumed, the one of least residual.
    lag_residuals : dict of float to float
        Residual RMS (K) of the batch fit per candidate lag.
    rls : RLSResult
    n_samples : int
        Regression samples used (per outlet).
    duration_s : float
    refined : dict of str to (float, float)
        Block parameters re-estimated on the logs: identified value, refined value.
    """

    coefficients: list[str]
    old: np.ndarray
    identified: np.ndarray
    std_error: np.ndarray
    sensor_lag: float
    lag_residuals: dict
    rls: RLSResult
    n_samples: int
    duration_s: float
    refined: dict = field(default_factory=dict)


def sensor_lagged(S: np.ndarray, tau: float, dt: float) -> np.ndarray:
    """A first-order lag along axis 0, from the first value, exact for a signal linear between
    samples (the block's responses are continuous; a hold-exact lag would add half a sample of
    delay, which the lag's choice then absorbs at the cost of the speed term)."""
    if tau <= 0:
        return S
    a = np.exp(-dt / tau)
    b1 = tau / dt * (1 - a) - a  # weight of the previous sample
    b0 = 1 - a - b1
    out = np.empty_like(S)
    out[0] = S[0]
    for k in range(1, len(S)):
        out[k] = a * out[k - 1] + b0 * S[k] + b1 * S[k - 1]
    return out


def identify_heat_rejection(block: EngineBlock, cases, speed_index: int, burn_in_s: float = 60.0,
                            settle_after_speed_s: float = 20.0, sensor_lags=(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0),
                            forgetting: float = 1.0, refine=()) -> HeatRejectionFit:
    """RLS (44)-(45) for ``block.coefficients`` from logged cases.

    * Each case's initial block temperatures (the block is never measured) are estimated with the
      coefficients, as nuisance parameters: the block is affine in them too.
    * The thermocouples lag the temperatures they log. The inlet's lag passes through the block
      with it; the responses to the heat (and to the initial state) are lagged here by the same
      first-order lag, whose time constant is the one of least batch residual (the candidates,
      then a bounded search between the best one's neighbours).
    * At a fixed speed the flows are fixed, the block is time-invariant and the lag commutes with
      it; across a speed change it does not, and the difference is a free response of block and
      lag from the change on: so each held speed is a segment with its own initial block state,
      and the samples less than ``settle_after_speed_s`` after a speed change (the lag's own
      mode) are left out, as are the first ``burn_in_s`` of each case.
    * ``refine``: block parameters (conductances, masses) the logs re-estimate before the RLS,
      where the identified block does not fit them (the grey box's campaign splits the coolant
      side's heat capacity between fluid and block poorly): the output error of the block is
      minimised over their logarithms (within a factor 20 of the identified values), the
      coefficients and initial states solved by least squares inside (variable projection).

    Parameters
    ----------
    cases : list of dict
        Per case ``t`` (n,), ``T_in`` (n, n_loops) measured inlet temperatures, ``T_out``
        (n, n_loops) measured outlet temperatures, ``d`` (n, n_d) the model's disturbances.
    speed_index : int
        Position of the engine speed among the disturbances.
    refine : sequence of str
        Parameter names of the block refined on the logs (none: the identified block as it is).
    """
    m = block.model
    pnames = [s.name for s in m.params]
    ia = [pnames.index(c) for c in block.coefficients]
    missing = [k for k in refine if k not in pnames or k in block.coefficients]
    if missing:
        raise ConfigError(f"recalibration.refine_block: {missing} are not parameters of model {m.name!r} (or are coefficients)")
    ir = [pnames.index(k) for k in refine]
    na, nE = len(ia), len(block.states)
    old = m.p[ia].copy()
    p_free = m.p.copy()
    p_free[ia] = 0.0
    iy = [block.states.index(o) for o in block.outputs]
    logs = []
    for case in cases:
        t, T_in, T_out, D = (np.asarray(case[k], dtype=float) for k in ("t", "T_in", "T_out", "d"))
        if len(t) < 3:
            raise DataError("recalibration: a case of fewer than 3 samples")
        N = D[:, speed_index]
        changes = np.flatnonzero(np.r_[False, np.diff(N) != 0])
        last = np.full(len(t), t[0] - 1e9)
        for k in changes:
            last[k:] = t[k]
        keep = (t - t[0] >= burn_in_s) & (t - last >= settle_after_speed_s)
        # one segment per held speed, each from its own initial block state
        for a, b in zip(np.r_[0, changes], np.r_[changes, len(t)]):
            if b - a >= 3 and keep[a:b].sum() > nE:
                logs.append((t[a:b], T_in[a:b], T_out[a:b], D[a:b], keep[a:b]))
    n_par = na + nE * len(logs)
    n_keep = sum(int(lg[4].sum()) for lg in logs)
    if n_keep * len(iy) < 2 * n_par:
        raise DataError(f"recalibration: only {n_keep} usable samples in {len(cases)} case(s) for {n_par} unknowns "
                        f"(burn-in {burn_in_s:g} s, {settle_after_speed_s:g} s after each speed change)")

    def simulate(p):
        return [(t, T_out, *block.simulate(t, T_in, D, p, np.zeros(nE)), keep) for t, T_in, T_out, D, keep in logs]

    def system(tau, sims):
        """The regression in time order (every outlet's sample k before sample k + 1), as the
        estimator meets the logs: its a-priori errors are then the recursive predictions."""
        rows_phi, rows_z = [], []
        for c, (t, T_out, X, S, keep) in enumerate(sims):
            dt = float(t[1] - t[0])
            phi = np.zeros((int(keep.sum()), len(iy), n_par))
            z = np.empty((int(keep.sum()), len(iy)))
            for j, i in enumerate(iy):
                Sl = sensor_lagged(S[:, i, :], tau, dt)
                phi[:, j, :na] = Sl[keep, :na]
                phi[:, j, na + nE * c : na + nE * (c + 1)] = Sl[keep, na:]
                z[:, j] = T_out[keep, j] - X[keep, i]
            rows_phi.append(phi.reshape(-1, n_par))
            rows_z.append(z.reshape(-1))
        return np.vstack(rows_phi), np.concatenate(rows_z)

    def batch_error(tau, sims):
        Phi, z = system(tau, sims)
        scale = _scale(Phi)
        theta, *_ = np.linalg.lstsq(Phi / scale, z, rcond=None)
        return z - (Phi / scale) @ theta

    def lags(sims):
        """The candidate lags' residuals, then the least residual between the best one's neighbours."""
        rms = lambda tau: float(np.sqrt(np.mean(batch_error(float(tau), sims) ** 2)))  # noqa: E731
        res = {float(tau): rms(tau) for tau in sensor_lags}
        grid = sorted(res)
        k = grid.index(min(res, key=res.get))
        lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
        if hi > lo:
            best = minimize_scalar(rms, bounds=(lo, hi), method="bounded", options={"xatol": 0.02})
            if best.fun < res[grid[k]]:
                res[float(best.x)] = float(best.fun)
        return min(res, key=res.get), res

    sims = simulate(p_free)
    tau, residuals = lags(sims)
    refined = {}
    if ir:
        start = np.log(np.maximum(m.p[ir], 1e-12))

        def with_refined(x):
            p = p_free.copy()
            p[ir] = np.exp(x)
            return p

        sol = least_squares(lambda x: batch_error(tau, simulate(with_refined(x))), start, diff_step=1e-3,
                            bounds=(start - np.log(20.0), start + np.log(20.0)), max_nfev=100)
        p_free = with_refined(sol.x)
        refined = {k: (float(m.p[i]), float(p_free[i])) for k, i in zip(refine, ir)}
        sims = simulate(p_free)
        tau, residuals = lags(sims)
    Phi, z = system(tau, sims)
    scale = _scale(Phi)
    x_starts = np.concatenate([np.full(nE, float(np.mean(s[1][0]))) for s in sims])
    est = RecursiveLeastSquares(n_par, forgetting=forgetting, p0=1e4, theta0=np.r_[old, x_starts] * scale)
    res = est.run(Phi / scale, z)
    theta, se = res.theta / scale, res.std_error / scale
    dur = float(sum(c["t"][-1] - c["t"][0] for c in cases))
    return HeatRejectionFit(list(block.coefficients), old, theta[:na], se[:na], tau, residuals, res, len(z) // len(iy), dur,
                            refined)


def _scale(Phi):
    s = np.sqrt(np.mean(Phi**2, axis=0))
    return np.where(s > 0, s, 1.0)
