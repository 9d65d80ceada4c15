"""Metrics against values computed by hand (the arithmetic is in the comments)."""

import numpy as np
import pytest

from tmscal import metrics as M

Y_TRUE = [1.0, 2.0, 3.0, 4.0]
Y_PRED = [1.0, 3.0, 3.0, 2.0]  # errors 0, 1, 0, -2; squares 0, 1, 0, 4


def test_rmse_by_hand():
    # sqrt((0 + 1 + 0 + 4) / 4) = sqrt(1.25)
    assert M.rmse(Y_TRUE, Y_PRED) == pytest.approx(np.sqrt(1.25), rel=1e-15)
    assert isinstance(M.rmse(Y_TRUE, Y_PRED), float)


def test_rmse_per_column():
    # column 2: errors 0, 0, 0, 2 -> sqrt(4 / 4) = 1
    y_true = np.column_stack([Y_TRUE, [2.0, 4.0, 6.0, 8.0]])
    y_pred = np.column_stack([Y_PRED, [2.0, 4.0, 6.0, 10.0]])
    out = M.rmse(y_true, y_pred)
    assert out.shape == (2,)
    np.testing.assert_allclose(out, [np.sqrt(1.25), 1.0], rtol=1e-15)


def test_nrmse_divides_by_the_reference_range():
    # ranges 4 - 1 = 3 and 8 - 2 = 6: sqrt(1.25) / 3 and 1 / 6
    y_true = np.column_stack([Y_TRUE, [2.0, 4.0, 6.0, 8.0]])
    y_pred = np.column_stack([Y_PRED, [2.0, 4.0, 6.0, 10.0]])
    np.testing.assert_allclose(M.nrmse(y_true, y_pred), [np.sqrt(1.25) / 3.0, 1.0 / 6.0], rtol=1e-15)
    with pytest.raises(ValueError, match="constant in channel 1"):
        M.nrmse(np.column_stack([Y_TRUE, np.ones(4)]), np.column_stack([Y_PRED, np.ones(4)]))


def test_smape_is_eq_3_6_in_percent():
    # terms |e| / ((|yhat| + |y|) / 2): 10 / 105, 0 / 200, and 0 / 0 counted as 0
    # 100 / 3 * (10 / 105) = 3.1746... %
    assert M.smape([100.0, 200.0, 0.0], [110.0, 200.0, 0.0]) == pytest.approx(100.0 / 3.0 * 10.0 / 105.0, rel=1e-14)
    # any prediction of a true zero is 1 / 0.5 = 2, i.e. 200 %: the thesis's 199.7 % flows
    assert M.smape([0.0, 0.0], [1.0, 3.0]) == pytest.approx(200.0, rel=1e-15)
    # symmetric in over- and under-estimates of the same pair
    assert M.smape([10.0], [12.0]) == pytest.approx(M.smape([12.0], [10.0]), rel=1e-15)


def test_smape_floor_bounds_the_denominator():
    # floor 2: terms 1 / max(0.5, 2) = 0.5 and 2 / max(11, 2) = 2 / 11
    # 100 * (0.5 + 2 / 11) / 2 = 34.0909... %
    assert M.smape([0.0, 10.0], [1.0, 12.0], floor=2.0) == pytest.approx(50.0 * (0.5 + 2.0 / 11.0), rel=1e-14)
    # without the floor the near-zero sample dominates: 100 * (2 + 2 / 11) / 2
    assert M.smape([0.0, 10.0], [1.0, 12.0]) == pytest.approx(50.0 * (2.0 + 2.0 / 11.0), rel=1e-14)
    # a floor below the values changes nothing: 2 / 11 = 18.18... %
    assert M.smape([10.0], [12.0], floor=2.0) == pytest.approx(100.0 * 2.0 / 11.0, rel=1e-14)


