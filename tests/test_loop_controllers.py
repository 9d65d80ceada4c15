"""The new controller (feedforward + PI + lag) and the baseline (41) on the two-lag loop."""

import numpy as np
import pytest

from tests._loops import B, C, K, two_lag_loop
from tmscal.calibrate.feedback import LQGWeights, PILag, design_feedback
from tmscal.closedloop import Cycle, run_closed_loop
from tmscal.control.base import LoopSignals, Observation
from tmscal.control.pilag import FeedforwardPILag, LoopDesign
from tmscal.control.split_range import SplitRangeLoop, SplitRangePI
from tmscal.models.linearise import linearise


def _cycle(sp, w, dt=1.0):
    t = np.arange(len(sp)) * dt
    return Cycle("steps", t, np.asarray(w, float).reshape(-1, 1), np.asarray(sp, float).reshape(-1, 1), ["y"])


def _pilag(model):
    lin = linearise(model, [20.0, 40.0], [0.5, 2.0], [10.0])
    return design_feedback(lin, [0], ["valve"], 0, [0.9], LQGWeights(integral=0.01, input=10.0)).fits[0].controller


def test_new_controller_tracks_steps_with_its_feedforward():
    m = two_lag_loop()
    sp = np.r_[np.full(200, 60.0), np.full(1000, 70.0)]
    w = np.r_[np.full(400, 10.0), np.full(800, 14.0)]
    loop = LoopDesign("y", "valve", "heater", 0, _pilag(m), heater_fixed=2.0, valve_limits=(0.05, 0.95), heater_limits=(0, 4))
    ctrl = FeedforwardPILag([loop], x_guess=[0.0, 0.0])
    x0 = [B * (60 - C * 2 - K * 10) / B, C * 2 + K * 10]  # steady state at the first setpoint
    res = run_closed_loop(m, ctrl, _cycle(sp, w), x0, [(60 - 20 - 20) / 40, 2.0])
    y = res.y[:, 0]
    assert res.status == "ok" and res.tally.n_failed == 0
    assert np.max(np.abs(y[:200] - 60)) < 1e-6  # started at the trimmed steady state: nothing moves
    assert abs(y[399] - 70) < 0.05 and abs(y[-1] - 70) < 0.05
    # the valve's feedforward after the disturbance step is the trimmed one: (70 - 2C - 14K) / B
    assert np.mean(res.u[-50:, 0]) == pytest.approx((70 - 2 * C - 14 * K) / B, abs=2e-3)
    np.testing.assert_array_equal(res.u[:, 1], 2.0)  # heater out of feedback


def test_new_controller_anti_windup_and_heater_in_feedback():
    m = two_lag_loop()
    sp = np.r_[np.full(300, 120.0), np.full(300, 60.0)]  # 120 is out of reach with the valve alone
    loop = LoopDesign("y", "valve", "heater", 0, _pilag(m), heater_fixed=2.0, valve_limits=(0.05, 0.95), heater_limits=(0, 4))
    res = run_closed_loop(m, FeedforwardPILag([loop], x_guess=[0.0, 0.0]), _cycle(sp, np.full(600, 10.0)), [20.0, 40.0], [0.5, 2.0])
    assert np.all(res.u[:300, 0] == 0.95)
    t_back = np.flatnonzero(np.abs(res.y[300:, 0] - 60) < 0.5)[0]
    assert t_back < 60  # the integrator did not wind up while saturated
    heater_fb = LoopDesign("y", "valve", "heater", 0, _pilag(m), heater_pilag=PILag(0.2, 0.01, 1.0, 1.0), heater_fixed=2.0,
                           valve_limits=(0.05, 0.95), heater_limits=(0, 4))
    res2 = run_closed_loop(m, FeedforwardPILag([heater_fb], x_guess=[0.0, 0.0]), _cycle(sp, np.full(600, 10.0)), [20.0, 40.0], [0.5, 2.0])
    assert np.max(res2.u[:300, 1]) == 4.0 and res2.y[299, 0] > res.y[299, 0]  # the heater helps the unreachable step


def test_split_range_baseline_by_hand_and_closed_loop():
    m = two_lag_loop()
    lp = SplitRangeLoop("y", "valve", "heater", 0, kp=0.1, ki=0.01, valve_limits=(0.05, 0.95), heater_limits=(0.0, 4.0))
    ctrl = SplitRangePI([lp])
    ctrl.reset(m, 1.0, np.array([0.95, 0.0]), LoopSignals.of_plant(m, ["y"]))  # bumpless start: integral 0

    def obs(k, y):
        return Observation(k, float(k), np.array([y]), np.array([10.0]), np.array([60.0]), np.array([[10.0]]), np.array([[60.0]]))

    u = ctrl.step(obs(0, 58.0)).u  # e = 2: u = 0.2 -> heating
    np.testing.assert_allclose(u, [0.95, 0.8])
    ctrl.applied(u, obs(0, 58.0))
    u = ctrl.step(obs(1, 66.0)).u  # I = 0.02; u = -0.6 + 0.02
    np.testing.assert_allclose(u, [0.95 - 0.58 * 0.9, 0.0])
    sp = np.full(1500, 60.0)
    res = run_closed_loop(m, SplitRangePI([lp]), _cycle(sp, np.full(1500, 10.0)), [20.0, 20.0], [0.95, 0.0])
    assert abs(res.y[-1, 0] - 60) < 0.1
