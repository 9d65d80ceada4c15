"""The explicit allow-list of TMS units, and conversion to each quantity's canonical unit.

No general unit registry: a unit is either in :data:`UNITS` or an error that lists the
allowed ones. Conversions are affine, ``canonical = scale * value + offset``; a channel
declared as a temperature *difference* converts with the scale alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.errors import UnitError


@dataclass(frozen=True)
class Unit:
    """One allowed unit: its quantity and the affine map to the canonical unit."""

    symbol: str
    quantity: str
    scale: float
    offset: float = 0.0


CANONICAL = {
    "temperature": "degC",
    "volume_flow": "l/min",
    "mass_flow": "kg/s",
    "power": "kW",
    "rotational_speed": "rpm",
    "pressure": "kPa",
    "torque": "N*m",
    "speed": "km/h",
    "voltage": "V",
    "current": "A",
    "time": "s",
    "heat_flux": "W/m2",
    "dimensionless": "1",
}

UNITS: dict[str, Unit] = {
    u.symbol: u
    for u in [
        Unit("degC", "temperature", 1.0),
        Unit("K", "temperature", 1.0, -273.15),
        Unit("degF", "temperature", 5.0 / 9.0, -32.0 * 5.0 / 9.0),
        Unit("l/min", "volume_flow", 1.0),
        Unit("l/s", "volume_flow", 60.0),
        Unit("m3/h", "volume_flow", 1000.0 / 60.0),
        Unit("kg/s", "mass_flow", 1.0),
        Unit("kg/h", "mass_flow", 1.0 / 3600.0),
        Unit("W", "power", 1e-3),
        Unit("kW", "power", 1.0),
        Unit("rpm", "rotational_speed", 1.0),
        Unit("r/min", "rotational_speed", 1.0),
        Unit("rad/s", "rotational_speed", 60.0 / (2.0 * np.pi)),
        Unit("Pa", "pressure", 1e-3),
        Unit("kPa", "pressure", 1.0),
        Unit("bar", "pressure", 100.0),
        Unit("mbar", "pressure", 0.1),
        Unit("N*m", "torque", 1.0),
        Unit("km/h", "speed", 1.0),
        Unit("m/s", "speed", 3.6),
        Unit("V", "voltage", 1.0),
        Unit("A", "current", 1.0),
        Unit("s", "time", 1.0),
        Unit("min", "time", 60.0),
        Unit("h", "time", 3600.0),
        Unit("W/m2", "heat_flux", 1.0),  # heat flux and irradiance
        Unit("W/m^2", "heat_flux", 1.0),
        Unit("W/m²", "heat_flux", 1.0),
        Unit("kW/m2", "heat_flux", 1000.0),
        Unit("kW/m^2", "heat_flux", 1000.0),
        Unit("kW/m²", "heat_flux", 1000.0),
        Unit("%", "dimensionless", 0.01),
        Unit("1", "dimensionless", 1.0),
        Unit("-", "dimensionless", 1.0),
    ]
}


def allowed_units() -> str:
    """The allow-list as one line per quantity, for error messages."""
    by_q: dict[str, list[str]] = {}
    for u in UNITS.values():
        by_q.setdefault(u.quantity, []).append(u.symbol)
    return "; ".join(f"{q}: {', '.join(s)}" for q, s in by_q.items())


def lookup(symbol: str) -> Unit:
    """The :class:`Unit` of ``symbol``; :class:`UnitError` listing the allowed units if unknown."""
    try:
        return UNITS[symbol.strip()]
    except (KeyError, AttributeError):
        raise UnitError(f"unknown unit {symbol!r}; allowed units are {allowed_units()}") from None


def quantity_of(symbol: str) -> str:
    """The quantity (``temperature``, ``power``, ...) a unit measures."""
    return lookup(symbol).quantity


def canonical_unit(symbol: str) -> str:
    """The canonical unit of the quantity ``symbol`` measures."""
    return CANONICAL[quantity_of(symbol)]


def check_same_quantity(source: str, target: str) -> None:
    """Raise :class:`UnitError` unless ``source`` and ``target`` measure the same quantity."""
    qs, qt = quantity_of(source), quantity_of(target)
    if qs != qt:
        raise UnitError(
            f"unit {source!r} measures {qs}, but the channel is declared in {target!r} ({qt}); "
            f"allowed {qt} units are {', '.join(u.symbol for u in UNITS.values() if u.quantity == qt)}"
        )


def to_canonical(values, symbol: str, *, difference: bool = False):
    """Convert ``values`` in ``symbol`` to the canonical unit of its quantity.

    Parameters
    ----------
    values : array_like, shape (n_samples,)
    symbol : str
        The unit of ``values``.
    difference : bool
        The values are temperature differences: convert without the offset.

    Returns
    -------
    converted : ndarray, shape (n_samples,)
    canonical : str
    """
    u = lookup(symbol)
    v = np.asarray(values, dtype=float)
    offset = 0.0 if difference else u.offset
    if u.scale != 1.0 or offset != 0.0:
        v = v * u.scale + offset
    return v, CANONICAL[u.quantity]
