"""The setpoint-step floor of the closed-loop proof against the closed form of a first-order lag."""

import numpy as np
import pytest

from tests._loops import T1, two_lag_loop
from tmscal.calibrate.proof import approach_ise


def _ise(a, c, T):
    """``∫_0^t* (a + c e^{-t/T})² dt`` up to the zero crossing ``t* = T ln(-c / a)``."""
    ts = T * np.log(-c / a)
    q = np.exp(-ts / T)
    return a**2 * ts + 2 * a * c * T * (1 - q) + c**2 * T / 2 * (1 - q**2)


@pytest.mark.parametrize("u, target, a, c", [
    # from y = 12 + 20 = 32 (valve 0.3, heater 1, w 5): valve to 1 -> y -> 60, target 50: e = -10 + 28 e^{-t/T1}
    ((1.0, 1.0), 50.0, -10.0, 28.0),
    # valve to 0 -> y -> 20, target 25 (downwards): e = y - 25 = -5 + 12 e^{-t/T1}
    ((0.0, 1.0), 25.0, -5.0, 12.0),
])
def test_approach_ise_matches_the_lag_in_closed_form(u, target, a, c):
    m = two_lag_loop()
    x0 = np.array([40 * 0.3, 10 * 1.0 + 2 * 5.0])
    t = np.arange(0.0, 60.0, 0.01)
    ise, arrival = approach_ise(m, x0, u, [5.0], 0, target, t)
    assert ise == pytest.approx(_ise(a, c, T1), rel=1e-4)
    assert arrival == pytest.approx(T1 * np.log(-c / a), abs=1e-4)  # the crossing interpolated between samples


def test_approach_ise_without_arrival_counts_the_whole_horizon():
    m = two_lag_loop()
    x0 = np.array([12.0, 20.0])
    t = np.linspace(0.0, 10.0, 1001)
    # valve to 1: y -> 60 but the target 70 is never reached; e = 10 + 28 e^{-t/T1} over 10 s
    expect = 100 * 10 + 2 * 10 * 28 * T1 * (1 - np.exp(-10 / T1)) + 28**2 * T1 / 2 * (1 - np.exp(-20 / T1))
    ise, arrival = approach_ise(m, x0, (1.0, 1.0), [5.0], 0, 70.0, t)
    assert ise == pytest.approx(expect, rel=1e-4) and arrival == np.inf
