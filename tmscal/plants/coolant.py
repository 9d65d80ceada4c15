"""Properties of the coolant, 50 % monoethylene glycol in water, as polynomials in °C.

CoolProp (``INCOMP::MEG[0.5]``) cannot be traced into a CasADi function, so its density and
specific heat capacity were fitted once over :data:`T_RANGE` to cubic polynomials (CoolProp's
incompressible-fluid model of MEG is itself a polynomial in temperature at fixed
concentration, so the fit is exact to rounding). The coefficients live in
``tmscal/plants/data/meg50.json``; ``python -m tmscal.plants.coolant`` refits and rewrites it.

Every function takes a float, a numpy array or a CasADi symbol.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

FLUID = "INCOMP::MEG[0.5]"
T_RANGE = (-20.0, 90.0)
"""Fitted range, degC."""
DEGREE = 3
P_FIT = 3e5
"""Pressure of the fit, Pa (the incompressible model does not depend on it)."""
DATA = Path(__file__).with_name("data") / "meg50.json"


@lru_cache(maxsize=1)
def coefficients() -> dict[str, tuple[float, ...]]:
    """The stored fit: ``{"density": (c0, c1, ...), "heat_capacity": (...)}``, ascending powers of T in degC."""
    data = json.loads(DATA.read_text())
    return {k: tuple(float(c) for c in data[k]["coefficients"]) for k in ("density", "heat_capacity")}


def _horner(coef, T):
    out = coef[-1]
    for c in reversed(coef[:-1]):
        out = out * T + c
    return out


def density(T):
    """Density, kg/m³, at temperature ``T`` (degC)."""
    return _horner(coefficients()["density"], T)


def heat_capacity(T):
    """Specific isobaric heat capacity, J/(kg K), at ``T`` (degC)."""
    return _horner(coefficients()["heat_capacity"], T)


def enthalpy(T):
    """Specific enthalpy, J/kg, relative to 0 degC: the exact integral of :func:`heat_capacity`."""
    c = coefficients()["heat_capacity"]
    return _horner((0.0, *(ci / (i + 1) for i, ci in enumerate(c))), T)


def coolprop_properties(T) -> tuple[np.ndarray, np.ndarray]:
    """CoolProp's density (kg/m³) and heat capacity (J/(kg K)) at ``T`` (degC), shape (n,) each."""
    from CoolProp.CoolProp import PropsSI

    T = np.atleast_1d(np.asarray(T, dtype=float)) + 273.15
    rho = np.array([PropsSI("D", "T", t, "P", P_FIT, FLUID) for t in T])
    cp = np.array([PropsSI("C", "T", t, "P", P_FIT, FLUID) for t in T])
    return rho, cp


def fit(n_points: int = 111) -> dict:
    """Fit both properties to degree-:data:`DEGREE` polynomials over :data:`T_RANGE` (needs CoolProp)."""
    T = np.linspace(*T_RANGE, n_points)
    rho, cp = coolprop_properties(T)
    out = {"fluid": FLUID, "T_range_degC": list(T_RANGE), "variable": "T in degC", "order": "ascending powers"}
    for name, values, unit in (("density", rho, "kg/m3"), ("heat_capacity", cp, "J/(kg*K)")):
        coef = np.polynomial.polynomial.polyfit(T, values, DEGREE)
        fitted = np.polynomial.polynomial.polyval(T, coef)
        out[name] = {"unit": unit, "coefficients": coef.tolist(), "max_rel_error": float(np.max(np.abs(fitted / values - 1)))}
    return out


if __name__ == "__main__":
    from tmscal.data.atomic import write_json

    write_json(DATA, fit())
    print(f"wrote {DATA}")
