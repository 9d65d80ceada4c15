"""``thermostat``: what a production thermal system does without optimisation.

Each listed input follows a two-point (hysteresis) switch on a measured signal; the others are
held at fixed values (fixed pump speeds). A switch is on or off::

    cooling switch (on > off):  on when the signal rises above ``on``, off when it falls below ``off``
    heating switch (on < off):  on when the signal falls below ``on``, off when it rises above ``off``

and sets its input to ``on_value`` or ``off_value``. The signal is a formula over the measured
outputs and disturbances (:func:`tmscal.models.derived.formula`), e.g. ``T_1`` or
``fmin(T_8 - T_1, 17 - T_1)`` ("the drive is warmer than the battery and the battery is cold").
The first sample decides each switch from its signal alone (on beyond the midpoint of the
two thresholds).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tmscal.control.base import ControlStep, Controller, index_map
from tmscal.errors import ConfigError
from tmscal.models.derived import formula
from tmscal.results import SolveResult


@dataclass(frozen=True)
class Switch:
    """A hysteresis switch driving ``input`` from ``signal`` (see the module docstring)."""

    input: str
    signal: str
    on: float
    off: float
    on_value: float = 1.0
    off_value: float = 0.0
    why: str = ""


class Thermostat(Controller):
    """Hysteresis switches on some inputs, fixed values on the others.

    Parameters
    ----------
    switches : list of Switch
    fixed : dict
        ``{input: value}`` for the inputs no switch drives (every input must be one or the other).
    """

    name = "thermostat"

    def __init__(self, switches: list[Switch], fixed: dict, name: str | None = None):
        self.switches = list(switches)
        self.fixed = dict(fixed)
        if name:
            self.name = name

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        driven = [s.input for s in self.switches]
        index_map(driven + list(self.fixed), signals.inputs, "inputs", f"{self.name}")
        both = set(driven) & set(self.fixed)
        missing = [n for n in signals.inputs if n not in driven and n not in self.fixed]
        if both or missing or len(set(driven)) != len(driven):
            raise ConfigError(f"{self.name}: every input needs one switch or one fixed value; "
                              f"both for {sorted(both)}, neither for {missing}, duplicates {sorted({d for d in driven if driven.count(d) > 1})}")
        for s in self.switches:
            if s.on == s.off:
                raise ConfigError(f"{self.name}: switch of {s.input!r} has on = off = {s.on}: no hysteresis")
        y = ca.SX.sym("y", len(signals.outputs))
        d = ca.SX.sym("d", len(signals.disturbances))
        names = {n: y[i] for i, n in enumerate(signals.outputs)}
        names.update({n: d[i] for i, n in enumerate(signals.disturbances) if n not in names})
        exprs = [formula(s.signal, names, f"{self.name} switch of {s.input!r}") for s in self.switches]
        self.signal_fn_ = ca.Function("switch_signals", [y, d], [ca.vertcat(*[ca.SX(e) if not isinstance(e, ca.SX) else e for e in exprs])])
        self.u_index_ = {n: signals.inputs.index(n) for n in [*driven, *self.fixed]}
        self.state_ = None

    def step(self, obs):
        t0 = time.perf_counter()
        z = np.asarray(self.signal_fn_(obs.y, obs.d)).ravel() if self.switches else np.zeros(0)
        if self.state_ is None:
            self.state_ = [(zi > 0.5 * (s.on + s.off)) == (s.on > s.off) for s, zi in zip(self.switches, z)]
        for i, (s, zi) in enumerate(zip(self.switches, z)):
            cooling = s.on > s.off
            if cooling:
                self.state_[i] = zi > s.on or (self.state_[i] and zi >= s.off)
            else:
                self.state_[i] = zi < s.on or (self.state_[i] and zi <= s.off)
        u = self.u_last_.copy()
        for s, on in zip(self.switches, self.state_):
            u[self.u_index_[s.input]] = s.on_value if on else s.off_value
        for n, v in self.fixed.items():
            u[self.u_index_[n]] = v
        return ControlStep(u, SolveResult(True, "ok", 0, time.perf_counter() - t0))

    def info(self) -> dict:
        return {**super().info(), "type": "thermostat",
                "switches": [vars(s) for s in self.switches], "fixed": dict(self.fixed)}
