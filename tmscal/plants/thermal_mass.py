"""The demo plant: a heated mass cooled by a valve-controlled coolant flow.

One state, the mass temperature ``T`` (degC)::

    C dT/dt = Q - V * k_max * (T - T_cool) - UA * (T - T_amb)

with valve opening ``V`` in [0, 1] (the input), heat load ``Q`` (kW), coolant inlet
temperature ``T_cool`` and ambient ``T_amb`` (degC) as measured disturbances, heat capacity
``C`` (kJ/K), the fully open valve's coolant capacity rate ``k_max`` (kW/K) and the loss
conductance ``UA`` (kW/K) as parameters.
"""

from __future__ import annotations

import casadi as ca

from tmscal.models.protocol import Model, Signal, signals

NOMINAL = {"C": 40.0, "k_max": 0.8, "UA": 0.02}


def thermal_mass_model(params: dict | None = None) -> Model:
    """The demo plant as a :class:`~tmscal.models.protocol.Model`."""
    p_val = {**NOMINAL, **(params or {})}
    x = ca.SX.sym("x", 1)
    u = ca.SX.sym("u", 1)
    d = ca.SX.sym("d", 3)
    p = ca.SX.sym("p", 3)
    T, V = x[0], u[0]
    Q, T_cool, T_amb = d[0], d[1], d[2]
    C, k_max, UA = p[0], p[1], p[2]
    xdot = (Q - V * k_max * (T - T_cool) - UA * (T - T_amb)) / C
    return Model.from_expressions(
        "thermal_mass",
        x=x, u=u, d=d, p=p, xdot=xdot, y=x,
        states=(Signal("T", "degC", -60.0, 250.0),),
        inputs=(Signal("V", "1", 0.0, 1.0),),
        disturbances=signals(["Q", "T_cool", "T_amb"], ["kW", "degC", "degC"]),
        outputs=(Signal("T", "degC"),),
        params=signals(["C", "k_max", "UA"], ["kJ/K", "kW/K", "kW/K"]),
        p_value=[p_val["C"], p_val["k_max"], p_val["UA"]],
    )
