"""What a controller is to the closed loop.

A controller sees what a real one would: the measured outputs, the measured disturbances, the
references and, when its preview is on, their values over its horizon (:class:`Observation`);
never the plant's insides, except a controller that declares it reads the plant's full state
(``needs_plant_state``, the oracle). Each step returns the input to apply and a
:class:`~tmscal.results.SolveResult`; a step whose result is not a success (or that raises) is
replaced by :meth:`Controller.fallback` and counted, and the loop goes on. After each step the
loop calls :meth:`Controller.applied` with the input the plant really got (after fallback and
saturation), so a controller can integrate its own actuator states from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.errors import ConfigError
from tmscal.models.protocol import Model
from tmscal.results import SolveResult


@dataclass(frozen=True)
class LoopSignals:
    """The names of what the loop exchanges with a controller, in the loop's order.

    Attributes
    ----------
    outputs : list of str
        The measured plant outputs, the order of :attr:`Observation.y`.
    inputs : list of str
        The plant inputs, the order of the input a controller returns.
    disturbances : list of str
        The measured disturbances, the order of :attr:`Observation.d`.
    references : list of str
        The outputs the references are for, the order of :attr:`Observation.r`.
    states : list of str
        The plant's states, the order of :attr:`Observation.x_plant`.
    u_lower, u_upper : ndarray, shape (n_u,)
        The plant's input bounds (the loop saturates to them).
    """

    outputs: list
    inputs: list
    disturbances: list
    references: list
    states: list
    u_lower: np.ndarray
    u_upper: np.ndarray

    @classmethod
    def of_plant(cls, plant: Model, references) -> "LoopSignals":
        lo, hi = plant.bounds("inputs")
        return cls(plant.output_names, plant.input_names, plant.disturbance_names, list(references),
                   plant.state_names, lo, hi)


@dataclass
class Observation:
    """What a controller sees at sample ``k``.

    Attributes
    ----------
    k : int
    t : float
        Time of the sample, s.
    y : ndarray, shape (n_y,)
        Measured outputs (with noise), in :attr:`LoopSignals.outputs` order.
    d : ndarray, shape (n_d,)
        Measured disturbances now.
    r : ndarray, shape (n_r,)
        References now.
    d_preview : ndarray, shape (H, n_d)
        Row ``j`` is the disturbance the controller expects at ``t + j·dt`` (row 0 is ``d``):
        the cycle's own values with preview on, ``d`` held without (after the cycle's end, the
        last sample held).
    r_preview : ndarray, shape (H, n_r)
        The same for the references.
    x_plant : ndarray or None, shape (n_x_plant,)
        The plant's true state; only for a controller with ``needs_plant_state``.
    """

    k: int
    t: float
    y: np.ndarray
    d: np.ndarray
    r: np.ndarray
    d_preview: np.ndarray
    r_preview: np.ndarray
    x_plant: np.ndarray | None = None


@dataclass
class ControlStep:
    """One controller step: the input ``u`` (n_u,) and how it was obtained."""

    u: np.ndarray
    result: SolveResult


class Controller:
    """Base class: subclasses implement :meth:`step` (and usually extend :meth:`reset`).

    Class attributes a subclass may set: ``name``; ``preview_steps`` (how many samples of
    preview it wants, row 0 included; 1 = now only); ``preview`` (whether it sees the cycle
    ahead or only the present held); ``needs_plant_state``. Attributes set by :meth:`reset`:
    ``model_``, ``dt_``, ``signals_``, ``u_last_`` (the last applied input, plant order).
    """

    name = "controller"
    preview = False
    preview_steps = 1
    needs_plant_state = False

    def reset(self, model: Model, dt: float, u0: np.ndarray, signals: LoopSignals) -> None:
        self.model_ = model
        self.dt_ = float(dt)
        self.signals_ = signals
        self.u_last_ = np.asarray(u0, dtype=float).copy()

    def start(self, obs: Observation) -> None:
        """Setup that needs the first observation (solver builds, first estimate); timed apart from the steps."""

    def step(self, obs: Observation) -> ControlStep:
        """The input for ``obs.t`` (plant input order)."""
        raise NotImplementedError

    def fallback(self, obs: Observation) -> np.ndarray:
        """The input when :meth:`step` failed: hold the last applied input."""
        return self.u_last_.copy()

    def applied(self, u: np.ndarray, obs: Observation) -> None:
        """Told the input the loop actually applied over ``[t_k, t_k+1)`` (after fallback and saturation)."""
        self.u_last_ = np.asarray(u, dtype=float).copy()

    def info(self) -> dict:
        """JSON-able facts about the controller's setup (solver options, horizon, ...), for the report."""
        return {"preview": bool(self.preview)}


def index_map(wanted, available, what: str, where: str) -> np.ndarray:
    """Positions of the names ``wanted`` in ``available``; :class:`ConfigError` naming the missing ones."""
    available = list(available)
    missing = [n for n in wanted if n not in available]
    if missing:
        raise ConfigError(f"{where}: {what} {missing} are not among {available}")
    return np.array([available.index(n) for n in wanted], dtype=int)