def test_smape_floor_per_channel():
    # channel 0 floor 2: 1 / 2 -> 50 %; channel 1 floor 0: 1 / 0.5 -> 200 %
    out = M.smape(np.zeros((1, 2)), np.ones((1, 2)), floor=[2.0, 0.0])
    np.testing.assert_allclose(out, [50.0, 200.0], rtol=1e-15)
    with pytest.raises(ValueError, match="floor"):
        M.smape(np.zeros((1, 2)), np.ones((1, 2)), floor=[1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="floor"):
        M.smape([1.0], [1.0], floor=-1.0)


def test_smape_for_unit_temperatures_in_kelvin():
    # 26.85 degC -> 300 K, 27.85 degC -> 301 K: 1 / 300.5 = 0.3328 % (in degC it would be 1 / 27.35 = 3.66 %)
    assert M.smape_for_unit([26.85], [27.85], "degC") == pytest.approx(100.0 / 300.5, rel=1e-12)
    assert M.smape_for_unit([300.0], [301.0], "K") == pytest.approx(100.0 / 300.5, rel=1e-12)
    # a temperature difference keeps its value: 1 / 2.5 = 40 %
    assert M.smape_for_unit([2.0], [3.0], "K", difference=True) == pytest.approx(40.0, rel=1e-14)


def test_smape_for_unit_flows_use_the_stated_floor():
    # closed valve 0 l/min vs 0.1 predicted: 0.1 / max(0.05, 0.5) = 20 %; open 20 vs 20: 0 -> mean 10 %
    assert M.smape_for_unit([0.0, 20.0], [0.1, 20.0], "l/min") == pytest.approx(10.0, rel=1e-12)
    # 0.001 l/s = 0.06 l/min against 0: 0.06 / 0.5 = 12 %
    assert M.smape_for_unit([0.0], [0.001], "l/s") == pytest.approx(12.0, rel=1e-12)
    # 0.005 kg/s against 0: 0.005 / 0.01 = 50 %
    assert M.smape_for_unit([0.0], [0.005], "kg/s") == pytest.approx(50.0, rel=1e-12)
    # an explicit floor overrides: 0.1 / 1 = 10 %
    assert M.smape_for_unit([0.0], [0.1], "l/min", floor=1.0) == pytest.approx(10.0, rel=1e-12)


def test_r2_by_hand():
    # mean 2.5, total sum of squares 2.25 + 0.25 + 0.25 + 2.25 = 5
    # Y_PRED: residual 5 -> 1 - 5 / 5 = 0; [1, 2, 3, 5]: residual 1 -> 0.8
    assert M.r2(Y_TRUE, Y_PRED) == pytest.approx(0.0, abs=1e-15)
    np.testing.assert_allclose(
        M.r2(np.column_stack([Y_TRUE, Y_TRUE]), np.column_stack([Y_PRED, [1.0, 2.0, 3.0, 5.0]])), [0.0, 0.8], atol=1e-15
    )
    with pytest.raises(ValueError, match="constant"):
        M.r2([1.0, 1.0], [1.0, 2.0])


T = [0.0, 1.0, 3.0, 4.0, 10.0]
Y = [0.0, 5.0, -1.0, 2.0, 9.0]


def test_time_outside_band_zero_order_hold():
    # band [0, 4]: sample 0 on the bound (inside), 1 above (holds t1 -> t2: 2 s), 2 below
    # (t2 -> t3: 1 s), 3 inside, 4 above but last (no weight): 3 s
    assert M.time_outside_band(T, Y, 0.0, 4.0) == pytest.approx(3.0, rel=1e-15)
    # a time-varying upper bound that admits sample 1: only sample 2's 1 s remains
    assert M.time_outside_band(T, Y, 0.0, [4.0, 6.0, 4.0, 4.0, 4.0]) == pytest.approx(1.0, rel=1e-15)
    # one-sided: only below -0.5 -> sample 2 -> 1 s
    assert M.time_outside_band(T, Y, -0.5, np.inf) == pytest.approx(1.0, rel=1e-15)


def test_time_outside_band_per_channel():
    # channel 1 is Y + 10 with band [10, 14]: the same 3 s; channel 0 with band [-10, 10]: 0 s
    y = np.column_stack([Y, np.add(Y, 10.0)])
    np.testing.assert_allclose(M.time_outside_band(T, y, [-10.0, 10.0], [10.0, 14.0]), [0.0, 3.0], rtol=1e-15)
    with pytest.raises(ValueError, match="broadcast"):
        M.time_outside_band(T, y, [0.0, 1.0, 2.0], 5.0)
    with pytest.raises(ValueError, match="strictly increasing"):
        M.time_outside_band([0.0, 1.0, 1.0, 2.0, 3.0], Y, 0.0, 4.0)


def test_max_minus_min_in_window_by_hand():
    t = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    y = [0.0, 3.0, 1.0, 1.0, 5.0, 4.0]
    # window 2 s holds 3 samples: ranges [0,3,1] 3, [3,1,1] 2, [1,1,5] 4, [1,5,4] 4, [5,4] 1, [4] 0
    assert M.max_minus_min_in_window(t, y, 2.0) == pytest.approx(4.0)
    # window 0.5 s holds one sample: 0; window longer than the record: the range 5 - 0
    assert M.max_minus_min_in_window(t, y, 0.5) == pytest.approx(0.0)
    assert M.max_minus_min_in_window(t, y, 100.0) == pytest.approx(5.0)
    with pytest.raises(ValueError, match="window_s"):
        M.max_minus_min_in_window(t, y, 0.0)


def test_max_minus_min_in_window_uneven_sampling_closed_window():
    t = [0.0, 0.5, 3.0, 3.2]
    y = [0.0, 2.0, 10.0, 9.0]
    # 1 s: [0, 0.5] -> 2, [0.5] -> 0, [3, 3.2] -> 1: 2
    assert M.max_minus_min_in_window(t, y, 1.0) == pytest.approx(2.0)
    # 2.5 s: the window [0.5, 3.0] includes its end sample: 10 - 2 = 8
    assert M.max_minus_min_in_window(t, y, 2.5) == pytest.approx(8.0)


def test_max_minus_min_in_window_matches_brute_force():
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.2, 1.8, 300))
    y = np.cumsum(rng.normal(size=(300, 2)), axis=0)
    brute = [max(np.ptp(y[(t >= s) & (t <= s + 17.0), c]) for s in t) for c in range(2)]
    np.testing.assert_allclose(M.max_minus_min_in_window(t, y, 17.0), brute, rtol=1e-15)


