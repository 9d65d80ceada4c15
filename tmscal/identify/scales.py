"""The data's own scales, and the settings a recipe leaves to them (``"auto"``).

A template written for 1 s logs breaks on a 5-minute building log (a 300 s segment is two
samples there) and on a 0.08 s lab log. So the settings that are times or sample counts can be
``"auto"``, and are set from:

* the sample step ``dt`` and the training pieces' lengths;
* the **dominant time constants**: a quick linear one-step fit ``x[k+1] = Φ x[k] + Γ w[k] + c``
  (least squares on the training pieces, ``w`` the inputs and disturbances), whose eigenvalues
  ``μ`` give ``τ = -Δ / ln|μ|``. Sampled far faster than it moves, a slow state's ``|μ|`` is
  within noise of 1, so the fit is repeated on the pieces decimated to about 20 samples per
  slowest time constant until the estimate settles.

The rules (:func:`resolve`), each stated in the report with the value it gave:

========================================  ======================================================
``filter.window = "auto"``                odd, about τ_fast / (10 dt), at least 1, at most 1/20
                                          of the shortest piece
``derivatives.options.window_length``     smoothed_fd's Savitzky-Golay window: odd, about
                                          τ_fast / (2 dt), between 5 and a third of the shortest
                                          piece (``central`` differences if the piece is
                                          shorter than 7 samples)
``refine.segment_s = "auto"``             two lengths, each tried and the better on validation
                                          kept: 5 τ_slow (at least 20 samples) and the longest
                                          training piece (the free runs judged are whole
                                          pieces: on DaISy 99-001, 11.1 K test RMSE with 400 s
                                          segments, 8.4 K with the whole 798 s; on a building
                                          log the shorter ones won)
``refine.n_segments = "auto"``            enough segments to cover the training samples twice,
                                          within 1 and 150, the Jacobian below 400 MB
``input_lags.grid_s = "auto"``            0 and eight time constants spaced geometrically from
                                          dt to 2 τ_slow
========================================  ======================================================
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmscal.identify.estimate import jacobian_bytes
from tmscal.identify.pieces import Piece

JACOBIAN_LIMIT_BYTES = 400 * 2**20
"""``refine.n_segments = "auto"`` keeps the refinement's Jacobian below this."""

REFINE_MAX_SEGMENTS = 150


@dataclass
class Scales:
    """The data's scales.

    Attributes
    ----------
    dt : float
        Sample step, s.
    n_min, n_max, n_total : int
        Shortest and longest training piece, and all training samples, in samples.
    tau : list of float
        Time constants of the quick linear fit, s, slowest first.
    tau_slow, tau_fast : float
        The slowest and the fastest, each clipped to [dt, the longest piece's duration].
    how : str
        How the time constants were found.
    """

    dt: float
    n_min: int
    n_max: int
    n_total: int
    tau: list = field(default_factory=list)
    tau_slow: float = float("nan")
    tau_fast: float = float("nan")
    how: str = ""

    def to_dict(self) -> dict:
        return {"dt_s": self.dt, "n_min": self.n_min, "n_max": self.n_max, "n_total": self.n_total,
                "tau_s": self.tau, "tau_slow_s": self.tau_slow, "tau_fast_s": self.tau_fast, "how": self.how}


def _time_constants(pieces: list[Piece], step: int, dt: float) -> np.ndarray:
    """τ (s) of the one-step linear fit on the pieces decimated by ``step`` (NaN where |μ| ≥ 1)."""
    rows_x, rows_next, rows_w = [], [], []
    for p in pieces:
        x = p.x_raw[::step]
        w = np.hstack([p.u, p.d])[::step]
        if len(x) < 3:
            continue
        rows_x.append(x[:-1])
        rows_next.append(x[1:])
        rows_w.append(w[:-1])
    if not rows_x:
        return np.array([])
    X, Xn, W = np.vstack(rows_x), np.vstack(rows_next), np.vstack(rows_w)
    n_x = X.shape[1]
    Z = np.hstack([X, W, np.ones((len(X), 1))])
    if len(Z) <= Z.shape[1]:
        return np.array([])
    coef = np.linalg.lstsq(Z, Xn, rcond=None)[0]
    mu = np.abs(np.linalg.eigvals(coef[:n_x].T))
    with np.errstate(divide="ignore", invalid="ignore"):
        tau = np.where((mu > 0) & (mu < 1), -step * dt / np.log(mu), np.nan)
    return np.sort(tau[np.isfinite(tau)])[::-1]


