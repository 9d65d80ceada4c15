"""Derivatives per case: hand-computed central differences, pysindy's methods, case boundaries."""

import numpy as np
import pysindy as ps
import pytest

from tmscal.errors import ConfigError
from tmscal.signals.derivatives import differentiate, differentiate_cases

ALL_METHODS = [
    ("central", {}),
    ("smoothed_fd", {"window_length": 5, "polyorder": 2}),
    ("spline", {"s": 0.0}),
    ("spectral", {}),
]


def test_central_difference_is_eq_3_4_inside_with_second_order_ends():
    t = np.arange(5.0)
    x = t**3  # 0, 1, 8, 27, 64
    # inside (x[i+1] - x[i-1]) / 2: 4, 13, 28; ends (-3*0 + 4*1 - 8)/2 = -2 and (3*64 - 4*27 + 8)/2 = 46.
    np.testing.assert_allclose(differentiate(x, t, "central"), [-2.0, 4.0, 13.0, 28.0, 46.0], atol=1e-12)
    np.testing.assert_allclose(differentiate(x, 0.5 * t, "central"), 2 * np.array([-2.0, 4.0, 13.0, 28.0, 46.0]))


def test_central_difference_on_a_nonuniform_grid_is_exact_for_a_quadratic():
    t = np.array([0.0, 1.0, 3.0, 4.0])
    np.testing.assert_allclose(differentiate(t**2, t, "central"), 2 * t, atol=1e-12)


@pytest.mark.parametrize("method,options", ALL_METHODS)
def test_no_derivative_crosses_a_case_boundary(method, options):
    # Two lines with slopes +1 and -2, each its own case; per case, every method is exact on a line.
    # A derivative across the boundary would see the jump from 5 to 100.
    t = np.r_[np.arange(6.0), np.arange(6.0)]
    x = np.c_[np.r_[np.arange(6.0), 100.0 - 2.0 * np.arange(6.0)], np.r_[np.zeros(6), np.ones(6)]]
    dx = differentiate_cases(x, t, [slice(0, 6), slice(6, 12)], method, **options)
    np.testing.assert_allclose(dx[:, 0], np.r_[np.ones(6), -2.0 * np.ones(6)], atol=1e-9)
    np.testing.assert_allclose(dx[:, 1], 0.0, atol=1e-9)


def test_spline_on_a_noisy_sine_is_close_to_the_cosine():
    rng = np.random.default_rng(0)
    t = np.arange(0.0, 10.0, 0.01)
    sigma = 0.01
    x = np.sin(t) + sigma * rng.normal(size=t.size)
    dx = differentiate(x, t, "spline", s=t.size * sigma**2)
    inner = slice(50, -50)
    rms = np.sqrt(np.mean((dx[inner] - np.cos(t[inner])) ** 2))
    assert rms < 0.02, rms
    central_rms = np.sqrt(np.mean((differentiate(x, t, "central")[inner] - np.cos(t[inner])) ** 2))
    assert central_rms > 0.5  # noise / dt: why the thesis needed the spline


def test_spline_equals_pysindy_sindy_derivative_and_takes_one_s_per_column():
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0.0, 5.0, 200))
    x = np.c_[np.sin(t), np.exp(-t)] + 0.01 * rng.normal(size=(200, 2))
    ref = ps.SINDyDerivative(kind="spline", s=0.02)._differentiate(x, t)
    dx, xs = differentiate(x, t, "spline", return_smoothed=True, s=0.02)
    np.testing.assert_allclose(dx, ref, rtol=1e-12, atol=1e-12)
    assert np.sum((xs - x) ** 2, axis=0) == pytest.approx([0.02, 0.02], rel=1e-3)  # s bounds the residual
    per_col = differentiate(x, t, "spline", s=[0.02, 0.0])
    np.testing.assert_allclose(per_col[:, 0], ref[:, 0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(per_col[:, 1], differentiate(x[:, 1], t, "spline", s=0.0), atol=1e-12)


def test_smoothed_fd_and_central_equal_pysindy():
    rng = np.random.default_rng(2)
    t = np.arange(0.0, 3.0, 0.01)
    x = np.c_[np.sin(3 * t), t**2] + 0.001 * rng.normal(size=(t.size, 2))
    sfd = ps.SmoothedFiniteDifference(smoother_kws={"window_length": 11, "polyorder": 3})._differentiate(x, t)
    np.testing.assert_allclose(differentiate(x, t, "smoothed_fd"), sfd, rtol=0, atol=1e-9)
    np.testing.assert_allclose(differentiate(x, t, "central"), ps.FiniteDifference()._differentiate(x, t), atol=1e-9)


@pytest.mark.parametrize("n", [64, 65])
def test_spectral_without_detrend_equals_pysindy_and_is_exact_on_a_periodic_sine(n):
    t = np.arange(n) * (2 * np.pi / n)
    x = np.c_[np.sin(3 * t), np.cos(t) + 0.1 * np.sin(5 * t)]
    dx = differentiate(x, t, "spectral", detrend=False)
    np.testing.assert_allclose(dx, ps.SpectralDerivative()._differentiate(x, t), atol=1e-10)
    np.testing.assert_allclose(dx, np.c_[3 * np.cos(3 * t), -np.sin(t) + 0.5 * np.cos(5 * t)], atol=1e-9)


def test_spectral_detrend_removes_the_wrap_around_jump():
    t = np.arange(0.0, 10.0, 0.05)
    x = 0.3 * t + np.sin(2 * np.pi * t / 10.0)  # a trend: the periodic extension jumps by 3
    truth = 0.3 + (2 * np.pi / 10.0) * np.cos(2 * np.pi * t / 10.0)
    raw = differentiate(x, t, "spectral", detrend=False)
    detrended = differentiate(x, t, "spectral")
    # Without detrending the jump rings through the whole case; with it, only a kink is left at the ends.
    assert np.abs(raw - truth).max() > 10.0 and np.abs(raw - truth)[20:-20].max() > 1.0
    assert np.abs(detrended - truth).max() < 0.5 and np.abs(detrended - truth)[20:-20].max() < 0.02


def test_one_dimensional_input_and_smoothed_output_shapes():
    t = np.arange(10.0)
    dx, xs = differentiate(2.0 * t, t, "central", return_smoothed=True)
    assert dx.shape == xs.shape == (10,)
    np.testing.assert_allclose(dx, 2.0)
    np.testing.assert_array_equal(xs, 2.0 * t)


def test_bad_requests_are_refused_with_the_case_named():
    t = np.arange(10.0)
    x = np.zeros(10)
    with pytest.raises(ConfigError, match="not one of"):
        differentiate(x, t, "fourier")
    with pytest.raises(ConfigError, match="no option window"):
        differentiate(x, t, "central", window=3)
    with pytest.raises(ConfigError, match="s .* is required"):
        differentiate(x, t, "spline")
    with pytest.raises(ValueError, match="strictly increasing"):
        differentiate(x, t[::-1], "central")
    with pytest.raises(ValueError, match="uniform"):
        differentiate(x, t**2, "spectral")
    with pytest.raises(ConfigError, match=r"case 1 \(rows 12-15\).*longer than the case"):
        differentiate_cases(np.zeros(16), np.r_[np.arange(12.0), t[:4]], [slice(0, 12), slice(12, 16)], "smoothed_fd")
    with pytest.raises(ValueError, match="sample 3"):
        differentiate(np.r_[0.0, 1.0, 2.0, np.inf], np.arange(4.0))
