"""The baseline of Vermillion et al. (41): one PI output split between valve and heater.

Per loop, ``u = k_p e + k_i ∫ e`` in normalised units (-1 .. 1) drives one actuator at a time::

    u >= 0:  valve at γ_max, heater at u · Q_max          (heating)
    u <  0:  valve at γ_max + u (γ_max - γ_min), heater 0 (cooling)

The paper's (41) adds ``u`` to ``γ_max`` and uses ``u`` as heater power directly, mixing units;
normalising both actuators by their spans keeps one gain meaningful for both, and the valve
branch then has the same gain per K as a PI on the valve alone with gain ``k_p (γ_max - γ_min)``.
The integral is held by back-calculation so ``u`` stays in ``[-1, 1]``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from tmscal.control.base import ControlStep, Controller, index_map
from tmscal.results import SolveResult


@dataclass
class SplitRangeLoop:
    """One loop of the baseline: signals, normalised PI gains and actuator ranges."""

    output: str
    valve: str
    heater: str
    reference: int
    kp: float
    ki: float
    valve_limits: tuple[float, float] = (0.05, 0.95)
    heater_limits: tuple[float, float] = (0.0, 4.5)


class SplitRangePI(Controller):
    """The baseline (41) for one or more loops."""

    name = "baseline"

    def __init__(self, loops, name="baseline"):
        self.loops = list(loops)
        self.name = name

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        where = f"controller {self.name!r}"
        outs = [lp.output for lp in self.loops]
        iy = index_map(outs, signals.outputs, "outputs", where)
        ir = index_map(outs, signals.references, "references", where)
        iv = index_map([lp.valve for lp in self.loops], signals.inputs, "inputs", where)
        ih = index_map([lp.heater for lp in self.loops], signals.inputs, "inputs", where)
        self.idx_ = list(zip(iy, ir, iv, ih))
        # start bumpless from the valve position given (cooling branch) or the heater power (heating)
        self.integral_ = []
        for lp, (_, _, v, h) in zip(self.loops, self.idx_):
            v_lo, v_hi = lp.valve_limits
            h_lo, h_hi = lp.heater_limits
            if u0[h] > h_lo:
                self.integral_.append(min((u0[h] - h_lo) / (h_hi - h_lo), 1.0))
            else:
                self.integral_.append(max((u0[v] - v_hi) / (v_hi - v_lo), -1.0))

    def step(self, obs):
        t0 = time.perf_counter()
        u = self.u_last_.copy()
        for j, (lp, (iy, ir, iv, ih)) in enumerate(zip(self.loops, self.idx_)):
            e = float(obs.r[ir]) - float(obs.y[iy])
            raw = lp.kp * e + self.integral_[j]
            sat = min(max(raw, -1.0), 1.0)
            tt = abs(lp.kp / lp.ki) if lp.ki else 1.0
            self.integral_[j] += self.dt_ * (lp.ki * e + (sat - raw) / tt)
            v_lo, v_hi = lp.valve_limits
            h_lo, h_hi = lp.heater_limits
            if sat >= 0:
                u[iv], u[ih] = v_hi, h_lo + sat * (h_hi - h_lo)
            else:
                u[iv], u[ih] = max(v_hi + sat * (v_hi - v_lo), v_lo), h_lo
        return ControlStep(u, SolveResult(True, "ok", 0, time.perf_counter() - t0))
