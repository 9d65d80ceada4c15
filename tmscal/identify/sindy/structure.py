"""Structure findings before a fit: fixed linear relations, correlations and state reduction.

Thesis (seed 002) §3.1.1 and §3.1.4, Fig. 3.3.

**Fixed relations** (:func:`find_linear_relations`). In a coolant circuit without valves the
flows split in a fixed ratio: eq. (3.1), ``m_1 = m_2 + m_3`` with ``m_2 ≈ 0.48 m_1`` and
``m_3 ≈ 0.52 m_1``. A channel that is an exact linear combination of others need not be
identified: it is reconstructed from them (:meth:`LinearRelation.reconstruct`). The search is
greedy over the channels in the order given, keeping a list of independent channels; each
channel is regressed, by least squares **without intercept**, on every subset of 1 to
``max_predictors`` of the channels kept so far, smaller subsets first and, among subsets of the
same size, the one with the highest R² (``1 − SS_res/SS_tot``, ``SS_tot`` about the mean). If
that R² reaches ``min_r2`` the channel is dependent, else it is kept.

The default ``min_r2 = 0.999`` suits flows that swing widely. Multiplicative meter noise ε on
every channel leaves an exact relation ``y = a·x`` with ``1 − R² ≈ 2ε² E[x²]/var(x)``: with
ε = 1 %, R² ≈ 0.9998 only for a flow that swings about zero mean, 0.9992 for one spread
uniformly over 0 to full scale, 0.9974 for one confined to 20–60 l/min; a two-predictor
relation loses a little more (``m_5 = m_1 − m_4`` over 1–60 l/min: 0.9986). Lower ``min_r2``
(0.995 separates 1 % from 20 % noise over that range) when the flows vary little about their
mean or the meters are noisier.
Subsets are screened from the Gram matrix of the channels (one pass over the data, so many
subsets cost nothing at a million rows); the chosen relation is then refitted on the data and
its R², RMSE and largest error are measured there. Constant channels (zero range, see
:data:`CONSTANT_RTOL`) are skipped: never a predictor and never explained.

**Correlations** (:func:`correlation_matrix`): Pearson's r between every pair of channels, the
matrices of Fig. 3.3; a constant channel has no correlation (NaN row and column).

**State reduction** (:func:`reduce_states`, §3.1.4): states that correlate highly carry the
same information. Greedy in the order given, a state whose ``|r|`` with any kept state reaches
``threshold`` is dropped, else it is kept; each dropped state is reconstructed by an affine
least-squares fit on all kept states, and the fit is measured on evaluation data.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from tmscal.errors import ConfigError, DataError

MIN_ROWS = 3
"""Fewest samples a relation or a correlation is computed from."""

CONSTANT_RTOL = 1e-12
"""A column is constant when its range is at most ``CONSTANT_RTOL · max|x|`` (or it is all 0)."""


# -- input checks ---------------------------------------------------------------------------------


def _matrix(name: str, X, names: Sequence[str]) -> np.ndarray:
    """``X`` as a float array of shape ``(n_samples, len(names))``, all finite, else DataError."""
    names = list(names)
    if not names:
        raise DataError(f"{name}: no channel names given")
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise DataError(f"{name}: channel name {dup!r} given twice")
    try:
        X = np.asarray(X, dtype=float)
    except (TypeError, ValueError) as e:
        raise DataError(f"{name} is not a numeric array: {e}") from None
    if X.ndim != 2:
        raise DataError(f"{name} must be 2-D (n_samples, n_channels), got shape {X.shape}")
    if X.shape[1] != len(names):
        raise DataError(f"{name} has {X.shape[1]} columns but {len(names)} channel names were given")
    if X.shape[0] < MIN_ROWS:
        raise DataError(f"{name} has {X.shape[0]} samples, at least {MIN_ROWS} are needed")
    bad = ~np.isfinite(X)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise DataError(
            f"{name} has a non-finite value ({X[i, j]}) at sample {i} (0-based), "
            f"{int(bad.sum())} in all",
            column=names[j],
        )
    return X


def _constant(X: np.ndarray) -> np.ndarray:
    """Which columns of ``X`` (n_samples, n_channels) are constant, shape (n_channels,)."""
    return np.ptp(X, axis=0) <= CONSTANT_RTOL * np.abs(X).max(axis=0)


def _r2(y: np.ndarray, y_hat: np.ndarray) -> float | None:
    """``1 − SS_res/SS_tot`` with ``SS_tot`` about the mean; None for a constant ``y``."""
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    if ss_tot == 0.0:
        return None
    return 1.0 - float(np.sum((y - y_hat) ** 2)) / ss_tot


# -- fixed linear relations -----------------------------------------------------------------------


@dataclass(frozen=True)
class LinearRelation:
    """A channel that is a fixed linear combination of others, ``target = Σ coefs[p] · p``.

    Attributes
    ----------
    target : str
        The dependent channel.
    coefs : dict of str to float
        Predictor name to coefficient (no intercept).
    r2 : float
        ``1 − SS_res/SS_tot`` on the data it was found on (``SS_tot`` about the mean).
    rmse : float
        Root-mean-square error of the reconstruction, in the target's units.
    max_abs_error : float
        Largest absolute error of the reconstruction, in the target's units.
    """

    target: str
    coefs: dict[str, float]
    r2: float
    rmse: float
    max_abs_error: float

    def reconstruct(self, cols: Mapping[str, np.ndarray]) -> np.ndarray:
        """The target from its predictors.

        Parameters
        ----------
        cols : mapping of str to ndarray, each shape (n_samples,)
            At least every predictor of the relation.

        Returns
        -------
        ndarray, shape (n_samples,)
        """
        missing = [p for p in self.coefs if p not in cols]
        if missing:
            raise DataError(f"reconstructing {self.target!r} needs channel(s) {missing}, not given")
        return sum(c * np.asarray(cols[p], dtype=float) for p, c in self.coefs.items())

    def to_dict(self) -> dict:
        return {
            "target": self.target,
            "coefs": {p: float(c) for p, c in self.coefs.items()},
            "r2": float(self.r2),
            "rmse": float(self.rmse),
            "max_abs_error": float(self.max_abs_error),
        }

    def text(self, precision: int = 4) -> str:
        """The relation as an equation, e.g. ``"m_5 = 1·m_1 − 1·m_4"``.

        Parameters
        ----------
        precision : int
            Significant digits of each coefficient.
        """
        parts = []
        for k, (p, c) in enumerate(self.coefs.items()):
            mag = f"{abs(c):.{precision}g}·{p}"
            if k == 0:
                parts.append(f"−{mag}" if c < 0 else mag)
            else:
                parts.append(f"{'−' if c < 0 else '+'} {mag}")
        return f"{self.target} = {' '.join(parts)}"


def _fit_relation(target: str, y: np.ndarray, preds: list[str], P: np.ndarray) -> LinearRelation:
    """Least squares of ``y`` (n,) on the columns of ``P`` (n, k), no intercept, measured on the data."""
    coef = np.linalg.lstsq(P, y, rcond=None)[0]
    err = y - P @ coef
    return LinearRelation(
        target=target,
        coefs={p: float(c) for p, c in zip(preds, coef)},
        r2=_r2(y, P @ coef),
        rmse=float(np.sqrt(np.mean(err**2))),
        max_abs_error=float(np.max(np.abs(err))),
    )


def find_linear_relations(
    Y, names: Sequence[str], *, max_predictors: int = 2, min_r2: float = 0.999
) -> list[LinearRelation]:
    """Channels that are fixed linear combinations of earlier independent channels.

    Parameters
    ----------
    Y : array_like, shape (n_samples, n_channels)
        The channels, for example the flows of all training cases stacked.
    names : sequence of str, length n_channels
        Channel names; their order is the order of the greedy search (put the channels you
        prefer to keep as states first).
    max_predictors : int
        Largest number of predictors in one relation.
    min_r2 : float
        Smallest R² of a relation, in (0, 1].

    Returns
    -------
    list of LinearRelation
        One per dependent channel, in channel order. Constant channels are in none.
    """
    names = list(names)
    Y = _matrix("Y", Y, names)
    if not (isinstance(max_predictors, (int, np.integer)) and max_predictors >= 1):
        raise ConfigError(f"max_predictors must be an integer >= 1, got {max_predictors!r}")
    if not 0.0 < min_r2 <= 1.0:
        raise ConfigError(f"min_r2 must be in (0, 1], got {min_r2!r}")
    G = Y.T @ Y
    ss_tot = Y.shape[0] * np.var(Y, axis=0)
    constant = _constant(Y)
    kept: list[int] = []
    relations = []
    for j in range(len(names)):
        if constant[j]:
            continue
        relation = None
        for size in range(1, min(max_predictors, len(kept)) + 1):
            best, best_r2 = None, -np.inf
            for subset in itertools.combinations(kept, size):
                S = list(subset)
                b = G[S, j]
                coef = np.linalg.lstsq(G[np.ix_(S, S)], b, rcond=None)[0]
                r2 = 1.0 - max(G[j, j] - coef @ b, 0.0) / ss_tot[j]
                if r2 > best_r2:
                    best, best_r2 = S, r2
            if best_r2 >= min_r2:
                relation = _fit_relation(names[j], Y[:, j], [names[i] for i in best], Y[:, best])
                if relation.r2 >= min_r2:
                    break
                relation = None
        if relation is None:
            kept.append(j)
        else:
            relations.append(relation)
    return relations


def independent_channels(names: Sequence[str], relations: Sequence[LinearRelation]) -> list[str]:
    """The channels that are the target of no relation, in the order of ``names``.

    Parameters
    ----------
    names : sequence of str
    relations : sequence of LinearRelation
        From :func:`find_linear_relations`. Constant channels, which it skips, are independent.

    Returns
    -------
    list of str
    """
    dependent = {r.target for r in relations}
    return [n for n in names if n not in dependent]


# -- correlations and state reduction -------------------------------------------------------------


def _correlation(X: np.ndarray) -> np.ndarray:
    """Pearson's r of the columns of ``X`` (n_samples, n), shape (n, n); NaN for constant columns."""
    Xc = X - X.mean(axis=0)
    constant = _constant(X)
    norm = np.sqrt(np.sum(Xc**2, axis=0))
    norm[constant] = 1.0
    Z = Xc / norm
    Z[:, constant] = np.nan
    with np.errstate(invalid="ignore"):
        return np.clip(Z.T @ Z, -1.0, 1.0)


