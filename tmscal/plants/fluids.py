"""Specific heat capacity and density of the dyno's fluids, from property tables.

* ``"meg50"``: 50 % monoethylene glycol in water, CoolProp's ``INCOMP::MEG[0.5]`` through the
  fit of :mod:`tmscal.plants.coolant` (valid −20..90 degC);
* ``"water"``: liquid water at 2 bar, tabulated from CoolProp (``Water``, IAPWS-95) every 5 K
  over 0..100 degC in ``plants/data/water.json`` (``python -m tmscal.plants.fluids`` rewrites it);
* ``"engine_oil"``: unused engine oil, Incropera & DeWitt, *Fundamentals of Heat and Mass
  Transfer*, Table A.5 (273..430 K), reproduced in :data:`ENGINE_OIL`.

Tables are interpolated linearly; a temperature outside a table is an error, not an
extrapolation. Units: kJ/(kg K) and kg/m³, temperatures in degC.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import numpy as np

from tmscal.errors import ConfigError
from tmscal.plants import coolant

WATER_TABLE = Path(__file__).with_name("data") / "water.json"
ENGINE_OIL = {
    # T (K): (density kg/m3, cp kJ/(kg K)); Incropera & DeWitt, Table A.5, engine oil (unused)
    273: (899.1, 1.796), 280: (895.3, 1.827), 290: (890.0, 1.868), 300: (884.1, 1.909), 310: (877.9, 1.951),
    320: (871.8, 1.993), 330: (865.8, 2.035), 340: (859.9, 2.076), 350: (853.9, 2.118), 360: (847.8, 2.161),
    370: (841.8, 2.206), 380: (836.0, 2.250), 390: (830.6, 2.294), 400: (825.1, 2.337), 410: (818.9, 2.381),
    420: (812.1, 2.427), 430: (806.5, 2.471),
}
FLUIDS = ("meg50", "water", "engine_oil")


@lru_cache(maxsize=1)
def _water() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    data = json.loads(WATER_TABLE.read_text())
    return tuple(np.asarray(data[k], dtype=float) for k in ("T_degC", "density_kg_m3", "cp_kJ_kgK"))


def _table(fluid: str):
    if fluid == "water":
        return _water()
    if fluid == "engine_oil":
        T = np.array(sorted(ENGINE_OIL), dtype=float) - 273.15
        return T, np.array([ENGINE_OIL[k][0] for k in sorted(ENGINE_OIL)]), np.array([ENGINE_OIL[k][1] for k in sorted(ENGINE_OIL)])
    raise ConfigError(f"unknown fluid {fluid!r}; known: {', '.join(FLUIDS)}")


def _interp(fluid: str, T: float, column: int) -> float:
    if fluid == "meg50":
        lo, hi = coolant.T_RANGE
        if not lo <= T <= hi:
            raise ConfigError(f"fluid meg50: {T:g} degC is outside its fitted range {lo:g}..{hi:g} degC")
        return float(coolant.density(T) if column == 1 else coolant.heat_capacity(T) / 1000.0)
    table = _table(fluid)
    if not table[0][0] <= T <= table[0][-1]:
        raise ConfigError(f"fluid {fluid}: {T:g} degC is outside its table {table[0][0]:g}..{table[0][-1]:g} degC")
    return float(np.interp(T, table[0], table[column]))


def heat_capacity(fluid: str, T: float) -> float:
    """Specific isobaric heat capacity of ``fluid`` at ``T`` degC, kJ/(kg K)."""
    return _interp(fluid, float(T), 2)


def density(fluid: str, T: float) -> float:
    """Density of ``fluid`` at ``T`` degC, kg/m³."""
    return _interp(fluid, float(T), 1)


def tabulate_water() -> dict:
    """The water table from CoolProp (needs CoolProp)."""
    from CoolProp.CoolProp import PropsSI

    T = np.arange(0.0, 101.0, 5.0)
    T[0] = 0.01
    rho = [PropsSI("D", "T", t + 273.15, "P", 2e5, "Water") for t in T]
    cp = [PropsSI("C", "T", t + 273.15, "P", 2e5, "Water") / 1000.0 for t in T]
    return {"fluid": "Water (CoolProp, IAPWS-95) at 2 bar", "T_degC": T.tolist(), "density_kg_m3": rho, "cp_kJ_kgK": cp}


if __name__ == "__main__":
    from tmscal.data.atomic import write_json

    write_json(WATER_TABLE, tabulate_water())
    print(f"wrote {WATER_TABLE}")
