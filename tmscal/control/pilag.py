"""The over-actuated loops' controller of Vermillion et al. (Fig. 7): feedforward + PI + lag.

Per loop: the heater feedforward comes from the stored map (the SVM law (39), or a fixed level);
the valve feedforward is the bypass ratio that holds the setpoint at steady state with that heater
power, trimmed on the controller's model for all loops together whenever the measured
disturbances or the setpoints change. The valve's feedback is the PI + lag (40) on the tracking
error, with back-calculation anti-windup against its limits (``γ >= 0.05``, Remark IV.1); the
heater stays out of feedback unless the loop carries a PI + lag for it too (Fig. 10). The heater
is cut while the flow through it (bypass ratio times the measured loop flow) is below a minimum,
as the rig's flow switch does.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from tmscal.calibrate.feedback import PILag
from tmscal.calibrate.trim import DirectChannel, Trim
from tmscal.control.base import ControlStep, Controller, index_map
from tmscal.results import SolveResult


@dataclass
class LoopDesign:
    """One loop's calibration, as the controller uses it.

    Attributes
    ----------
    output, valve, heater : str
        The controlled output and the loop's two inputs (model names).
    reference : int
        Position of the loop in its calibration (its setpoint is found by the output's name among
        the loop's references).
    valve_pilag : PILag
    heater_pilag : PILag or None
        None keeps the heater out of feedback.
    feedforward : object or None
        Anything with ``heater(X) -> (n,)`` (an :class:`~tmscal.calibrate.feedforward.SVMFeedforward`);
        None holds the heater at ``heater_fixed``.
    features : FeatureMap or None
        Builds the feedforward's inputs from the disturbances and setpoint.
    heater_fixed : float
    valve_limits, heater_limits : (float, float)
    flow_output : str or None
        Measured loop flow for the heater cut; None: no cut.
    min_heater_flow : float
        Heater cut below this flow through the heater (kg/s).
    """

    output: str
    valve: str
    heater: str
    reference: int
    valve_pilag: PILag
    heater_pilag: PILag | None = None
    feedforward: object | None = None
    features: object | None = None
    heater_fixed: float = 0.0
    valve_limits: tuple[float, float] = (0.05, 0.95)
    heater_limits: tuple[float, float] = (0.0, 4.5)
    flow_output: str | None = None
    min_heater_flow: float = 0.0


class _PILagState:
    """Discrete PI + lag (Tustin lag on the error, forward-Euler integral) with back-calculation."""

    def __init__(self, c: PILag, dt: float, lo: float, hi: float):
        self.c, self.dt, self.lo, self.hi = c, dt, lo, hi
        # lag (a s + 1) / (b s + 1) by Tustin: e_f[k] = p0 e[k] + p1 e[k-1] - q1 e_f[k-1]
        den = 2 * c.b + dt
        self.p0, self.p1, self.q1 = (2 * c.a + dt) / den, (dt - 2 * c.a) / den, (dt - 2 * c.b) / den
        self.tt = abs(c.kp / c.ki) if c.ki != 0 else 1.0
        self.e_prev = self.ef_prev = 0.0
        self.integral = 0.0

    def step(self, e: float, u_ff: float) -> float:
        ef = self.p0 * e + self.p1 * self.e_prev - self.q1 * self.ef_prev
        self.e_prev, self.ef_prev = e, ef
        raw = u_ff + self.c.kp * ef + self.integral
        sat = min(max(raw, self.lo), self.hi)
        self.integral += self.dt * (self.c.ki * ef + (sat - raw) / self.tt)
        return sat


class FeedforwardPILag(Controller):
    """Feedforward (stored map + trimmed valve) and PI + lag feedback for one or more loops.

    Parameters
    ----------
    loops : list of LoopDesign
    x_guess : array_like, shape (n_x,)
        Start of the first trim (later trims start from the last).
    name : str
    """

    name = "new"

    def __init__(self, loops, x_guess, name="new"):
        self.loops = list(loops)
        self.x_guess = x_guess
        self.name = name

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        where = f"controller {self.name!r} on model {model.name!r}"
        outs = [lp.output for lp in self.loops]
        # plant and model meet through names: measurements, inputs, disturbances, references
        self.y_idx_ = index_map(outs, signals.outputs, "outputs", where)
        self.r_idx_ = index_map(outs, signals.references, "references", where)
        self.flow_idx_ = [index_map([lp.flow_output], signals.outputs, "outputs", where)[0] if lp.flow_output else None
                          for lp in self.loops]
        self.d_map_ = index_map(model.disturbance_names, signals.disturbances, "disturbances", where)
        self.valve_u_ = index_map([lp.valve for lp in self.loops], signals.inputs, "inputs", where)
        self.heater_u_ = index_map([lp.heater for lp in self.loops], signals.inputs, "inputs", where)
        self.u_to_model_ = index_map(model.input_names, signals.inputs, "inputs", where)
        self.i_valve_ = index_map([lp.valve for lp in self.loops], model.input_names, "inputs", where)
        self.i_heater_ = index_map([lp.heater for lp in self.loops], model.input_names, "inputs", where)
        index_map(outs, model.output_names, "outputs", where)
        first, rest = self.loops[0], self.loops[1:]
        self.trim_ = Trim(model, first.output, first.valve, first.valve_limits,
                          [DirectChannel(lp.output, lp.valve, lp.valve_limits) for lp in rest])
        self.valve_fb_ = [_PILagState(lp.valve_pilag, self.dt_, *lp.valve_limits) for lp in self.loops]
        self.heater_fb_ = [_PILagState(lp.heater_pilag, self.dt_, *lp.heater_limits) if lp.heater_pilag else None
                           for lp in self.loops]
        self.key_ = None
        self.x_ss_ = np.asarray(self.x_guess, dtype=float).reshape(model.nx)
        self.s_ss_ = None
        self.n_trim_infeasible_ = 0
        self.n_trim_failed_ = 0

    def _feedforward(self, d_model, r_loops, u_model):
        """Heater levels from the maps, valves trimmed for all loops (model input order):
        ``(heater (n,), valve (n,), result)``."""
        heater = np.array([
            float(lp.feedforward.heater(lp.features(d_model, r_loops[j]))[0]) if lp.feedforward is not None else lp.heater_fixed
            for j, lp in enumerate(self.loops)
        ])
        u = u_model.copy()
        u[self.i_heater_] = heater
        res = self.trim_.solve(u, d_model, r_loops, self.x_ss_, s_guess=self.s_ss_)
        if res.status == "failed":
            self.n_trim_failed_ += 1
            return heater, u[self.i_valve_], res
        if res.status == "infeasible":
            self.n_trim_infeasible_ += 1
        self.x_ss_, self.s_ss_ = res.x, res.s
        return heater, res.u[self.i_valve_], res

    def step(self, obs):
        t0 = time.perf_counter()
        d_model = np.asarray(obs.d, dtype=float)[self.d_map_]
        r_loops = np.asarray(obs.r, dtype=float)[self.r_idx_]
        key = (tuple(np.round(d_model, 9)), tuple(np.round(r_loops, 9)))
        status = "ok"
        if key != self.key_:
            u_model = self.u_last_[self.u_to_model_]
            self.ff_heater_, self.ff_valve_, res = self._feedforward(d_model, r_loops, u_model)
            self.key_ = key
            status = "ok" if res.status != "failed" else "trim_failed"
        u = self.u_last_.copy()
        y = np.asarray(obs.y, dtype=float)
        for j, lp in enumerate(self.loops):
            e = float(r_loops[j]) - float(y[self.y_idx_[j]])
            valve = self.valve_fb_[j].step(e, float(self.ff_valve_[j]))
            heat = float(self.ff_heater_[j])
            if self.heater_fb_[j] is not None:
                heat = self.heater_fb_[j].step(e, heat)
            if self.flow_idx_[j] is not None and valve * float(y[self.flow_idx_[j]]) < lp.min_heater_flow:
                heat = 0.0
            u[self.valve_u_[j]] = valve
            u[self.heater_u_[j]] = min(max(heat, lp.heater_limits[0]), lp.heater_limits[1])
        # a failed trim keeps the last feedforward: counted by its status, the loop still acts on u
        return ControlStep(u, SolveResult(True, status, 0, time.perf_counter() - t0))