def correlation_matrix(X, names: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    """Pearson correlation between every pair of channels (thesis Fig. 3.3).

    Parameters
    ----------
    X : array_like, shape (n_samples, n_channels)
    names : sequence of str, length n_channels

    Returns
    -------
    R : ndarray, shape (n_channels, n_channels)
        ``R[i, j]`` is r between channels i and j, in [-1, 1]; the row and column of a constant
        channel are NaN (no warning is emitted).
    names : list of str
        The channel of each row and column.
    """
    names = list(names)
    return _correlation(_matrix("X", X, names)), names


@dataclass
class StateReduction:
    """Which states were kept, which dropped, and how each dropped one is reconstructed.

    Attributes
    ----------
    kept : list of str
    dropped : list of str
    reconstruction : dict of str to dict
        Per dropped state: ``{"from": [kept names], "coef": [...], "intercept": float,
        "r2": float or None, "rmse": float, "correlated_with": str, "abs_r": float}``, the
        affine fit ``state ≈ intercept + Σ coef · from``; ``r2`` (None if the state is constant
        there) and ``rmse`` (the state's units) are measured on the evaluation data;
        ``correlated_with`` is the first kept state with ``|r| >= threshold``, ``abs_r`` that
        ``|r|`` on the fit data.
    """

    kept: list[str]
    dropped: list[str]
    reconstruction: dict[str, dict] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "kept": list(self.kept),
            "dropped": list(self.dropped),
            "reconstruction": {k: dict(v) for k, v in self.reconstruction.items()},
        }


