"""State estimates of a prediction model from what the loop measures and what the controller applied.

A prediction model's states are not all measured: the BEV plant's valve positions and pump
speeds are states (actuator lags), not outputs, and so are an identified model's lagged
inputs (``<input>_act``). The estimate is carried through the model itself: after each step
the controller predicts ``x̂⁻ = F(x̂, u_applied, d)`` (the model's own RK4 step over the sample,
so a lag actuator integrates exactly the input the plant got), and at the next sample corrects
it from the measurement:

``"measured"``
    states that are measured (a model state named like a measured plant output) are replaced
    by the measurement; the others keep their prediction.
``"ekf"``
    an extended Kalman filter on the model: the correction uses every model output that the
    loop measures (states and algebraic outputs, e.g. flows), with ``F``'s and ``h``'s
    Jacobians from CasADi, process noise per state and measurement noise per output. For
    noisy temperatures.
``"plant"``
    the plant's true state (``Observation.x_plant``), for the oracle: the model must have the
    plant's states.

The first estimate takes the measured states from the first measurement and puts every other
state at its equilibrium given those, the first input and the first disturbance (for an
actuator lag ``τ·ż = u − z`` that is ``z = u``), by Newton's method on ``f``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tmscal.control.base import LoopSignals, Observation, index_map
from tmscal.errors import ConfigError
from tmscal.models.casadi_tools import cached, symbols
from tmscal.models.linearise import equilibrium
from tmscal.models.protocol import Model, casadi_name
from tmscal.models.simulate import _rk4, choose_substeps, eigenvalues

METHODS = ("measured", "ekf", "plant")


def _step_jacobians(model: Model, dt: float, substeps: int) -> ca.Function:
    """``(x, u, d, p) -> (F, dF/dx, h, dh/dx)`` of the model's RK4 sample step, cached per model."""

    def build():
        x, u, d, p = symbols(model)
        F = _rk4(model, x, u, d, p, dt, substeps)
        h = model.h(x, u, d, p)
        return ca.Function(casadi_name(model.name, "ekf"), [x, u, d, p], [F, ca.jacobian(F, x), h, ca.jacobian(h, x)])

    return cached(("ekf", float(dt), int(substeps)), model, build)


