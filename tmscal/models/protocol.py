"""The model protocol shared by plants and identified models.

A model has states ``x``, inputs ``u`` (what a controller sets), measured disturbances ``d``,
parameters ``p`` and outputs ``y``, each a tuple of :class:`Signal` with name, unit and bounds,
and its right-hand side ``f(x, u, d, p) -> dx/dt`` and output map ``h(x, u, d, p) -> y`` as
CasADi functions. Simulation, linearisation, MPC and NMPC all use these two functions.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tmscal.errors import ConfigError


_NOT_NAME = re.compile(r"[^A-Za-z0-9]+")
_RESERVED = {"null", "jac", "hess"}


def casadi_name(*parts) -> str:
    """A valid CasADi function name made of ``parts`` (a model's name, a suffix).

    CasADi names start with a letter, then letters, digits and single underscores, and are not
    ``null``, ``jac`` or ``hess``. Users' names (``T-out``, ``T out``, ``Vorlauf/Rücklauf``)
    stay what they are in signals, reports and artifacts; only the CasADi objects built from
    them get the sanitised form: every run of other characters becomes one ``_``.

    Examples
    --------
    >>> casadi_name("T-out model", "f"), casadi_name("1st", "step"), casadi_name("__")
    ('T_out_model_f', 'm_1st_step', 'm')
    """
    words = [w for p in parts for w in _NOT_NAME.split(str(p)) if w]
    name = "_".join(words) or "m"
    if not name[0].isalpha() or not name.isascii() or name in _RESERVED:
        name = f"m_{name}"
    return name


@dataclass(frozen=True)
class Signal:
    """A named scalar signal with unit and bounds."""

    name: str
    unit: str = "1"
    lower: float = -math.inf
    upper: float = math.inf

    def to_dict(self) -> dict:
        return {"name": self.name, "unit": self.unit, "lower": self.lower, "upper": self.upper}


def signals(names, units=None, lower=None, upper=None) -> tuple[Signal, ...]:
    """Build a tuple of :class:`Signal` from parallel lists (``units`` etc. may be None)."""
    n = len(names)
    units = units or ["1"] * n
    lower = lower if lower is not None else [-math.inf] * n
    upper = upper if upper is not None else [math.inf] * n
    return tuple(Signal(a, b, float(c), float(d)) for a, b, c, d in zip(names, units, lower, upper))


class SignalNames:
    """Name lists of a model's signal groups (``states``, ``inputs``, ``disturbances``, ``outputs``)."""

    @property
    def state_names(self) -> list[str]:
        return [s.name for s in self.states]

    @property
    def input_names(self) -> list[str]:
        return [s.name for s in self.inputs]

    @property
    def disturbance_names(self) -> list[str]:
        return [s.name for s in self.disturbances]

    @property
    def output_names(self) -> list[str]:
        return [s.name for s in self.outputs]


@dataclass
class Model(SignalNames):
    """A continuous-time model ``dx/dt = f(x, u, d; p)``, ``y = h(x, u, d; p)``.

    Attributes
    ----------
    name : str
    states, inputs, disturbances, outputs, params : tuple of Signal
    p : ndarray, shape (n_p,)
        Nominal parameter values.
    f : casadi.Function
        ``f(x[n_x], u[n_u], d[n_d], p[n_p]) -> xdot[n_x]``.
    h : casadi.Function
        ``h(x, u, d, p) -> y[n_y]``.
    meta : dict
        Free-form facts (``integrator``: ``"rk4"`` or ``"cvodes"``, provenance, ...).
    """

    name: str
    states: tuple[Signal, ...]
    inputs: tuple[Signal, ...]
    disturbances: tuple[Signal, ...]
    outputs: tuple[Signal, ...]
    params: tuple[Signal, ...]
    p: np.ndarray
    f: ca.Function
    h: ca.Function
    meta: dict = field(default_factory=dict)

    @classmethod
    def from_expressions(
        cls, name, *, x, u, d, p, xdot, y, states, inputs, disturbances, outputs, params, p_value, meta=None
    ) -> "Model":
        """Build a model from CasADi symbols ``x, u, d, p`` and expressions ``xdot, y``."""
        f = ca.Function(casadi_name(name, "f"), [x, u, d, p], [xdot], ["x", "u", "d", "p"], ["xdot"])
        h = ca.Function(casadi_name(name, "h"), [x, u, d, p], [y], ["x", "u", "d", "p"], ["y"])
        model = cls(
            name=name,
            states=tuple(states),
            inputs=tuple(inputs),
            disturbances=tuple(disturbances),
            outputs=tuple(outputs),
            params=tuple(params),
            p=np.asarray(p_value, dtype=float).reshape(-1),
            f=f,
            h=h,
            meta=dict(meta or {}),
        )
        model.check()
        return model

    # sizes and names --------------------------------------------------------
    @property
    def nx(self) -> int:
        return len(self.states)

    @property
    def nu(self) -> int:
        return len(self.inputs)

    @property
    def nd(self) -> int:
        return len(self.disturbances)

    @property
    def ny(self) -> int:
        return len(self.outputs)


    def bounds(self, which: str = "states") -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of ``states``, ``inputs``, ``disturbances`` or ``outputs``."""
        sig = getattr(self, which)
        return np.array([s.lower for s in sig]), np.array([s.upper for s in sig])

    def check(self) -> None:
        """Raise :class:`ConfigError` if ``f`` and ``h`` do not match the declared sizes."""
        sizes = [self.nx, self.nu, self.nd, len(self.params)]
        for fn, n_out in ((self.f, self.nx), (self.h, self.ny)):
            if fn.n_in() != 4:
                raise ConfigError(f"model {self.name!r}: {fn.name()} takes {fn.n_in()} inputs, expected (x, u, d, p)")
            for i, n in enumerate(sizes):
                if fn.size1_in(i) * fn.size2_in(i) != n:
                    raise ConfigError(
                        f"model {self.name!r}: {fn.name()} input {fn.name_in(i)} has size "
                        f"{fn.size1_in(i) * fn.size2_in(i)}, the model declares {n}"
                    )
            if fn.size1_out(0) * fn.size2_out(0) != n_out:
                raise ConfigError(f"model {self.name!r}: {fn.name()} returns size {fn.size1_out(0)}, expected {n_out}")
        if self.p.shape != (len(self.params),):
            raise ConfigError(f"model {self.name!r}: p has shape {self.p.shape}, expected ({len(self.params)},)")

    # numeric evaluation -----------------------------------------------------
    def rhs(self, x, u, d, p=None) -> np.ndarray:
        """``f`` evaluated numerically, shape (n_x,)."""
        p = self.p if p is None else p
        return np.asarray(self.f(x, u, d, p)).reshape(-1)

    def output(self, x, u, d, p=None) -> np.ndarray:
        """``h`` evaluated numerically, shape (n_y,)."""
        p = self.p if p is None else p
        return np.asarray(self.h(x, u, d, p)).reshape(-1)
