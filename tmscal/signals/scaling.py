"""Scaling of channels before identification: the z-score, eq. (3.3), and explicit rescales.

Two different things, kept apart:

- :class:`ZScore` is eq. (3.3), ``x_norm = (x - mu) / sigma``, an estimator fitted on the
  training cases only and then applied to validation and test data (fitting it on all data
  would leak the test set's statistics into the model).
- :class:`ChannelRescale` is an explicit, stated change of a channel's unit for the
  regression, ``x' = factor * x + offset``: the thesis rescaled flows from l/s to l/min
  (factor 60) because their small magnitudes made SINDy return straight lines (§3.1.3), and
  pump speeds are better regressed in rpm/1000. A rescale is either derived from two units of
  the allow-list (:meth:`ChannelRescale.between_units`) or a stated factor with the unit it
  yields; it is never guessed from magnitudes.

Time derivatives scale with the factor alone (the offset drops out): use the ``*_rate``
methods for ``dx/dt``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Mapping, Sequence

import numpy as np
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.utils.validation import check_array, check_is_fitted, validate_data

from tmscal.data import units as U
from tmscal.errors import ArtifactError, ConfigError


class ZScore(TransformerMixin, BaseEstimator):
    """Z-score normalisation, eq. (3.3): ``(x - mean_) / scale_`` per column.

    ``scale_`` is the population standard deviation (``ddof=0``, as eq. (3.3)'s sigma and
    scikit-learn's ``StandardScaler``). A constant column gets ``scale_ = 1`` (it is only
    centred), as in scikit-learn, so transforming never divides by zero.

    Attributes
    ----------
    mean_ : ndarray, shape (n_features,)
    scale_ : ndarray, shape (n_features,)
    n_features_in_ : int
    n_samples_seen_ : int
    """

    def fit(self, X, y=None):
        """Learn ``mean_`` and ``scale_`` from ``X``, shape (n_samples, n_features); returns self."""
        X = validate_data(self, X, dtype=float, ensure_all_finite=True)
        self.mean_ = X.mean(axis=0)
        std = X.std(axis=0)
        self.scale_ = np.where(std > 0.0, std, 1.0)
        self.n_samples_seen_ = X.shape[0]
        return self

    def transform(self, X):
        """``(X - mean_) / scale_``; X shape (n_samples, n_features)."""
        check_is_fitted(self)
        X = validate_data(self, X, dtype=float, reset=False, ensure_all_finite=True)
        return (X - self.mean_) / self.scale_

    def inverse_transform(self, X):
        """``X * scale_ + mean_``; X shape (n_samples, n_features)."""
        check_is_fitted(self)
        X = check_array(X, dtype=float)
        return X * self.scale_ + self.mean_

    def transform_rate(self, X_dot):
        """Time derivatives in normalised units: ``X_dot / scale_``."""
        check_is_fitted(self)
        return check_array(X_dot, dtype=float) / self.scale_

    def inverse_transform_rate(self, X_dot):
        """Time derivatives back in physical units: ``X_dot * scale_``."""
        check_is_fitted(self)
        return check_array(X_dot, dtype=float) * self.scale_

    def to_dict(self) -> dict:
        """The fitted parameters as plain JSON numbers."""
        check_is_fitted(self)
        return {"mean": self.mean_.tolist(), "scale": self.scale_.tolist(), "n_samples_seen": int(self.n_samples_seen_)}

    @classmethod
    def from_dict(cls, d: Mapping) -> "ZScore":
        """A fitted :class:`ZScore` from :meth:`to_dict` output; :class:`ArtifactError` if malformed."""
        try:
            mean = np.asarray(d["mean"], dtype=float)
            scale = np.asarray(d["scale"], dtype=float)
            n_seen = int(d["n_samples_seen"])
        except (KeyError, TypeError, ValueError) as e:
            raise ArtifactError(f"z-score parameters: {e}") from None
        if mean.ndim != 1 or mean.shape != scale.shape:
            raise ArtifactError(f"z-score parameters: mean {mean.shape} and scale {scale.shape} must be equal 1-D shapes")
        if not (np.isfinite(mean).all() and np.isfinite(scale).all() and (scale > 0).all()):
            raise ArtifactError("z-score parameters: mean must be finite and scale finite and positive")
        z = cls()
        z.mean_, z.scale_, z.n_samples_seen_, z.n_features_in_ = mean, scale, n_seen, len(mean)
        return z


@dataclass(frozen=True)
class ChannelRescale:
    """An explicit affine rescale of one channel: ``scaled = factor * value + offset``.

    Attributes
    ----------
    channel : str
    factor : float
        Nonzero.
    offset : float
    unit : str
        The unit of the scaled values, for reports (``"l/min"``, ``"K"``, ``"rpm/1000"``).
    """

    channel: str
    factor: float
    offset: float = 0.0
    unit: str = ""

    def __post_init__(self):
        if not np.isfinite(self.factor) or self.factor == 0.0 or not np.isfinite(self.offset):
            raise ConfigError(
                f"rescale of channel {self.channel!r}: factor must be finite and nonzero and offset finite, "
                f"got factor={self.factor}, offset={self.offset}"
            )

    @classmethod
    def between_units(cls, channel: str, source_unit: str, target_unit: str, *, difference: bool = False) -> "ChannelRescale":
        """The rescale from ``source_unit`` to ``target_unit``, two units of the allow-list.

        ``difference=True`` for a temperature difference (no offset). Raises
        :class:`tmscal.errors.UnitError` for an unknown unit or units of different quantities.
        """
        U.check_same_quantity(source_unit, target_unit)
        s, t = U.lookup(source_unit), U.lookup(target_unit)
        offset = 0.0 if difference else (s.offset - t.offset) / t.scale
        return cls(channel, s.scale / t.scale, offset, t.symbol)

    def apply(self, values):
        """Scaled values, ``factor * values + offset``."""
        return self.factor * np.asarray(values, dtype=float) + self.offset

    def invert(self, scaled):
        """Values back in the channel's unit."""
        return (np.asarray(scaled, dtype=float) - self.offset) / self.factor

    def apply_rate(self, rates):
        """Scaled time derivatives, ``factor * rates``."""
        return self.factor * np.asarray(rates, dtype=float)

    def invert_rate(self, scaled_rates):
        """Time derivatives back in the channel's unit per second."""
        return np.asarray(scaled_rates, dtype=float) / self.factor

    def to_dict(self) -> dict:
        return asdict(self)