def data_scales(train: list[Piece]) -> Scales:
    """The scales of the training pieces (raw states, inputs and disturbances)."""
    dt = float(train[0].t[1] - train[0].t[0])
    lengths = [p.n for p in train]
    n_max = max(lengths)
    sc = Scales(dt, min(lengths), n_max, int(sum(lengths)))
    longest = (n_max - 1) * dt
    step, tau, how = 1, np.array([]), "no stable mode found"
    for _ in range(6):
        tau = _time_constants(train, step, dt)
        if not tau.size:
            break
        want = max(1, int(tau[0] / (20 * dt)))  # about 20 samples per slowest time constant
        how = f"one-step linear fit, every {step} sample{'s' if step > 1 else ''}"
        if want <= step * 1.5 and want >= step / 1.5 or n_max // want < 30:
            break
        step = want
    if tau.size:
        clipped = np.clip(tau, dt, max(longest, dt))
        sc.tau = [float(v) for v in clipped]
        sc.tau_slow, sc.tau_fast = float(clipped[0]), float(clipped[-1])
    else:
        # nothing stable to read: a tenth of the longest piece, and the step
        sc.tau_slow, sc.tau_fast = max(longest / 10, dt), dt
    sc.how = how
    return sc


def _odd(v: float, lo: int, hi: int) -> int:
    n = int(np.clip(round(v), lo, max(lo, hi)))
    return n if n % 2 else (n + 1 if n + 1 <= max(lo, hi) else n - 1)


def filter_window(sc: Scales) -> int:
    return _odd(sc.tau_fast / (10 * sc.dt), 1, sc.n_min // 20)


def savgol_window(sc: Scales) -> int | None:
    """The Savitzky-Golay window, or None when the shortest piece is too short for smoothed_fd."""
    if sc.n_min < 7:
        return None
    return _odd(sc.tau_fast / (2 * sc.dt), 5, sc.n_min // 3)


def segment_samples(sc: Scales) -> list[int]:
    """The segment lengths tried, in samples: 5 τ_slow and the longest piece (one when they are close)."""
    short = int(np.clip(round(5 * sc.tau_slow / sc.dt) + 1, min(20, sc.n_max), sc.n_max))
    return [short, sc.n_max] if sc.n_max > 1.5 * short else [sc.n_max]


def n_segments(sc: Scales, L: int, n_x: int, n_theta: int) -> int:
    n = int(np.clip(np.ceil(2 * sc.n_total / L), 1, REFINE_MAX_SEGMENTS))
    while n > 1 and jacobian_bytes(n, L, n_x, max(n_theta, 1)) > JACOBIAN_LIMIT_BYTES:
        n -= 1
    return n


def lag_grid(sc: Scales) -> list[float]:
    hi = max(2 * sc.tau_slow, 2 * sc.dt)
    return [0.0] + [float(f"{v:.4g}") for v in np.geomspace(sc.dt, hi, 8)]


def filter_bank(sc: Scales) -> list[float]:
    """Time constants of the filtered input copies: three, geometric from τ_slow/8 to 2 τ_slow
    (the memory around the dominant mode that the measured states alone cannot hold), at most a
    tenth of the shortest piece (a slower copy barely settles within a piece: its weight would
    fit whatever slow drift the training data happens to hold, and not extrapolate) and at
    least two steps."""
    hi = max(min(2 * sc.tau_slow, (sc.n_min - 1) * sc.dt / 10), 2 * sc.dt)
    lo = min(max(sc.tau_slow / 8, 2 * sc.dt), hi)
    return sorted({float(f"{v:.4g}") for v in np.geomspace(lo, hi, 3)})
