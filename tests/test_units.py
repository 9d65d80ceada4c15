"""The unit allow-list: every conversion to the canonical unit against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from tmscal.data import units as U
from tmscal.errors import UnitError


@pytest.mark.parametrize(
    "value, unit, expected, canonical",
    [
        (20.0, "degC", 20.0, "degC"),
        (300.0, "K", 26.85, "degC"),
        (212.0, "degF", 100.0, "degC"),
        (-40.0, "degF", -40.0, "degC"),
        (12.0, "l/min", 12.0, "l/min"),
        (0.5, "l/s", 30.0, "l/min"),
        (3.0, "m3/h", 50.0, "l/min"),
        (0.25, "kg/s", 0.25, "kg/s"),
        (900.0, "kg/h", 0.25, "kg/s"),
        (1500.0, "W", 1.5, "kW"),
        (2.5, "kW", 2.5, "kW"),
        (3000.0, "rpm", 3000.0, "rpm"),
        (3000.0, "r/min", 3000.0, "rpm"),
        (2 * np.pi, "rad/s", 60.0, "rpm"),
        (101325.0, "Pa", 101.325, "kPa"),
        (2.0, "bar", 200.0, "kPa"),
        (1013.25, "mbar", 101.325, "kPa"),
        (7.5, "kPa", 7.5, "kPa"),
        (150.0, "N*m", 150.0, "N*m"),
        (10.0, "m/s", 36.0, "km/h"),
        (50.0, "km/h", 50.0, "km/h"),
        (13.8, "V", 13.8, "V"),
        (4.0, "A", 4.0, "A"),
        (1.5, "min", 90.0, "s"),
        (0.5, "h", 1800.0, "s"),
        (650.0, "W/m2", 650.0, "W/m2"),
        (-3.5, "W/m^2", -3.5, "W/m2"),
        (12.0, "W/m²", 12.0, "W/m2"),
        (0.65, "kW/m2", 650.0, "W/m2"),
        (1.2, "kW/m^2", 1200.0, "W/m2"),
        (-0.02, "kW/m²", -20.0, "W/m2"),
        (45.0, "%", 0.45, "1"),
        (0.3, "1", 0.3, "1"),
        (0.3, "-", 0.3, "1"),
    ],
)
def test_every_allowed_unit_converts_to_its_canonical_unit(value, unit, expected, canonical):
    out, unit_out = U.to_canonical(np.array([value]), unit)
    assert unit_out == canonical
    assert out.shape == (1,)
    assert out[0] == pytest.approx(expected, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("value, unit, expected", [(10.0, "K", 10.0), (9.0, "degF", 5.0), (3.0, "degC", 3.0)])
def test_temperature_differences_convert_without_the_offset(value, unit, expected):
    out, _ = U.to_canonical([value], unit, difference=True)
    assert out[0] == pytest.approx(expected, rel=1e-12)


def test_an_unknown_unit_lists_the_allowed_ones():
    with pytest.raises(UnitError) as err:
        U.lookup("degR")
    msg = str(err.value)
    assert "'degR'" in msg
    for symbol in ("degC", "K", "l/min", "kg/h", "kW", "rad/s", "mbar", "N*m", "km/h", "%"):
        assert symbol in msg


def test_a_unit_of_another_quantity_is_refused_naming_both():
    U.check_same_quantity("K", "degC")
    with pytest.raises(UnitError, match=r"'kW' measures power.*'degC' \(temperature\)"):
        U.check_same_quantity("kW", "degC")


def test_canonical_units_are_their_own_canonical_unit():
    for quantity, symbol in U.CANONICAL.items():
        assert U.quantity_of(symbol) == quantity
        assert U.canonical_unit(symbol) == symbol
