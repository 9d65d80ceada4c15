"""Consistent radiator targets for the tracked vehicle's shared fan (the HETV MPC recipe's LT rule).

One fan cools both radiators, so an HT outlet target and an LT outlet target can only both hold
where the plant's steady state puts them: :func:`consistent_lt_target` is the LT radiator outlet
of the plant's steady state at given loads with the fan holding the HT outlet at its target and
each pump holding its circuit's inlet-outlet difference.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import fsolve

from tmscal.errors import SolverError
from tmscal.models.linearise import equilibrium
from tmscal.plants.hetv import initial_state


def consistent_lt_target(model, d, T_high_out: float = 95.0, io_high: float = 7.0, io_low: float = 12.0) -> float:
    """The LT radiator outlet (degC) where the fan holds ``T_high_out`` and the pumps the in-out targets.

    Parameters
    ----------
    model : Model
        The HETV plant (``tmscal.plants.hetv.hetv_model``), inputs ``fan``, ``pump_ht``, ``pump_lt``.
    d : array_like, shape (n_d,)
        The loads, e.g. a cycle's mean disturbances.
    T_high_out, io_high, io_low : float
        The HT outlet target (degC) and the inlet-minus-outlet targets (K) of the HT and LT radiators.
    """
    d = np.asarray(d, float)
    out = model.output_names

    def outputs(u):
        x = equilibrium(model, initial_state(model, d[0], u), np.arange(model.nx), u, d)
        return np.asarray(model.h(x, u, d, model.p)).ravel()

    def residual(v):
        y = outputs(np.asarray(v) * 1000.0)
        return [y[out.index("T_high_out")] - T_high_out,
                y[out.index("T_high_in")] - y[out.index("T_high_out")] - io_high,
                y[out.index("T_low_in")] - y[out.index("T_low_out")] - io_low]

    v, _, ok, msg = fsolve(residual, [2.0, 2.0, 1.5], epsfcn=1e-4, full_output=True)
    if ok != 1 or np.max(np.abs(residual(v))) > 1e-3:
        raise SolverError(f"consistent_lt_target: no steady state holds the targets ({msg})")
    return float(outputs(v * 1000.0)[out.index("T_low_out")])
