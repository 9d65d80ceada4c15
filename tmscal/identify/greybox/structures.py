"""Grey-box structures fitted whole on output error: one exchanger against a constant-temperature side.

``steam_exchanger``: the exchanger structure (2), (4) for a liquid heated by condensing steam at
a constant (unknown) temperature ``T_s``: the outlet ``T`` of a lumped liquid volume::

    m·dT/dt = W·(T_in − T) + (hA·W^0.8 + kA)·LMTD(T_s − T_in, T_s − T)

with the liquid flow ``W`` the input, the condensing film far stronger than the liquid's (so
``UA/C`` is the liquid film's ``hA·W^0.8 + kA``, C absorbed as (17) allows), the inlet
temperature ``T_in`` and the steam temperature ``T_s`` parameters. ``first_order``: the linear
output-error baseline ``dT/dt = −a·T + b·W + c``. Both are first order: neither has the zero
a non-minimum-phase response needs.
"""

from __future__ import annotations

import casadi as ca

from tmscal.models.protocol import Model, Signal, signals
from tmscal.plants import dyno as D

STRUCTURES = ("steam_exchanger", "first_order")
PARAMS = {
    "steam_exchanger": ("m", "hA", "kA", "T_s", "T_in"),
    "first_order": ("a", "b", "c"),
}


def structure_model(name: str, values: dict, *, state: str = "T", flow: str = "W", unit: str = "degC") -> Model:
    """The structure ``name`` with parameters ``values`` (by :data:`PARAMS` name)."""
    x, u, d = ca.SX.sym("x", 1), ca.SX.sym("u", 1), ca.SX.sym("d", 0)
    names = PARAMS[name]
    p = ca.SX.sym("p", len(names))
    P = dict(zip(names, (p[i] for i in range(len(names)))))
    T, W = x[0], u[0]
    if name == "steam_exchanger":
        H = D.film(P["hA"], P["kA"], W)
        xdot = (W * (P["T_in"] - T) + H * D.lmtd(P["T_s"] - P["T_in"], P["T_s"] - T)) / P["m"]
    elif name == "first_order":
        xdot = -P["a"] * T + P["b"] * W + P["c"]
    else:
        raise ValueError(f"unknown structure {name!r}; known: {STRUCTURES}")
    return Model.from_expressions(
        name, x=x, u=u, d=d, p=p, xdot=xdot, y=x,
        states=(Signal(state, unit, -50.0, 400.0),), inputs=(Signal(flow, "1"),), disturbances=(),
        outputs=(Signal(state, unit),), params=signals(list(names)), p_value=[values[k] for k in names],
    )
