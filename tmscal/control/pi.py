"""A discrete PI controller with back-calculation anti-windup."""

from __future__ import annotations

import time


from tmscal.control.base import ControlStep, Controller
from tmscal.errors import ConfigError
from tmscal.results import SolveResult


class PIController(Controller):
    """PI on one measured output driving one input, with back-calculation anti-windup.

    ``u = u_ff + kp * e + I``, with ``e = r - y`` for ``direction="heating"`` (more input
    raises ``y``) and ``e = y - r`` for ``"cooling"``. The integrator follows
    ``I += dt * (kp / ti * e + (u_sat - u) / tt)``, so when the input saturates the
    integrator is pulled back within ``tt`` seconds instead of winding up.

    Parameters
    ----------
    output : str
        The measured output it controls (a name in the model's outputs).
    input : str
        The input it sets (a name in the model's inputs).
    kp : float
        Proportional gain, input units per output unit.
    ti : float
        Integral time, s.
    tt : float or None
        Anti-windup tracking time, s; default ``ti``.
    u_ff : float
        Constant feedforward (the input at the operating point).
    direction : {"heating", "cooling"}
    """

    name = "pi"

    def __init__(self, output, input, kp, ti, tt=None, u_ff=0.0, direction="heating"):
        self.output = output
        self.input = input
        self.kp = kp
        self.ti = ti
        self.tt = tt
        self.u_ff = u_ff
        self.direction = direction

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        if self.direction not in ("heating", "cooling"):
            raise ConfigError(f"PI direction {self.direction!r} is not 'heating' or 'cooling'")
        if self.ti <= 0:
            raise ConfigError(f"PI integral time ti = {self.ti} must be > 0")
        try:
            self.y_index_ = signals.outputs.index(self.output)
            self.u_index_ = signals.inputs.index(self.input)
            self.r_index_ = signals.references.index(self.output)
        except ValueError:
            raise ConfigError(
                f"PI controls output {self.output!r} with input {self.input!r}; the loop measures "
                f"{signals.outputs}, sets {signals.inputs} and has references for {signals.references}"
            ) from None
        self.u_min_, self.u_max_ = signals.u_lower[self.u_index_], signals.u_upper[self.u_index_]
        self.sign_ = 1.0 if self.direction == "heating" else -1.0
        self.integral_ = float(u0[self.u_index_]) - self.u_ff
        self.tt_ = float(self.tt) if self.tt is not None else float(self.ti)

    def step(self, obs):
        t0 = time.perf_counter()
        e = self.sign_ * (float(obs.r[self.r_index_]) - float(obs.y[self.y_index_]))
        u_raw = self.u_ff + self.kp * e + self.integral_
        u_sat = min(max(u_raw, self.u_min_), self.u_max_)
        self.integral_ += self.dt_ * (self.kp / self.ti * e + (u_sat - u_raw) / self.tt_)
        u = self.u_last_.copy()
        u[self.u_index_] = u_sat
        return ControlStep(u, SolveResult(True, "ok", 0, time.perf_counter() - t0))
