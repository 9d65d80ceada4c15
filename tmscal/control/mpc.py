"""``mpc``: the seed's Δu-MPC (seed 000, S2.2) as a generic controller over any protocol model.

The model is linearised at an operating point (:mod:`tmscal.models.linearise`) and sampled with
the loop's step (:mod:`tmscal.models.discretise`: exact zero-order hold, or forward Euler as the
seed does), in deviations from the point::

    ξ_{i+1} = A ξ_i + B υ_i + B_d δ_i + c,      y_i = ȳ + C ξ_i + D υ_{i−1} + D_d δ_i

(``ξ = x − x̄``, ``υ = u − ū``, ``δ = d − d̄``, ``c`` the affine term when the point is not an
equilibrium). Each actuator integrates its own increment, ``u_{k+j} = u_{k−1} + Σ_{l≤j} Δu_{k+l}``
(the seed's (S33)-(S34) add the pump increments to ``u_fan(k−1)``: a typo), with the moves zero
from the control horizon ``N_c`` on, and the outputs over the prediction horizon ``N_p`` are

    Y = M_x ξ_0 + M_u (1 ⊗ υ_{−1} + T ΔU) + M_d Δ + M_c                (:class:`Prediction`)

so ``Y = Y_free + G ΔU`` with ``G = M_u T``: the condensed prediction, derived from the model,
with the disturbance (``M_d Δ``, the previewed disturbances) and affine (``M_c``) terms that the
seed's (S31) leaves out. The cost, over inputs normalised to [0, 1] by their physical ranges
(``ΔŨ = ΔU / span``)::

    J = Σ_i Σ_e w_e (g_e (E_e y_i − r_{e,i}))² + Σ_i h Σ_j p_j y_{j,i} + Σ_l ‖ΔŨ_l‖²_R + ρ₂ ε² + ρ₁ ε

with **errors** ``e`` that are any linear maps of the outputs and the normalised inputs with a gain and a
reference (the seed's weighted errors (S24)-(S27) are such maps: ``K_1·(T_high,target − T_high,out)``,
``K_3·((T_out − T_in) − ΔT_target)``; an input term weighs the input's level, as the seed's ``Q`` over
its augmented states ``[ΔT…, u(k−1)]`` (S21)-(S23) does; the simple case tracks one output), per-error weights
(an error may count only while an output is above, or at or below, a value: ``active``, a switched weight),
prices ``p_j`` on power outputs (linearised), and one slack ``ε ≥ 0`` softening every output
limit ``lo − ε·s ≤ y_i ≤ hi + ε·s`` (``s`` the limit's scale). Subject to the input box and the
rate bounds ``|Δu| ≤ Δu_max``. It is a dense QP in ``N_c·n_u + 1`` unknowns, solved by
DAQP (dual active set, warm-started from the last active set), OSQP or qpOASES (through CasADi):
see :data:`QP_SOLVERS` and ``benchmarks/bench_mpc.py`` for the measured choice. A model of
several subsystems (e.g. three cooling circuits) is one model with all their states: the QP is
then one stacked problem, separable where the subsystems do not interact. ``subsystems`` makes
them not interact in the tracking cost, as the seed's three augmented systems (S21)-(S23) do
(each driven by its own actuator's increment only): an error of a subsystem is predicted to
move with that subsystem's inputs only (the other inputs' moves are left out of its rows of
``G``; the free response and the output limits keep the whole model).

The linearisation is held (``relinearise_s = 0``) or renewed every ``relinearise_s`` seconds at the
current estimate, input and disturbance. A failed QP lets the previous plan, shifted, act (counted).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm

from tmscal.control.objective import Objective
from tmscal.control.predictive import Mode, PredictiveController
from tmscal.errors import ConfigError
from tmscal.models.discretise import DiscreteLinearModel, discretise
from tmscal.models.linearise import linearise
from tmscal.results import SolveResult

BIG = 1e20
"""Stands for an infinite bound in the QP data."""
NO_BOUND = 1e9
"""An output limit at or beyond ``±NO_BOUND`` is no bound (TOML has no null: ``[-1e9, 120.0]`` is "at most 120")."""
QP_SOLVERS = ("daqp", "osqp", "qpoases")
"""The QP solvers the MPC can use. DAQP is the default: on this problem (dense, tens of unknowns,
hundreds of inequalities, warm-started from the previous active set) it was the fastest of the
three with the same solutions (benchmarks/bench_mpc.py prints the comparison)."""


@dataclass(frozen=True)
class LinearError:
    """A tracked error: ``z = gain · (Σ_j coefficients[j]·y_j − reference)``, weighted ``weight·z²``.

    ``reference`` is a number, or the name of a cycle reference (``ref``); ``coefficients`` map
    output names, or input names, to numbers. An input enters normalised to [0, 1] over its
    range, at the step's input (``u_{i−1}`` beside ``y_i``, the seed's ``u(k−1)`` in ``ξ(k)``).
    ``active`` (optional), ``{"output": name, "above": x}`` or ``{"output": name, "below": x}``: the
    error is weighed only while the model's output at the current state is above ``x`` (or at or
    below it), a switched weight; ``None``: always (the default).
    """

    name: str
    coefficients: dict
    reference: float | str = 0.0
    gain: float = 1.0
    weight: float = 1.0
    active: dict | None = None


@dataclass
class Prediction:
    """The condensed prediction of the selected outputs over ``N_p`` steps (see the module docstring).

    Attributes
    ----------
    Mx : ndarray, shape (N_p·n_s, n_x)
    Mu : ndarray, shape (N_p·n_s, N_p·n_u)
        Effect of the inputs ``υ_0 … υ_{N_p−1}`` (deviations).
    Md : ndarray, shape (N_p·n_s, (N_p+1)·n_d)
        Effect of the disturbances ``δ_0 … δ_{N_p}``.
    Mc : ndarray, shape (N_p·n_s,)
        ``ȳ`` plus the accumulated affine term.
    T : ndarray, shape (N_p·n_u, N_c·n_u)
        Moves to inputs: ``υ = 1 ⊗ υ_{−1} + T ΔU``.
    G : ndarray, shape (N_p·n_s, N_c·n_u)
        ``M_u T``.
    rows : ndarray of int, shape (n_s,)
        The model outputs selected (row ``i·n_s + s`` is output ``rows[s]`` at step ``i+1``).
    lin : DiscreteLinearModel
    Mb : ndarray, shape (N_p·n_s, n_x)
        Effect of a constant per-sample state disturbance ``b`` (``x_{i+1} = … + b``).
    n_tail : int
        1 when a last row block (``n_s`` more rows in every matrix but ``T``) holds the tail's
        midpoint (see :func:`condensed`), else 0.
    """

    Mx: np.ndarray
    Mu: np.ndarray
    Md: np.ndarray
    Mc: np.ndarray
    T: np.ndarray
    G: np.ndarray
    rows: np.ndarray
    lin: DiscreteLinearModel
    Mb: np.ndarray | None = None
    n_tail: int = 0

    def free(self, x0, u_prev, d) -> np.ndarray:
        """``Y_free`` (N_p·n_s,) for the state ``x0``, previous input and disturbances ``d`` (N_p+1, n_d)."""
        lin = self.lin
        n_u = lin.B.shape[1]
        Np = self.T.shape[0] // max(n_u, 1) if n_u else 0
        ups = np.tile(np.asarray(u_prev, float) - lin.u0, Np)
        dd = (np.asarray(d, float) - lin.d0).ravel()
        return self.Mx @ (np.asarray(x0, float) - lin.x0) + self.Mu @ ups + self.Md @ dd + self.Mc


def condensed(lin: DiscreteLinearModel, Np: int, Nc: int, rows, tail=None) -> Prediction:
    """The condensed prediction matrices of the outputs ``rows`` of ``lin`` (see :class:`Prediction`).

    With ``tail = (lin_c, tau)`` (the continuous linearisation and a tail length, s) one more row
    block follows the ``N_p`` steps: the outputs at the midpoint of a tail of ``tau`` seconds after
    the horizon with the last input held, ``x_mid = x_N + Φ·f(x_N, u_{N_p−1}, d_{N_p})``,
    ``Φ = ∫_0^{τ/2} e^{A_c s} ds`` (exact for the linear model), as the NMPC's terminal tail.
    """
    if not (1 <= Nc <= Np):
        raise ConfigError(f"MPC horizons need 1 <= N_c <= N_p, got N_c = {Nc}, N_p = {Np}")
    rows = np.asarray(rows, dtype=int)
    A, B, Bd, c = lin.A, lin.B, lin.Bd, lin.offset
    C, D, Dd = lin.C[rows], lin.D[rows], lin.Dd[rows]
    nx, nu, nd, ns = A.shape[0], B.shape[1], Bd.shape[1], len(rows)
    # powers A^i, i = 0..Np, and the Markov blocks C A^i B, C A^i B_d
    P = np.empty((Np + 1, nx, nx))
    P[0] = np.eye(nx)
    for i in range(Np):
        P[i + 1] = A @ P[i]
    CP = np.einsum("sx,ixy->isy", C, P)  # (Np+1, ns, nx)
    CB, CBd = CP[:Np] @ B, CP[:Np] @ Bd  # (Np, ns, nu), (Np, ns, nd)
    Mx = CP[1:].reshape(Np * ns, nx)
    # row block i (x_i, i = 1..Np) gets A^{i-1-j} (B u_j + Bd d_j) for j < i: a block-Toeplitz lower triangle
    i, j = np.meshgrid(np.arange(1, Np + 1), np.arange(Np + 1), indexing="ij")
    lag = np.clip(i - 1 - j, 0, Np - 1)
    below = (j < i)[..., None, None]
    Mu4 = np.where(below[:, :Np], CB[lag[:, :Np]], 0.0)  # (Np, Np, ns, nu)
    Mu4[np.arange(Np), np.arange(Np)] += D
    Md4 = np.where(below, CBd[lag], 0.0)  # (Np, Np+1, ns, nd)
    Md4[np.arange(Np), np.arange(1, Np + 1)] += Dd
    Mu = Mu4.transpose(0, 2, 1, 3).reshape(Np * ns, Np * nu)
    Md = Md4.transpose(0, 2, 1, 3).reshape(Np * ns, (Np + 1) * nd)
    # the affine term: x_i gets Σ_{j<i} A^j c
    acc = np.cumsum(P[:Np] @ c, axis=0)  # (Np, nx): Σ_{j<=i-1} A^j c for i = 1..Np
    Mc = (lin.y0[rows][None, :] + acc @ C.T).reshape(-1)
    if tail is not None:
        lin_c, tau = tail
        Ac, Bc, Bdc, f0 = lin_c.A, lin_c.B, lin_c.Bd, lin_c.f0
        phi = expm(np.block([[Ac, np.eye(nx)], [np.zeros((nx, 2 * nx))]]) * (0.5 * tau))[:nx, nx:]
        K = C @ (np.eye(nx) + phi @ Ac)
        KB = np.array([K @ P[Np - 1 - j] @ B for j in range(Np)])  # (Np, ns, nu)
        KBd = np.array([K @ P[Np - 1 - j] @ Bd for j in range(Np)])
        tu = np.zeros((ns, Np * nu))
        td = np.zeros((ns, (Np + 1) * nd))
        tu[:, :] = KB.transpose(1, 0, 2).reshape(ns, Np * nu)
        tu[:, (Np - 1) * nu:] += C @ phi @ Bc + D
        td[:, : Np * nd] = KBd.transpose(1, 0, 2).reshape(ns, Np * nd)
        td[:, Np * nd:] += C @ phi @ Bdc + Dd
        tc = lin.y0[rows] + K @ acc[-1] + C @ phi @ f0
        Mx = np.vstack([Mx, K @ P[Np]])
        Mu, Md, Mc = np.vstack([Mu, tu]), np.vstack([Md, td]), np.r_[Mc, tc]
        # the per-sample state disturbance b goes on over the tail as the rate b/Δt
        Mb_tail = K @ np.sum(P[:Np], axis=0) + C @ phi / lin.dt
    T = np.zeros((Np * nu, Nc * nu))
    for j in range(Np):
        for l in range(min(j, Nc - 1) + 1):
            T[j * nu:(j + 1) * nu, l * nu:(l + 1) * nu] = np.eye(nu)
    Mb = np.einsum("sx,ixy->isy", C, np.cumsum(P[:Np], axis=0)).reshape(Np * ns, nx)  # Σ_{j<i} C A^j
    if tail is not None:
        Mb = np.vstack([Mb, Mb_tail])
    return Prediction(Mx, Mu, Md, Mc, T, Mu @ T, rows, lin, Mb, int(tail is not None))


# --- QP solvers --------------------------------------------------------------------------------
class _QP:
    """``min ½ vᵀHv + fᵀv  s.t.  lb ≤ v ≤ ub,  lbA ≤ A v ≤ ubA``, re-solved with new data, warm-started."""

    name = ""

    def solve(self, H, f, lb, ub, A, lbA, ubA, new_matrices: bool) -> tuple[np.ndarray, str, bool, int]:
        raise NotImplementedError


class _DAQP(_QP):
    name = "daqp"
    STATUS = {1: "solved", 2: "solved_soft", -1: "infeasible", -2: "cycling", -3: "unbounded",
              -4: "iteration_limit", -5: "nonconvex", -6: "overdetermined_initial_active_set"}

    def __init__(self, **settings):
        import daqp

        self.model, self.settings, self.ready = daqp.Model(), settings, False

    def solve(self, H, f, lb, ub, A, lbA, ubA, new_matrices):
        Afull = np.ascontiguousarray(A, dtype=float)
        bu = np.ascontiguousarray(np.r_[ub, ubA], dtype=float)
        bl = np.ascontiguousarray(np.r_[lb, lbA], dtype=float)
        if not self.ready:
            self.model.setup(np.ascontiguousarray(H), np.ascontiguousarray(f), Afull, bu, bl)
            if self.settings:
                self.model.settings = self.settings
            self.ready = True
        elif new_matrices:
            self.model.update(H=np.ascontiguousarray(H), f=np.ascontiguousarray(f), A=Afull, bupper=bu, blower=bl)
        else:
            self.model.update(f=np.ascontiguousarray(f), bupper=bu, blower=bl)
        x, _, flag, info = self.model.solve()
        return np.asarray(x, float), self.STATUS.get(int(flag), f"exitflag_{int(flag)}"), int(flag) in (1, 2), int(info.get("iterations", 0))


class _OSQP(_QP):
    name = "osqp"

    def __init__(self, **settings):
        self.settings = {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": True, "max_iter": 20000, **settings}
        self.solver = None

    def solve(self, H, f, lb, ub, A, lbA, ubA, new_matrices):
        import osqp
        import scipy.sparse as sps

        n = len(f)
        Af = sps.csc_matrix(np.vstack([np.eye(n), A]))
        l, u = np.r_[lb, lbA], np.r_[ub, ubA]
        if self.solver is None or new_matrices:
            warm = None if self.solver is None else (self.x, self.y)
            self.solver = osqp.OSQP()
            self.solver.setup(sps.triu(sps.csc_matrix(H), format="csc"), f, Af, l, u, **self.settings)
            if warm is not None:
                self.solver.warm_start(x=warm[0], y=warm[1])
        else:
            self.solver.update(q=f, l=l, u=u)
        res = self.solver.solve()
        status = str(res.info.status)
        self.x, self.y = res.x, res.y
        return np.asarray(res.x, float), status, status == "solved", int(res.info.iter)


class _QPOASES(_QP):
    name = "qpoases"

    def __init__(self, **settings):
        self.settings = {"printLevel": "none", "sparse": False, **settings}
        self.solver, self.warm = None, None

    def solve(self, H, f, lb, ub, A, lbA, ubA, new_matrices):
        import casadi as ca

        if self.solver is None:
            self.solver = ca.conic("mpc_qp", "qpoases", {"h": ca.Sparsity.dense(*H.shape), "a": ca.Sparsity.dense(*A.shape)},
                                   {**self.settings, "error_on_fail": False})
        args = dict(h=H, g=f, a=A, lbx=lb, ubx=ub, lba=lbA, uba=ubA)
        if self.warm is not None:
            args.update(x0=self.warm[0], lam_x0=self.warm[1], lam_a0=self.warm[2])
        sol = self.solver(**args)
        st = self.solver.stats()
        ok = bool(st.get("success", False))
        self.warm = (sol["x"], sol["lam_x"], sol["lam_a"]) if ok else None
        return np.asarray(sol["x"], float).ravel(), str(st.get("return_status", "unknown")), ok, int(st.get("iter_count", 0) or 0)


def qp_solver(name: str, settings: dict | None = None) -> _QP:
    classes = {"daqp": _DAQP, "osqp": _OSQP, "qpoases": _QPOASES}
    if name not in classes:
        raise ConfigError(f"MPC qp_solver {name!r} is not one of {', '.join(QP_SOLVERS)}")
    return classes[name](**(settings or {}))


# --- the controller ------------------------------------------------------------------------------
@dataclass
class _ModeQP:
    """One mode's linearisation, prediction and QP data."""

    pred: Prediction | None = None
    k_lin: int = -10**9
    H: np.ndarray | None = None
    A: np.ndarray | None = None
    qp: _QP | None = None
    new_matrices: bool = True
    plan_moves: np.ndarray | None = None
    info: dict = field(default_factory=dict)


