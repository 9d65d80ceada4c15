"""Moving averages, eq. (3.2) forward and centred, against hand-computed values."""

import numpy as np
import pytest

from tmscal.signals.filters import moving_average, moving_average_cases


def test_forward_window_is_eq_3_2_truncated_at_the_end():
    # y[i] = (x[i] + x[i+1] + x[i+2]) / 3; the last two windows hold 2 and 1 samples.
    y = moving_average([1.0, 2.0, 3.0, 4.0, 10.0], 3, "forward")
    np.testing.assert_allclose(y, [2.0, 3.0, 17.0 / 3.0, 7.0, 10.0], rtol=0, atol=1e-12)


def test_centred_window_shrinks_symmetrically_at_both_ends():
    x = [1.0, 2.0, 3.0, 4.0, 10.0, 0.0]
    np.testing.assert_allclose(moving_average(x, 3, "centred"), [1.0, 2.0, 3.0, 17.0 / 3.0, 14.0 / 3.0, 0.0], atol=1e-12)
    # M = 5: half-widths 0, 1, 2, 2, 1, 0.
    np.testing.assert_allclose(moving_average(x, 5, "centred"), [1.0, 2.0, 4.0, 3.8, 14.0 / 3.0, 0.0], atol=1e-12)


def test_forward_window_leads_a_step_by_m_minus_one_samples_and_centred_does_not():
    x = np.r_[np.zeros(10), np.ones(10)]  # step at sample 10
    fwd = moving_average(x, 5, "forward")
    cen = moving_average(x, 5, "centred")
    assert np.flatnonzero(fwd > 0)[0] == 10 - 4
    np.testing.assert_allclose(fwd[6:10], [0.2, 0.4, 0.6, 0.8], atol=1e-12)
    np.testing.assert_allclose(cen[8:12], [0.2, 0.4, 0.6, 0.8], atol=1e-12)  # centred on the step


def test_columns_are_filtered_independently_and_window_one_is_identity():
    x = np.c_[[1.0, 2.0, 3.0, 4.0], [4.0, 0.0, 4.0, 0.0]]
    y = moving_average(x, 2)
    np.testing.assert_allclose(y, [[1.5, 2.0], [2.5, 2.0], [3.5, 2.0], [4.0, 0.0]], atol=1e-12)
    np.testing.assert_array_equal(moving_average(x, 1, "centred"), x)


def test_a_large_offset_keeps_its_digits():
    rng = np.random.default_rng(3)
    x = 1e6 + rng.normal(size=2000)
    ref = np.convolve(x - 1e6, np.ones(7) / 7, mode="valid") + 1e6
    np.testing.assert_allclose(moving_average(x, 7, "centred")[3:-3], ref, rtol=0, atol=1e-8)


@pytest.mark.parametrize("kind", ["forward", "centred"])
def test_cases_never_mix(kind):
    a, b = [1.0, 2.0, 3.0], [100.0, 200.0, 300.0]
    slices = [slice(0, 3), slice(3, 6)]
    y = moving_average_cases(np.r_[a, b], slices, 3, kind)
    np.testing.assert_allclose(y, np.r_[moving_average(a, 3, kind), moving_average(b, 3, kind)], atol=1e-12)
    expected = {"forward": [2.0, 2.5, 3.0, 200.0, 250.0, 300.0], "centred": [1.0, 2.0, 3.0, 100.0, 200.0, 300.0]}[kind]
    np.testing.assert_allclose(y, expected, atol=1e-12)


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="odd window"):
        moving_average([1.0, 2.0, 3.0], 2, "centred")
    with pytest.raises(ValueError, match="integer >= 1"):
        moving_average([1.0, 2.0], 0)
    with pytest.raises(ValueError, match="kind"):
        moving_average([1.0, 2.0], 2, "backward")
    with pytest.raises(ValueError, match="sample 1, column 0"):
        moving_average([1.0, np.nan, 2.0], 2)
    with pytest.raises(ValueError, match="starts at row 2"):
        moving_average_cases(np.arange(5.0), [slice(0, 2), slice(2, 5)][::-1], 2)
    with pytest.raises(ValueError, match="end at row 4"):
        moving_average_cases(np.arange(5.0), [slice(0, 2), slice(2, 4)], 2)
