"""What a controller is to the closed loop.

A controller sees measurements, measured disturbances, references and a model (never the
plant's insides). Each step returns the input to apply and a :class:`~tmscal.results.SolveResult`;
a step whose result is not a success (or that raises) is replaced by :meth:`Controller.fallback`
and counted, and the loop goes on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.models.protocol import Model
from tmscal.results import SolveResult


@dataclass
class ControlStep:
    """One controller step: the input ``u`` (n_u,) and how it was obtained."""

    u: np.ndarray
    result: SolveResult


class Controller:
    """Base class: subclasses implement :meth:`reset` and :meth:`step`.

    Attributes set by :meth:`reset`: ``model_``, ``dt_``, ``u_last_`` (the last applied input).
    """

    name = "controller"

    def reset(self, model: Model, dt: float, u0: np.ndarray) -> None:
        self.model_ = model
        self.dt_ = float(dt)
        self.u_last_ = np.asarray(u0, dtype=float).copy()

    def step(self, t: float, y: np.ndarray, d: np.ndarray, r: np.ndarray) -> ControlStep:
        """The input for time ``t`` from measurement ``y`` (n_y,), disturbances ``d`` (n_d,), references ``r`` (n_r,)."""
        raise NotImplementedError

    def fallback(self, t: float, y: np.ndarray, d: np.ndarray, r: np.ndarray) -> np.ndarray:
        """The input when :meth:`step` failed: hold the last applied input."""
        return self.u_last_.copy()

    def applied(self, u: np.ndarray) -> None:
        """Told the input the loop actually applied (after fallback and saturation)."""
        self.u_last_ = np.asarray(u, dtype=float).copy()