def test_actuator_energy_by_hand():
    t, u = [0.0, 1.0, 3.0], [2.0, -1.0, 5.0]
    # squared: 2² · 1 s + (-1)² · 2 s = 6 (the last sample holds for no time)
    assert M.actuator_energy(t, u) == pytest.approx(6.0, rel=1e-15)
    # absolute: 2 · 1 + 1 · 2 = 4
    assert M.actuator_energy(t, u, kind="absolute") == pytest.approx(4.0, rel=1e-15)
    np.testing.assert_allclose(M.actuator_energy(t, np.column_stack([u, np.multiply(u, 2.0)])), [6.0, 24.0])
    with pytest.raises(ValueError, match="kind"):
        M.actuator_energy(t, u, kind="cubic")


def test_energy_kj_by_hand():
    t = [0.0, 10.0, 20.0]
    # 1 kW · 10 s + 2 kW · 10 s = 30 kJ, given in W or kW
    assert M.energy_kj(t, [1000.0, 2000.0, 500.0], unit="W") == pytest.approx(30.0, rel=1e-15)
    assert M.energy_kj(t, [1.0, 2.0, 0.5]) == pytest.approx(30.0, rel=1e-15)
    # regeneration counts negative: 1 · 10 - 2 · 10 = -10 kJ
    assert M.energy_kj(t, [1.0, -2.0, 0.0]) == pytest.approx(-10.0, rel=1e-15)
    with pytest.raises(ValueError, match="power unit"):
        M.energy_kj(t, [1.0, 2.0, 3.0], unit="A")


def test_total_variation_by_hand():
    # |2 - 0| + |1 - 2| + |4 - 1| = 6; second column doubled: 12
    u = [0.0, 2.0, 1.0, 4.0]
    assert M.total_variation(u) == pytest.approx(6.0)
    np.testing.assert_allclose(M.total_variation(np.column_stack([u, np.multiply(u, 2.0)])), [6.0, 12.0])
    assert M.total_variation([3.0]) == 0.0


BAD = np.array([[1.0, 2.0], [3.0, 4.0], [5.0, np.nan], [7.0, 8.0]])
GOOD = np.arange(8.0).reshape(4, 2) + 1.0
T4 = [0.0, 1.0, 2.0, 3.0]


@pytest.mark.parametrize(
    "call",
    [
        lambda: M.rmse(GOOD, BAD),
        lambda: M.nrmse(GOOD, BAD),
        lambda: M.smape(GOOD, BAD),
        lambda: M.smape_for_unit(GOOD, BAD, "degC"),
        lambda: M.r2(GOOD, BAD),
        lambda: M.time_outside_band(T4, BAD, 0.0, 1.0),
        lambda: M.max_minus_min_in_window(T4, BAD, 1.0),
        lambda: M.actuator_energy(T4, BAD),
        lambda: M.energy_kj(T4, BAD),
        lambda: M.total_variation(BAD),
    ],
    ids=["rmse", "nrmse", "smape", "smape_for_unit", "r2", "band", "window", "energy", "energy_kj", "tv"],
)
def test_nan_is_a_clear_error(call):
    with pytest.raises(ValueError, match=r"contains NaN at sample 2, channel 1"):
        call()


def test_nan_in_reference_and_time_and_shape_errors():
    with pytest.raises(ValueError, match=r"y_true contains NaN at sample 0"):
        M.rmse([np.nan, 1.0], [1.0, 1.0])
    with pytest.raises(ValueError, match=r"t contains inf at sample 1"):
        M.actuator_energy([0.0, np.inf], [1.0, 2.0])
    with pytest.raises(ValueError, match=r"shape \(3,\) but y_pred has shape \(2,\)"):
        M.rmse([1.0, 2.0, 3.0], [1.0, 2.0])
    with pytest.raises(ValueError, match="no samples"):
        M.rmse([], [])