class StateEstimator:
    """The state estimate ``x̂`` of ``model`` in a closed loop.

    Parameters
    ----------
    model : Model
        The prediction model.
    dt : float
        Sample step, s.
    signals : LoopSignals
        What the loop measures and sets.
    method : {"measured", "ekf", "plant"}
    process_std : dict, optional
        EKF process noise per state name: standard deviation of the model's error over one
        sample (default 0.05 in the state's unit for measured states, 1 % of the bound range or
        0.05 for others).
    measurement_std : dict, optional
        EKF measurement noise per output name (default 0.1 in the output's unit).

    Attributes
    ----------
    x_ : ndarray, shape (n_x,)
        The current estimate (after :meth:`update`) or prediction (after :meth:`predict`).
    P_ : ndarray, shape (n_x, n_x)
        The EKF covariance (``"ekf"`` only).
    """

    def __init__(self, model: Model, dt: float, signals: LoopSignals, method: str = "measured",
                 process_std: dict | None = None, measurement_std: dict | None = None):
        if method not in METHODS:
            raise ConfigError(f"state estimate {method!r} is not one of {', '.join(METHODS)}")
        self.model, self.dt, self.signals, self.method = model, float(dt), signals, method
        self.process_std = dict(process_std or {})
        self.measurement_std = dict(measurement_std or {})
        where = f"model {model.name!r}"
        self.u_index = index_map(model.input_names, signals.inputs, "inputs", where)
        # a model disturbance is a measured disturbance of the loop, or a measured plant output that
        # no actuator sets directly (the heat a component rejects, fed forward)
        names = model.disturbance_names
        missing = [n for n in names if n not in signals.disturbances and n not in signals.outputs]
        if missing:
            raise ConfigError(f"{where}: disturbances {missing} are neither measured disturbances {signals.disturbances} "
                              f"nor measured outputs {signals.outputs} of the loop")
        self.d_from_y = np.array([n not in signals.disturbances for n in names], dtype=bool)
        self.d_index = np.array([signals.outputs.index(n) if from_y else signals.disturbances.index(n)
                                 for n, from_y in zip(names, self.d_from_y)], dtype=int)
        # how such a disturbance moves over a preview with the loop's previewed disturbances (the model's own gains)
        previews = dict(model.meta.get("disturbance_preview") or {})
        self.d_preview_ = []
        for i, n in enumerate(names):
            gains = previews.get(n) if self.d_from_y[i] else None
            if gains:
                idx = index_map(list(gains), signals.disturbances, "preview sources", f"{where}: disturbance {n!r}")
                self.d_preview_.append((i, idx, np.array(list(gains.values()), dtype=float)))
        self.measured = np.array([i for i, n in enumerate(model.state_names) if n in signals.outputs], dtype=int)
        self.measured_y = np.array([signals.outputs.index(model.state_names[i]) for i in self.measured], dtype=int)
        self.y_model = np.array([i for i, n in enumerate(model.output_names) if n in signals.outputs], dtype=int)
        self.y_plant = np.array([signals.outputs.index(model.output_names[i]) for i in self.y_model], dtype=int)
        if method == "plant":
            self.x_index = index_map(model.state_names, signals.states, "states", f"{where} (state estimate 'plant')")
        unknown = set(self.process_std) - set(model.state_names)
        if unknown:
            raise ConfigError(f"{where}: process_std names {sorted(unknown)}, which are not its states {model.state_names}")
        unknown = set(self.measurement_std) - {model.output_names[i] for i in self.y_model}
        if unknown:
            raise ConfigError(f"{where}: measurement_std names {sorted(unknown)}, which are not measured outputs of the model")
        if method == "ekf" and self.y_model.size == 0:
            raise ConfigError(f"{where}: state estimate 'ekf' needs model outputs the loop measures; it measures {signals.outputs}")

    # -- model-order views of the loop's vectors ------------------------------------------------
    def u_of(self, u_plant) -> np.ndarray:
        return np.asarray(u_plant, dtype=float)[self.u_index]

    def d_of(self, d_plant, y=None) -> np.ndarray:
        """Disturbances in the model's order; works on (n_d,) and (H, n_d). Those the loop measures as
        plant outputs come from the measurement ``y`` (n_y,): held over a preview, or moved by the model's
        gains on the previewed plant disturbances (``meta["disturbance_preview"]``) from row 0 on."""
        d_plant = np.asarray(d_plant, dtype=float)
        if not self.d_from_y.any():
            return d_plant[..., self.d_index]
        if y is None:
            raise ConfigError(f"model {self.model.name!r}: disturbances measured as outputs need the measurement")
        out = np.empty(d_plant.shape[:-1] + (len(self.d_index),))
        own = ~self.d_from_y
        out[..., own] = d_plant[..., self.d_index[own]]
        out[..., self.d_from_y] = np.asarray(y, dtype=float)[self.d_index[self.d_from_y]]
        if d_plant.ndim == 2:
            for i, idx, g in self.d_preview_:
                out[:, i] += (d_plant[:, idx] - d_plant[0, idx]) @ g
        return out

    # -- the filter -----------------------------------------------------------------------------
    def reset(self, obs: Observation, u0) -> np.ndarray:
        """The first estimate from the first observation and the input before it."""
        m = self.model
        u, d = self.u_of(u0), self.d_of(obs.d, obs.y)
        lam = eigenvalues(m, self._guess(obs), u, d)
        self.substeps = choose_substeps(lam, self.dt)
        self.F = _step_jacobians(m, self.dt, self.substeps)
        if self.method == "plant":
            self.x_ = np.asarray(obs.x_plant, dtype=float)[self.x_index]
        else:
            self.x_ = self._equilibrium(self._guess(obs), u, d)
        if self.method == "ekf":
            self.Q_ = np.diag(self._process_var())
            self.R_ = np.diag([self.measurement_std.get(m.output_names[i], 0.1) ** 2 for i in self.y_model])
            self.P_ = self.Q_ * 10.0
        return self.x_.copy()

    def _guess(self, obs: Observation) -> np.ndarray:
        lo, hi = self.model.bounds("states")
        both = np.isfinite(lo) & np.isfinite(hi)
        x = np.zeros(self.model.nx)
        x[both] = 0.5 * (lo[both] + hi[both])
        x[~both & np.isfinite(lo)] = lo[~both & np.isfinite(lo)]
        x[~both & np.isfinite(hi)] = hi[~both & np.isfinite(hi)]
        x[self.measured] = obs.y[self.measured_y]
        return x

    def _equilibrium(self, x: np.ndarray, u, d) -> np.ndarray:
        """``x`` with the unmeasured states at their equilibrium (the guess kept if Newton fails)."""
        return equilibrium(self.model, x, np.setdiff1d(np.arange(self.model.nx), self.measured), u, d)

    def _process_var(self) -> np.ndarray:
        lo, hi = self.model.bounds("states")
        out = []
        for i, s in enumerate(self.model.states):
            default = 0.05 if i in self.measured else (0.01 * (hi[i] - lo[i]) if np.isfinite(hi[i] - lo[i]) else 0.05)
            out.append(self.process_std.get(s.name, default) ** 2)
        return np.array(out)

    def update(self, obs: Observation, u_prev) -> np.ndarray:
        """Correct the prediction with the measurement of ``obs``; returns ``x̂`` (n_x,)."""
        if self.method == "plant":
            self.x_ = np.asarray(obs.x_plant, dtype=float)[self.x_index]
        elif self.method == "measured":
            self.x_[self.measured] = obs.y[self.measured_y]
        else:
            u, d = self.u_of(u_prev), self.d_of(obs.d, obs.y)
            _, _, h, H = (np.asarray(v, dtype=float) for v in self.F(self.x_, u, d, self.model.p))
            H = H.reshape(self.model.ny, self.model.nx)[self.y_model]
            innovation = obs.y[self.y_plant] - h.reshape(-1)[self.y_model]
            S = H @ self.P_ @ H.T + self.R_
            K = np.linalg.solve(S, H @ self.P_).T
            self.x_ = self.x_ + K @ innovation
            I_KH = np.eye(self.model.nx) - K @ H
            self.P_ = I_KH @ self.P_ @ I_KH.T + K @ self.R_ @ K.T
        return self.x_.copy()

    def predict(self, u_plant, obs: Observation) -> None:
        """Advance the estimate over one sample with the input the plant got and the disturbance now."""
        if self.method == "plant":
            return
        u, d = self.u_of(u_plant), self.d_of(obs.d, obs.y)
        F, A, _, _ = (np.asarray(v, dtype=float) for v in self.F(self.x_, u, d, self.model.p))
        self.x_ = F.reshape(-1)
        if self.method == "ekf":
            A = A.reshape(self.model.nx, self.model.nx)
            self.P_ = A @ self.P_ @ A.T + self.Q_