class MPC(PredictiveController):
    """The Δu-MPC (see the module docstring).

    Parameters
    ----------
    objective : Objective
        ``track`` (each an error ``y − r`` of weight ``w``) and ``energy`` (prices on power outputs).
    prediction_steps : int
        ``N_p``.
    control_steps : int
        ``N_c`` (≤ ``N_p``); the moves are zero from ``N_c`` on.
    modes : list of Mode, optional
    errors : list of LinearError, optional
        Further tracked errors (linear maps of outputs and inputs, gains, references), e.g. the seed's.
    subsystems : list of (list of str, list of str), optional
        ``(errors, inputs)`` per subsystem: those errors are predicted to move with those inputs'
        increments only (the seed's three augmented systems); errors in no subsystem see every input.
    move_weight : float or dict
        ``R`` per normalised input (one number, or per input name).
    rate_limits : dict, optional
        ``{input: max |Δu| per sample}`` in the input's unit.
    limits : dict, optional
        ``{output: (lo, hi)}`` softened by the slack (``None``, or beyond ``±NO_BOUND`` as a TOML
        recipe must write it, on a side: no bound; a one-sided limit's slack is in the output's unit,
        a two-sided one's in its half-width).
    slack_weight : tuple of float
        ``(ρ₁, ρ₂)`` per unit of normalised violation.
    discretisation : {"zoh", "euler"}
    relinearise_s : float
        Renew the linearisation every this many seconds (0: hold the first).
    qp_solver : {"daqp", "osqp", "qpoases"}
    qp_settings : dict, optional
    input_scale : dict, optional
        ``{input: (lo, hi)}`` the normalisation to [0, 1] uses; default the loop's (the plant's) input bounds.
    terminal_s : float
        A tail of ``terminal_s`` seconds after the horizon with the last input held, priced at its
        midpoint (errors and energy), as the NMPC's (:func:`condensed`); 0: the seed's cost.
    offset_free_s : float
        Offset-free tracking: the model's one-step error on the measured states, low-pass filtered
        over ``offset_free_s`` seconds, is predicted to persist as a constant state disturbance over
        the horizon (the usual disturbance model of offset-free MPC); 0: off (the seed's MPC).
    """

    name = "mpc"

    def __init__(self, objective: Objective, prediction_steps: int, control_steps: int, modes: list[Mode] | None = None, *,
                 errors: list[LinearError] | None = None, subsystems: list | None = None, offset_free_s: float = 0.0,
                 move_weight=1.0, rate_limits: dict | None = None,
                 limits: dict | None = None, slack_weight=(100.0, 1000.0), discretisation: str = "zoh",
                 relinearise_s: float = 0.0, qp_solver: str = "daqp", qp_settings: dict | None = None,
                 input_scale: dict | None = None, terminal_s: float = 0.0, preview: bool = True, estimator: str = "measured",
                 estimator_options: dict | None = None, switch_margin: float = 0.01, mode_check_s: float = 0.0,
                 name: str | None = None):
        super().__init__(objective, int(prediction_steps), modes, preview=preview, estimator=estimator,
                         estimator_options=estimator_options, switch_margin=switch_margin,
                         mode_check_s=mode_check_s)
        self.prediction_steps = int(prediction_steps)
        self.control_steps = int(control_steps)
        self.errors = list(errors or [])
        self.subsystems = [(list(e), list(u)) for e, u in (subsystems or [])]
        self.offset_free_s = float(offset_free_s)
        self.move_weight = move_weight
        self.rate_limits = dict(rate_limits or {})
        self.limits = dict(limits or {})
        self.slack_weight = tuple(float(v) for v in slack_weight)
        self.discretisation = discretisation
        self.relinearise_s = float(relinearise_s)
        self.qp_solver = qp_solver
        self.qp_settings = dict(qp_settings or {})
        self.input_scale = dict(input_scale or {})
        self.terminal_s = float(terminal_s)
        if name:
            self.name = name

    # -- setup --------------------------------------------------------------------------------------
    def reset(self, model, dt, u0, signals):
        if self.discretisation not in ("zoh", "euler"):
            raise ConfigError(f"{self.name}: discretisation must be 'zoh' or 'euler', got {self.discretisation!r}")
        if not (1 <= self.control_steps <= self.prediction_steps):
            raise ConfigError(f"{self.name}: need 1 <= control_steps <= prediction_steps, got {self.control_steps}, "
                              f"{self.prediction_steps}")
        qp_solver(self.qp_solver)  # validates the name before anything is built
        self.horizon_steps = self.prediction_steps
        self.qp_s_: list[float] = []
        super().reset(model, dt, u0, signals)

    def prepare(self, index, mode):
        m, sig = mode.model, self.signals_
        where = f"{self.name} (model {m.name!r})"
        errors = [LinearError(n, {n: 1.0}, n, 1.0, w) for n, w in self.objective.track.items()] + self.errors
        names = m.output_names
        for e in errors:
            bad = [n for n in e.coefficients if n not in names and n not in m.input_names]
            if bad:
                raise ConfigError(f"{where}: error {e.name!r} names {bad}, neither outputs ({names}) nor inputs "
                                  f"({m.input_names}) of the model")
            if isinstance(e.reference, str) and e.reference not in sig.references:
                raise ConfigError(f"{where}: error {e.name!r} follows reference {e.reference!r}; the cycle has {sig.references}")
        switches = []
        for i, e in enumerate(errors):
            if e.active is None:
                continue
            side = [k for k in ("above", "below") if k in e.active]
            if e.active.get("output") not in names or len(side) != 1 or len(e.active) != 2:
                raise ConfigError(f"{where}: error {e.name!r}: active must be {{output = <one of {names}>, above = x}} "
                                  f"or {{output = ..., below = x}}, got {e.active}")
            switches.append((i, names.index(e.active["output"]), side[0] == "above", float(e.active[side[0]])))
        bad = [n for n in self.limits if n not in names]
        if bad:
            raise ConfigError(f"{where}: limits name outputs {bad} the model does not have ({names})")
        bad = [n for n in [*self.rate_limits, *(self.move_weight if isinstance(self.move_weight, dict) else {})]
               if n not in m.input_names]
        if bad:
            raise ConfigError(f"{where}: rate_limits / move_weight name {bad}, not inputs of the model ({m.input_names})")
        used = list(dict.fromkeys([n for e in errors for n in e.coefficients if n in names] + list(self.objective.energy)
                                  + list(self.limits)))
        rows = np.array([names.index(n) for n in used], dtype=int)
        # error maps over the selected outputs and over the normalised inputs
        E = np.array([[e.coefficients.get(n, 0.0) for n in used] for e in errors], dtype=float).reshape(len(errors), len(used))
        Eu = np.array([[e.coefficients.get(n, 0.0) if n not in names else 0.0 for n in m.input_names] for e in errors],
                      dtype=float).reshape(len(errors), m.nu)
        mask = self._subsystem_mask([e.name for e in errors], m.input_names, where)
        gains = np.array([e.gain for e in errors], dtype=float)
        weights = np.array([e.weight for e in errors], dtype=float)
        ref_kind = [("ref", sig.references.index(e.reference)) if isinstance(e.reference, str) else ("const", float(e.reference))
                    for e in errors]
        price = np.array([self.objective.energy.get(n, 0.0) for n in used])
        lims = [(used.index(n), -np.inf if a is None or a <= -NO_BOUND else float(a), np.inf if b is None or b >= NO_BOUND else float(b))
                for n, (a, b) in self.limits.items()]
        # normalisation of inputs
        lo, hi = [], []
        for i, n in enumerate(m.input_names):
            j = sig.inputs.index(n)
            a, b = self.input_scale.get(n, (sig.u_lower[j], sig.u_upper[j]))
            if not (np.isfinite(a) and np.isfinite(b) and b > a):
                raise ConfigError(f"{where}: input {n!r} needs a finite range to be normalised; give input_scale")
            lo.append(a)
            hi.append(b)
        span, base = np.array(hi) - np.array(lo), np.array(lo)
        mw = self.move_weight
        R = np.array([mw.get(n, 0.0) for n in m.input_names]) if isinstance(mw, dict) else np.full(m.nu, float(mw))
        rate = np.array([self.rate_limits.get(n, np.inf) for n in m.input_names]) / span
        mqp = _ModeQP(qp=qp_solver(self.qp_solver, self.qp_settings))
        mqp.info = dict(rows=rows, used=used, E=E, Eu=Eu, mask=mask, gains=gains, weights=weights, ref_kind=ref_kind,
                        price=price, lims=lims, span=span, u_base=base, R=R, rate=rate, switches=switches)
        if not hasattr(self, "mqp_"):
            self.mqp_ = {}
        self.mqp_[index] = mqp

    def _subsystem_mask(self, errors: list, inputs: list, where: str) -> np.ndarray:
        """``(n_e, n_u)``: 1 where error ``e``'s prediction moves with input ``j``'s increments."""
        mask = np.ones((len(errors), len(inputs)))
        seen = set()
        for k, (errs, ins) in enumerate(self.subsystems):
            bad = [e for e in errs if e not in errors] + [u for u in ins if u not in inputs]
            if bad:
                raise ConfigError(f"{where}: subsystem {k} names {bad}, not among the errors {errors} or inputs {inputs}")
            twice = seen & set(errs)
            if twice:
                raise ConfigError(f"{where}: errors {sorted(twice)} are in more than one subsystem")
            seen |= set(errs)
            for e in errs:
                mask[errors.index(e)] = [1.0 if u in ins else 0.0 for u in inputs]
        return mask

    # -- the solve ------------------------------------------------------------------------------------
    def _linearise(self, index, x0, u_prev, d0, k):
        mode, mqp = self.modes_[index], self.mqp_[index]
        # at the point projected into the mode's box: a mode just entered still has the other
        # mode's actuator positions, where its model was never fitted
        xp = np.clip(x0, mode.x_lower, mode.x_upper)
        up = np.clip(u_prev, mode.u_lower, mode.u_upper)
        lin_c = linearise(mode.model, xp, up, d0)
        lin = discretise(lin_c, self.dt_, self.discretisation)
        tail = (lin_c, self.terminal_s) if self.terminal_s > 0 else None
        mqp.pred = condensed(lin, self.prediction_steps, self.control_steps, mqp.info["rows"], tail)
        mqp.k_lin, mqp.new_matrices = k, True
        info, Np, Nc, nu = mqp.info, self.prediction_steps, self.control_steps, mode.model.nu
        ns = len(info["used"])
        Gs = mqp.pred.G * np.tile(info["span"], Nc)[None, :]  # per normalised move
        # tracking: rows of errors over the horizon (and the tail's midpoint, weighted by its length,
        # its input the last one held)
        nb = Np + mqp.pred.n_tail
        Ebig = np.kron(np.eye(nb), info["E"] * info["gains"][:, None])  # (nb·n_e, nb·n_s)
        W = np.tile(info["weights"], nb) * self.dt_
        price = np.tile(info["price"], nb) * self.dt_
        if mqp.pred.n_tail:
            W[Np * len(info["weights"]):] = info["weights"] * self.terminal_s
            price[Np * ns:] = info["price"] * self.terminal_s
        T = mqp.pred.T
        Tt = np.vstack([T, T[-nu:]]) if mqp.pred.n_tail else T
        Eubig = np.kron(np.eye(nb), info["Eu"] * info["gains"][:, None])  # (nb·n_e, nb·n_u), normalised inputs
        GE = (Ebig @ Gs + Eubig @ Tt) * np.tile(info["mask"], (nb, Nc))
        info.update(Ebig=Ebig, Eubig=Eubig, W_all=W, GE=GE, Gs=Gs, price_big=price, H_by={})
        # constraints: input box over the control horizon, soft output limits over the prediction horizon
        Tc = np.kron(np.tril(np.ones((Nc, Nc))), np.eye(nu))
        rows_A = [np.hstack([Tc, np.zeros((Nc * nu, 1))])]
        for s, a, b in info["lims"]:
            scale = (b - a) / 2 if np.isfinite(b - a) and b > a else 1.0
            sel = np.arange(Np) * ns + s
            if np.isfinite(b):
                rows_A.append(np.hstack([Gs[sel] / scale, -np.ones((Np, 1))]))
            if np.isfinite(a):
                rows_A.append(np.hstack([-Gs[sel] / scale, -np.ones((Np, 1))]))
        mqp.A = np.vstack(rows_A)
        mqp.H, mqp.info["on"] = None, None

    def _switch(self, mqp, x0, u_prev, d0):
        """Set ``W`` and ``H`` for the errors weighed now (``active``); a new pattern renews the QP's matrices."""
        info, lin = mqp.info, mqp.pred.lin
        on = np.ones(len(info["weights"]), dtype=bool)
        if info["switches"]:
            y = lin.y0 + lin.C @ (np.asarray(x0, float) - lin.x0) + lin.D @ (np.asarray(u_prev, float) - lin.u0) \
                + lin.Dd @ (np.asarray(d0, float) - lin.d0)
            for i, j, above, x in info["switches"]:
                on[i] = (y[j] > x) == above
        key = on.tobytes()
        if mqp.H is not None and info["on"] == key:
            return
        nb = len(info["W_all"]) // len(on)
        info["W"] = info["W_all"] * np.tile(on, nb)
        if key not in info["H_by"]:
            GE, W, n_v = info["GE"], info["W"], info["GE"].shape[1] + 1
            H = np.zeros((n_v, n_v))
            H[:-1, :-1] = 2 * (GE.T @ (W[:, None] * GE) + np.diag(np.tile(info["R"], self.control_steps)))
            H[-1, -1] = 2 * self.slack_weight[1]
            H[:-1, :-1] += 1e-9 * np.eye(n_v - 1)
            info["H_by"][key] = H
        mqp.H, info["on"], mqp.new_matrices = info["H_by"][key], key, True

    def _bias(self, index, x0, u_prev, d0, k) -> np.ndarray:
        """The filtered one-step model error on the measured states (``offset_free_s``), shape (n_x,);
        updated only from a solve at the sample before (a mode not solved every sample keeps its bias)."""
        mqp, lin = self.mqp_[index], self.mqp_[index].pred.lin
        measured = self.estimators_[index].measured
        b = mqp.info.setdefault("bias", np.zeros(lin.A.shape[0]))
        prev = mqp.info.get("previous")
        if prev is not None and prev[2] == k - 1:
            err = np.asarray(x0, float) - lin.step(prev[0], u_prev, prev[1]) - b
            a = min(1.0, self.dt_ / self.offset_free_s)
            b[measured] += a * err[measured]
        mqp.info["previous"] = (np.asarray(x0, float).copy(), np.asarray(d0, float).copy(), k)
        return b

    def solve(self, index, x0, d, r, u_prev, k):
        mode, mqp = self.modes_[index], self.mqp_[index]
        info, Np, Nc, nu = mqp.info, self.prediction_steps, self.control_steps, mode.model.nu
        every = max(1, int(round(self.relinearise_s / self.dt_))) if self.relinearise_s > 0 else None
        if mqp.pred is None or (every is not None and k - mqp.k_lin >= every):
            self._linearise(index, x0, u_prev, d[0], k)
        self._switch(mqp, x0, u_prev, d[0])
        pred = mqp.pred
        ns = len(info["used"])
        Yf = pred.free(x0, u_prev, d[np.minimum(np.arange(Np + 1), len(d) - 1)])
        if self.offset_free_s > 0:
            Yf = Yf + pred.Mb @ self._bias(index, x0, u_prev, d[0], k)
        if not (np.all(np.isfinite(Yf)) and np.all(np.isfinite(mqp.H))) or np.max(np.abs(Yf), initial=0.0) > 1e9:
            return np.zeros((0, nu)), math.inf, SolveResult(False, "prediction_diverges", 0, 0.0,
                                                             "the linearised model's prediction over the horizon blows up")
        nb = Np + pred.n_tail
        steps = np.minimum(np.minimum(np.arange(1, nb + 1), Np), len(r) - 1)  # the tail follows the last reference
        rr = np.column_stack([np.full(nb, val) if kind == "const" else r[steps, val] for kind, val in info["ref_kind"]])
        up_n = (u_prev - info["u_base"]) / info["span"]
        Ef = info["Ebig"] @ Yf + info["Eubig"] @ np.tile(up_n, nb) - (rr * info["gains"][None, :]).ravel()
        f = np.zeros(Nc * nu + 1)
        f[:-1] = 2 * info["GE"].T @ (info["W"] * Ef) + info["Gs"].T @ info["price_big"]
        f[-1] = self.slack_weight[0]
        const = float(Ef @ (info["W"] * Ef) + info["price_big"] @ Yf)
        span, base = info["span"], info["u_base"]
        lo_n, hi_n = (mode.u_lower - base) / span, (mode.u_upper - base) / span
        rate = info["rate"]
        lb, ub = np.r_[np.tile(-rate, Nc), 0.0], np.r_[np.tile(rate, Nc), BIG]
        # the input box over the control horizon, in moves from the previous input; a previous input
        # outside the box (a mode just entered) only has to get there as fast as the rate allows
        reach = np.arange(1, Nc + 1)[:, None] * rate[None, :]
        lbA = [np.minimum(lo_n - up_n, reach).ravel()]
        ubA = [np.maximum(hi_n - up_n, -reach).ravel()]
        for s, a, b in info["lims"]:
            scale = (b - a) / 2 if np.isfinite(b - a) and b > a else 1.0
            sel = np.arange(Np) * ns + s
            if np.isfinite(b):
                lbA.append(np.full(Np, -BIG))
                ubA.append((b - Yf[sel]) / scale)
            if np.isfinite(a):
                lbA.append(np.full(Np, -BIG))
                ubA.append((Yf[sel] - a) / scale)
        lbA, ubA = np.minimum(np.concatenate(lbA), BIG), np.minimum(np.concatenate(ubA), BIG)
        lb, ub = np.maximum(lb, -BIG), np.minimum(ub, BIG)
        t0 = time.perf_counter()
        v, status, ok, iters = mqp.qp.solve(mqp.H, f, lb, ub, mqp.A, lbA, ubA, mqp.new_matrices)
        wall = time.perf_counter() - t0
        self.qp_s_.append(wall)
        mqp.new_matrices = False
        if not ok or not np.all(np.isfinite(v)):
            return np.zeros((0, nu)), math.inf, SolveResult(False, status, iters, wall)
        dU = v[:-1].reshape(Nc, nu) * span
        u_plan = u_prev + np.cumsum(dU, axis=0)
        u_plan = np.vstack([u_plan, np.repeat(u_plan[-1:], Np - Nc, axis=0)])
        value = float(0.5 * v @ mqp.H @ v + f @ v + const)
        return u_plan, value, SolveResult(True, status, iters, wall)

    def info(self) -> dict:
        qp = np.array(getattr(self, "qp_s_", [])) * 1e3
        return {
            **super().info(),
            "type": "mpc",
            "prediction_steps": self.prediction_steps,
            "control_steps": self.control_steps,
            "discretisation": self.discretisation,
            "relinearise_s": self.relinearise_s,
            "qp_solver": self.qp_solver,
            "move_weight": self.move_weight,
            "rate_limits": dict(self.rate_limits),
            "limits": {k: list(v) for k, v in self.limits.items()},
            "slack_weight": list(self.slack_weight),
            "terminal_s": self.terminal_s,
            "errors": [vars(e) for e in self.errors],
            "subsystems": [{"errors": e, "inputs": u} for e, u in self.subsystems],
            "offset_free_s": self.offset_free_s,
            "qp_ms_median": float(np.median(qp)) if qp.size else None,
            "qp_ms_p99": float(np.percentile(qp, 99)) if qp.size else None,
        }
