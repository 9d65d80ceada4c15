"""Feedback design: margins against a closed form and python-control, the PI + lag fit, the LQG."""

import control
import numpy as np
import pytest

from tmscal.calibrate.feedback import LQGWeights, PILag, design_feedback, fit_pi_lag, margins, response
from tmscal.models.linearise import LinearModel


def test_margins_of_a_textbook_loop():
    """L = 1 / (s (s+1) (s+2)): phase crossover at √2 with |L| = 1/6; |L(jω)| = 1 at ω = 0.4457."""
    L = control.ss(control.tf(1, [1, 3, 2, 0]))
    m = margins(lambda w: response(L, w))
    assert m.gain == pytest.approx(6.0, rel=1e-9) and m.w_phase_crossover == pytest.approx(np.sqrt(2), rel=1e-9)
    wc = m.w_gain_crossover
    assert wc * np.sqrt(wc**2 + 1) * np.sqrt(wc**2 + 4) == pytest.approx(1.0, rel=1e-9)
    assert m.phase == pytest.approx(180 - 90 - np.degrees(np.arctan(wc) + np.arctan(wc / 2)), abs=1e-7)
    gm, pm, wpc, wgc = control.margin(L)
    assert (m.gain, m.phase) == pytest.approx((gm, pm), rel=1e-9)


def test_fit_recovers_an_exact_pi_lag():
    true = PILag(kp=0.04, ki=0.002, a=8.0, b=25.0)
    fit = fit_pi_lag(true.response, (0.005, 0.5))
    assert fit.status == "ok" and fit.max_db_error < 1e-6 and fit.max_deg_error < 1e-6
    c = fit.controller
    assert (c.kp, c.ki, c.a, c.b) == pytest.approx((0.04, 0.002, 8.0, 25.0), rel=1e-5)


def _lag_pair():
    """A fast valve lag feeding a slow thermal mass: T1 = 5 s, T2 = 60 s, gain 40 K per unit."""
    A = np.array([[-1 / 5.0, 0.0], [1 / 60.0, -1 / 60.0]])
    B = np.array([[40 / 5.0], [0.0]])
    C = np.array([[0.0, 1.0]])
    z = np.zeros
    return LinearModel(A, B, z((2, 0)), C, z((1, 1)), z((1, 0)), z(2), z(1), z(0), z(1), z(2))


def test_lqg_design_fit_and_margins_agree_with_python_control():
    d = design_feedback(_lag_pair(), [0], ["valve"], 0, [1.0], LQGWeights(integral=0.001, input=1000.0))
    comp = d.compensator
    # integral action: one compensator pole at the origin; the closed loop is stable
    assert np.min(np.abs(np.linalg.eigvals(comp.A))) < 1e-12
    cl = control.feedback(d.loop("lqg"), 1)
    assert np.all(np.real(cl.poles()) < 0)
    fit = d.fits[0]
    assert fit.max_db_error < 1.0 and fit.max_deg_error < 5.0
    lo, hi = fit.band
    assert lo < d.margins_lqg.w_gain_crossover < hi
    for ours, theirs in ((d.margins_lqg, d.margins_control["lqg"]), (d.margins_pilag, d.margins_control["pilag"])):
        assert ours.phase == pytest.approx(theirs["phase_deg"], rel=1e-6)
        assert ours.w_gain_crossover == pytest.approx(theirs["w_gain_crossover"], rel=1e-6)
    assert d.margins_lqg.gain == pytest.approx(d.margins_control["lqg"]["gain"], rel=1e-6)