def reduce_states(X_fit, names: Sequence[str], *, threshold: float = 0.98, X_eval=None) -> StateReduction:
    """Drop states that correlate highly with a kept state (thesis §3.1.4).

    Parameters
    ----------
    X_fit : array_like, shape (n_samples, n_states)
        The states the correlations and reconstructions are computed on.
    names : sequence of str, length n_states
        State names, in the order of the greedy search (the first is always kept).
    threshold : float
        Smallest ``|r|`` with a kept state that drops a state, in (0, 1]. A constant state has
        no correlation and is kept.
    X_eval : array_like, shape (n_eval, n_states), optional
        Data the reconstructions are measured on (for example the validation cases);
        ``X_fit`` if None.

    Returns
    -------
    StateReduction
    """
    names = list(names)
    X_fit = _matrix("X_fit", X_fit, names)
    X_eval = X_fit if X_eval is None else _matrix("X_eval", X_eval, names)
    if not 0.0 < threshold <= 1.0:
        raise ConfigError(f"threshold must be in (0, 1], got {threshold!r}")
    absR = np.abs(_correlation(X_fit))
    kept: list[int] = []
    partner: dict[int, int] = {}
    for j in range(len(names)):
        hit = [i for i in kept if absR[i, j] >= threshold]
        if hit:
            partner[j] = hit[0]
        else:
            kept.append(j)
    mean = X_fit.mean(axis=0)
    P = X_fit[:, kept] - mean[kept]
    reconstruction = {}
    for j, i in partner.items():
        coef = np.linalg.lstsq(P, X_fit[:, j] - mean[j], rcond=None)[0]
        intercept = float(mean[j] - mean[kept] @ coef)
        y = X_eval[:, j]
        y_hat = X_eval[:, kept] @ coef + intercept
        reconstruction[names[j]] = {
            "from": [names[k] for k in kept],
            "coef": [float(c) for c in coef],
            "intercept": intercept,
            "r2": _r2(y, y_hat),
            "rmse": float(np.sqrt(np.mean((y - y_hat) ** 2))),
            "correlated_with": names[i],
            "abs_r": float(absR[i, j]),
        }
    return StateReduction(
        kept=[names[k] for k in kept], dropped=[names[j] for j in partner], reconstruction=reconstruction
    )
