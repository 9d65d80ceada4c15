"""What the model-predictive controllers (``mpc``, ``nmpc``) share.

A predictive controller plans over a horizon on its prediction model(s) and applies the first
move. This base does everything around the optimisation:

- **Modes.** One or more prediction models, each with the box of inputs and states it can be
  trusted in (:class:`Mode`; an identified model selected per configuration gives one mode per
  configuration). Every ``mode_check_s`` seconds (and whenever the current mode's solve fails)
  every mode is solved and the plan of least objective acts; in between only the current mode is
  solved. Leaving the current mode needs a gain of ``switch_margin`` (relative), so near-ties do
  not chatter.
- **Estimation.** Per mode a :class:`~tmscal.control.estimate.StateEstimator`, corrected from
  each measurement and advanced with the input the plant really got.
- **Preview.** The disturbances and references over the horizon come from the observation
  (the cycle ahead with ``preview``, the present held without), mapped to the model's order.
- **Fallback.** A failed solve never stops the loop: the last good plan, shifted by the
  samples since it was made, acts (its last move held beyond its end); counted.

A subclass implements :meth:`prepare` (build a mode's solver once) and :meth:`solve`.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass

import numpy as np

from tmscal.control.base import ControlStep, Controller, LoopSignals, Observation, index_map
from tmscal.control.estimate import StateEstimator
from tmscal.control.objective import Objective
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model
from tmscal.results import SolveResult


@dataclass
class Mode:
    """A prediction model and the box it is trusted in.

    Attributes
    ----------
    name : str
    model : Model
    u_lower, u_upper : ndarray, shape (n_u,)
        Input bounds, hard, model input order.
    x_lower, x_upper : ndarray, shape (n_x,)
        State bounds (``±inf`` where none). The NMPC bounds its planned states by them, relaxed to
        admit the state estimate; the MPC uses them only to choose its linearisation point.
    note : str
        Where the bounds come from.
    """

    name: str
    model: Model
    u_lower: np.ndarray
    u_upper: np.ndarray
    x_lower: np.ndarray
    x_upper: np.ndarray
    note: str = ""

    @classmethod
    def of_model(cls, model: Model, name: str | None = None) -> "Mode":
        """The model in its own declared box."""
        (ul, uh), (xl, xh) = model.bounds("inputs"), model.bounds("states")
        return cls(name or model.name, model, ul, uh, xl, xh, "the model's declared bounds")

    def to_dict(self) -> dict:
        m = self.model
        fin = lambda v: None if not np.isfinite(v) else float(v)  # noqa: E731
        return {
            "name": self.name, "model": m.name, "note": self.note,
            "inputs": {n: [fin(a), fin(b)] for n, a, b in zip(m.input_names, self.u_lower, self.u_upper)},
            "states": {n: [fin(a), fin(b)] for n, a, b in zip(m.state_names, self.x_lower, self.x_upper)
                       if np.isfinite(a) or np.isfinite(b)},
        }


@dataclass
class Plan:
    """A mode's optimal plan: ``u`` (n_steps, n_u) in the model's input order from the sample it was made at."""

    u: np.ndarray
    k: int
    objective: float


class PredictiveController(Controller):
    """Base of the MPC and NMPC controllers (see the module docstring).

    Parameters
    ----------
    objective : Objective
        The stage cost on the models' outputs.
    horizon_steps : int
        Samples of preview the controller needs (the plan's horizon, in loop samples).
    modes : list of Mode, optional
        Prediction models with their boxes; default one mode: the model the loop gives, in its
        declared bounds.
    preview : bool
    estimator : {"measured", "ekf", "plant"}
    estimator_options : dict, optional
        ``process_std``, ``measurement_std`` for the EKF.
    switch_margin : float
        Relative objective gain needed to leave the current mode.
    mode_check_s : float
        How often the other modes are solved too (s; 0: every sample).
    """

    def __init__(self, objective: Objective, horizon_steps: int, modes: list[Mode] | None = None, *,
                 preview: bool = True, estimator: str = "measured", estimator_options: dict | None = None,
                 switch_margin: float = 0.01, mode_check_s: float = 0.0):
        self.objective = objective
        self.horizon_steps = int(horizon_steps)
        self.modes = modes
        self.preview = bool(preview)
        self.estimator = estimator
        self.estimator_options = dict(estimator_options or {})
        self.switch_margin = float(switch_margin)
        self.mode_check_s = float(mode_check_s)

    @property
    def preview_steps(self) -> int:
        return self.horizon_steps + 1

    @property
    def needs_plant_state(self) -> bool:
        return self.estimator == "plant"

    # -- setup ------------------------------------------------------------------------------------
    def reset(self, model: Model, dt: float, u0, signals: LoopSignals) -> None:
        super().reset(model, dt, u0, signals)
        if self.horizon_steps < 1:
            raise ConfigError(f"{self.name}: the horizon must be at least one sample, got {self.horizon_steps}")
        self.modes_ = list(self.modes) if self.modes else [Mode.of_model(model)]
        names = [m.name for m in self.modes_]
        if len(set(names)) != len(names):
            raise ConfigError(f"{self.name}: mode names must differ, got {names}")
        self.r_index_ = index_map(list(self.objective.track), signals.references, "tracked outputs (cost.track)",
                                  f"{self.name}: the cycle has references for")
        self.estimators_ = []
        for mode in self.modes_:
            m = mode.model
            missing = [n for n in self.objective.outputs if n not in m.output_names]
            if missing:
                raise ConfigError(f"{self.name}: the cost names outputs {missing} that model {m.name!r} does not have "
                                  f"(its outputs: {m.output_names}); give the model derived outputs for them")
            self.estimators_.append(StateEstimator(m, dt, signals, self.estimator, **self.estimator_options))
            for what, arr, n in (("u_lower", mode.u_lower, m.nu), ("u_upper", mode.u_upper, m.nu),
                                 ("x_lower", mode.x_lower, m.nx), ("x_upper", mode.x_upper, m.nx)):
                if np.shape(arr) != (n,):
                    raise ConfigError(f"{self.name}: mode {mode.name!r} {what} has shape {np.shape(arr)}, expected ({n},)")
        self.current_ = 0
        self.checked_k_ = None
        self.plan_: Plan | None = None
        self.mode_counts_ = [Counter() for _ in self.modes_]
        self.mode_steps_ = Counter()
        for i, mode in enumerate(self.modes_):
            self.prepare(i, mode)

    def prepare(self, index: int, mode: Mode) -> None:
        """Build mode ``index``'s solver (called once per reset)."""
        raise NotImplementedError

    def solve(self, index: int, x0: np.ndarray, d: np.ndarray, r: np.ndarray, u_prev: np.ndarray, k: int):
        """Plan for mode ``index``.

        Parameters
        ----------
        x0 : ndarray, shape (n_x,)
            The state estimate in the mode model's order.
        d : ndarray, shape (H, n_d)
            Disturbances over the horizon (row 0 now), model order.
        r : ndarray, shape (H, n_r)
            The cycle's references over the horizon (the loop's order; ``r_index_`` picks those of
            ``objective.track``).
        u_prev : ndarray, shape (n_u,)
            The input applied at the previous sample, model order.
        k : int
            The sample index.

        Returns
        -------
        plan : ndarray, shape (n_steps, n_u)
            Inputs per loop sample from now (model order).
        objective : float
        result : SolveResult
        """
        raise NotImplementedError

    # -- the step -------------------------------------------------------------------------------------
    def start(self, obs: Observation) -> None:
        for est in self.estimators_:
            est.reset(obs, self.u_last_)

    def step(self, obs: Observation) -> ControlStep:
        t0 = time.perf_counter()
        every = max(1, int(round(self.mode_check_s / self.dt_))) if self.mode_check_s > 0 else 1
        check = self.checked_k_ is None or obs.k - self.checked_k_ >= every
        outcomes = {}
        for i, est in enumerate(self.estimators_):
            est.update(obs, self.u_last_)

        def run(i):
            est = self.estimators_[i]
            plan, value, res = self.solve(i, est.x_.copy(), est.d_of(obs.d_preview, obs.y), obs.r_preview,
                                          est.u_of(self.u_last_), obs.k)
            self.mode_counts_[i][res.status] += 1
            outcomes[i] = (plan, value, res)

        run(self.current_)
        if check or not self._good(outcomes[self.current_]):
            for i in range(len(self.modes_)):
                if i not in outcomes:
                    run(i)
            self.checked_k_ = obs.k
        ok = [i for i, o in outcomes.items() if self._good(o)]
        chosen = self.current_
        if ok:
            best = min(ok, key=lambda i: outcomes[i][1])
            if self.current_ in ok and best != self.current_:
                cur, new = outcomes[self.current_][1], outcomes[best][1]
                if not new < cur - self.switch_margin * abs(cur):
                    best = self.current_
            chosen = best
        plan, value, res = outcomes[chosen]
        iterations = sum(o[2].iterations for o in outcomes.values())
        wall = time.perf_counter() - t0
        if ok:
            self.current_ = chosen
            self.plan_ = Plan(plan, obs.k, value)
            self.mode_steps_[self.modes_[chosen].name] += 1
            u = self._to_plant(plan[0], chosen)
            return ControlStep(u, SolveResult(res.success, res.status, iterations, wall, res.message))
        return ControlStep(self.u_last_.copy(), SolveResult(False, res.status, iterations, wall, res.message))

    @staticmethod
    def _good(outcome) -> bool:
        plan, value, res = outcome
        return bool(res.success and np.isfinite(value) and len(plan))

    def _to_plant(self, u_model: np.ndarray, mode: int) -> np.ndarray:
        u = self.u_last_.copy()
        u[self.estimators_[mode].u_index] = u_model
        return u

    def fallback(self, obs: Observation) -> np.ndarray:
        """The last good plan shifted to now (its last move held past its end); hold if there is none."""
        if self.plan_ is None:
            return self.u_last_.copy()
        j = min(obs.k - self.plan_.k, len(self.plan_.u) - 1)
        return self._to_plant(self.plan_.u[j], self.current_)

    def applied(self, u, obs: Observation) -> None:
        super().applied(u, obs)
        for est in self.estimators_:
            est.predict(u, obs)

    def info(self) -> dict:
        return {
            **super().info(),
            "horizon_steps": self.horizon_steps,
            "estimator": self.estimator,
            "objective": {"track": dict(self.objective.track), "energy": dict(self.objective.energy)},
            "modes": [m.to_dict() for m in getattr(self, "modes_", self.modes or [])],
            "switch_margin": self.switch_margin,
            "mode_check_s": self.mode_check_s,
            "mode_solves": {m.name: dict(c) for m, c in zip(getattr(self, "modes_", []), getattr(self, "mode_counts_", []))},
            "mode_steps": dict(getattr(self, "mode_steps_", {})),
        }
