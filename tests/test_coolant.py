"""The 50 % glycol property fit against CoolProp, over −20..90 degC."""

import casadi as ca
import numpy as np
import pytest

pytest.importorskip("CoolProp")
from CoolProp.CoolProp import PropsSI  # noqa: E402

from tmscal.plants import coolant  # noqa: E402

T_TEST = np.r_[np.linspace(-20.0, 90.0, 23), -17.3, 3.7, 41.1, 88.8]


def test_density_and_heat_capacity_match_coolprop():
    rho, cp = coolant.coolprop_properties(T_TEST)
    assert np.max(np.abs(coolant.density(T_TEST) / rho - 1)) < 1e-9
    assert np.max(np.abs(coolant.heat_capacity(T_TEST) / cp - 1)) < 1e-9
    # the values themselves, so a wrong fluid or unit cannot pass: 50 % MEG at 30 degC
    assert coolant.density(30.0) == pytest.approx(1059.39, abs=0.01)
    assert coolant.heat_capacity(30.0) == pytest.approx(3363.55, abs=0.01)


def test_enthalpy_differences_match_coolprop():
    # CoolProp's incompressible enthalpy carries a pressure term proportional to P (about 13 J/kg
    # over this range at 1 bar); at 1 kPa it is below 0.2 J/kg, and H differences are the integral
    # of cp that `enthalpy` is.
    h_cp = np.array([PropsSI("H", "T", t + 273.15, "P", 1e3, coolant.FLUID) for t in T_TEST])
    ours = coolant.enthalpy(T_TEST)
    dh = h_cp - h_cp[0]
    assert np.max(np.abs((ours - ours[0]) - dh)) < 1e-6 * np.max(np.abs(dh))
    assert coolant.enthalpy(0.0) == 0.0
    assert coolant.enthalpy(90.0) - coolant.enthalpy(-20.0) == pytest.approx(371_369, rel=1e-5)


def test_stored_coefficients_are_the_fit():
    refit = coolant.fit()
    for name in ("density", "heat_capacity"):
        np.testing.assert_allclose(refit[name]["coefficients"], coolant.coefficients()[name], rtol=1e-9)


def test_casadi_symbols_give_the_same_numbers():
    T = ca.SX.sym("T")
    f = ca.Function("props", [T], [coolant.density(T), coolant.heat_capacity(T), coolant.enthalpy(T)])
    for t in (-15.0, 35.0, 70.0):
        rho, cp, h = (float(v) for v in f(t))
        assert rho == pytest.approx(coolant.density(t), rel=1e-14)
        assert cp == pytest.approx(coolant.heat_capacity(t), rel=1e-14)
        assert h == pytest.approx(coolant.enthalpy(t), rel=1e-14)