def rescale_columns(
    x,
    names: Sequence[str],
    rescales: Sequence[ChannelRescale],
    *,
    inverse: bool = False,
    rate: bool = False,
) -> np.ndarray:
    """Apply (or invert) per-channel rescales to the matching columns of ``x``.

    Parameters
    ----------
    x : array_like, shape (n_samples, n_channels)
    names : sequence of str, length n_channels
        The channel of each column.
    rescales : sequence of ChannelRescale
        At most one per channel; columns without one are copied unchanged.
    inverse : bool
        Undo the rescales.
    rate : bool
        ``x`` holds time derivatives: apply the factors only.

    Returns
    -------
    ndarray, shape (n_samples, n_channels)

    Raises
    ------
    ConfigError
        A rescale names a channel that is not a column, or a channel is rescaled twice.
    """
    out = np.array(x, dtype=float, copy=True)
    if out.ndim != 2 or out.shape[1] != len(names):
        raise ValueError(f"x of shape {out.shape} does not have one column per name ({len(names)} names)")
    index = {n: k for k, n in enumerate(names)}
    seen = set()
    for r in rescales:
        if r.channel not in index:
            raise ConfigError(f"rescale names channel {r.channel!r}, which is not one of {', '.join(names)}")
        if r.channel in seen:
            raise ConfigError(f"channel {r.channel!r} is rescaled twice")
        seen.add(r.channel)
        k = index[r.channel]
        if rate:
            out[:, k] = r.invert_rate(out[:, k]) if inverse else r.apply_rate(out[:, k])
        else:
            out[:, k] = r.invert(out[:, k]) if inverse else r.apply(out[:, k])
    return out

