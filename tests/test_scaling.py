"""Z-score, eq. (3.3), and explicit per-channel rescales, against hand-computed values."""

import json

import numpy as np
import pytest

from tmscal.errors import ArtifactError, ConfigError, UnitError
from tmscal.signals.scaling import ChannelRescale, ZScore, rescale_columns


def test_zscore_fits_mean_and_population_std_on_training_data_only():
    train = np.array([[1.0, 10.0], [3.0, 10.0], [5.0, 10.0]])
    z = ZScore().fit(train)
    np.testing.assert_allclose(z.mean_, [3.0, 10.0])
    # sigma of 1, 3, 5 is sqrt(8/3); the constant column keeps scale 1 (only centred).
    np.testing.assert_allclose(z.scale_, [np.sqrt(8.0 / 3.0), 1.0])
    test = np.array([[5.0, 12.0], [3.0, 10.0]])
    np.testing.assert_allclose(z.transform(test), [[2.0 / np.sqrt(8.0 / 3.0), 2.0], [0.0, 0.0]])
    np.testing.assert_allclose(z.inverse_transform(z.transform(test)), test)
    np.testing.assert_allclose(z.fit_transform(train).mean(axis=0), [0.0, 0.0], atol=1e-15)


def test_zscore_rates_scale_without_offset():
    z = ZScore().fit(np.array([[0.0], [4.0]]))  # mean 2, sigma 2
    np.testing.assert_allclose(z.transform([[4.0]]), [[1.0]])
    np.testing.assert_allclose(z.transform_rate([[3.0]]), [[1.5]])
    np.testing.assert_allclose(z.inverse_transform_rate([[1.5]]), [[3.0]])


def test_zscore_round_trips_through_json_and_rejects_malformed_parameters():
    z = ZScore().fit(np.random.default_rng(0).normal(size=(50, 3)) * [1.0, 10.0, 0.1])
    back = ZScore.from_dict(json.loads(json.dumps(z.to_dict())))
    x = np.ones((2, 3))
    np.testing.assert_array_equal(back.transform(x), z.transform(x))
    with pytest.raises(ArtifactError, match="scale"):
        ZScore.from_dict({"mean": [0.0], "scale": [0.0], "n_samples_seen": 1})
    with pytest.raises(ArtifactError, match="mean"):
        ZScore.from_dict({"scale": [1.0], "n_samples_seen": 1})


def test_zscore_refuses_nan_and_a_wrong_width():
    with pytest.raises(ValueError):
        ZScore().fit(np.array([[1.0], [np.nan]]))
    z = ZScore().fit(np.ones((3, 2)))
    with pytest.raises(ValueError):
        z.transform(np.ones((3, 3)))


def test_rescale_between_units_uses_the_allow_list():
    flow = ChannelRescale.between_units("m_bat", "l/s", "l/min")  # the thesis's rescale, x60
    assert (flow.factor, flow.offset, flow.unit) == (60.0, 0.0, "l/min")
    np.testing.assert_allclose(flow.apply([0.5, 0.0]), [30.0, 0.0])
    kelvin = ChannelRescale.between_units("T_bat", "degC", "K")
    np.testing.assert_allclose(kelvin.apply(20.0), 293.15)
    np.testing.assert_allclose(kelvin.invert(293.15), 20.0)
    np.testing.assert_allclose(kelvin.apply_rate(0.5), 0.5)  # K/s == degC/s
    np.testing.assert_allclose(ChannelRescale.between_units("T", "degF", "degC").apply(212.0), 100.0)
    np.testing.assert_allclose(ChannelRescale.between_units("dT", "degC", "K", difference=True).apply(10.0), 10.0)
    with pytest.raises(UnitError, match="unknown unit"):
        ChannelRescale.between_units("m", "gal/min", "l/min")
    with pytest.raises(UnitError, match="measures"):
        ChannelRescale.between_units("m", "l/s", "kg/s")


def test_rescale_columns_applies_stated_factors_per_channel_and_inverts():
    x = np.array([[3000.0, 0.5, 20.0], [1500.0, 0.25, 30.0]])
    names = ["n_pump", "m_bat", "T_bat"]
    rescales = [ChannelRescale("n_pump", 1e-3, unit="rpm/1000"), ChannelRescale.between_units("m_bat", "l/s", "l/min")]
    y = rescale_columns(x, names, rescales)
    np.testing.assert_allclose(y, [[3.0, 30.0, 20.0], [1.5, 15.0, 30.0]])
    np.testing.assert_allclose(rescale_columns(y, names, rescales, inverse=True), x)
    kelvin = [ChannelRescale.between_units("T_bat", "degC", "K")]
    np.testing.assert_allclose(rescale_columns(x, names, kelvin, rate=True), x)  # rates: no offset
    with pytest.raises(ConfigError, match="'T_out'"):
        rescale_columns(x, names, [ChannelRescale("T_out", 2.0)])
    with pytest.raises(ConfigError, match="twice"):
        rescale_columns(x, names, [ChannelRescale("T_bat", 2.0), ChannelRescale("T_bat", 3.0)])
    with pytest.raises(ConfigError, match="nonzero"):
        ChannelRescale("T_bat", 0.0)
