"""Actuator lags of the inputs, chosen on data and applied to every piece before the sparse fits.

Flows follow pump speeds and valve positions at once, but the logged commands reach them
through actuators of a few seconds (:mod:`tmscal.signals.lags`). A static output equation of
the commands misses every transient; of the lagged commands it does not. Each listed input's
time constant is chosen from a grid by coordinate descent: for a candidate set of lags, the
output equations (or the state equations, when the recipe has no outputs) are fitted by least
squares on the training pieces and scored by their normalised squared error on validation.
"""

from __future__ import annotations

import numpy as np

from tmscal.errors import ConfigError
from tmscal.identify.sindy.gram import accumulate_gram
from tmscal.identify.pieces import Piece
from tmscal.identify.sindy.sparse_fit import FitSetup, model_of, output_regression, state_regression
from tmscal.models.simulate import simulate
from tmscal.progress import of
from tmscal.signals.lags import first_order_lag


def apply_lags(pieces: list[Piece], inputs: list[str], lags: dict[str, float]) -> None:
    """Each piece's inputs become the lagged commands (in place; the commands stay in ``u_cmd``)."""
    tau = [float(lags.get(n, 0.0)) for n in inputs]
    for p in pieces:
        if p.u_cmd is None:
            p.u_cmd = p.u
        p.u = first_order_lag(p.u_cmd, tau, float(p.t[1] - p.t[0])) if p.n > 1 else p.u_cmd.copy()


def _regression(setup: FitSetup):
    """The output equations, or the state equations when there are no outputs."""
    if setup.roles.outputs:
        return output_regression(setup, setup.roles.outputs)
    return state_regression(setup, np.zeros((len(setup.output_library), 0)))


def lag_score(setup: FitSetup, train: list[Piece], validation: list[Piece]) -> float:
    """Validation error of the least-squares fit on ``train`` with the pieces' current inputs:
    the squared error summed over targets, each over its validation variance. The targets are
    the outputs; without outputs, the states **in free run** (from each validation piece's first
    filtered state): their derivative estimates are too noisy to tell lags apart on slow data."""
    theta_of, target_of = _regression(setup)
    gram = accumulate_gram((theta_of(p), target_of(p)) for p in train)
    norms = np.sqrt(np.diag(gram.G))
    live = norms > 0
    Gn = gram.G[np.ix_(live, live)] / np.outer(norms[live], norms[live])
    coef = np.zeros(gram.b.shape)
    coef[live] = np.linalg.lstsq(Gn, gram.b[live] / norms[live, None], rcond=None)[0] / norms[live, None]
    if not setup.roles.outputs:
        return _free_run_score(setup, coef, validation)
    sse, sst = 0.0, 0.0
    for p in validation:
        target = target_of(p)
        sse = sse + np.sum((theta_of(p) @ coef - target) ** 2, axis=0)
        sst = sst + np.sum((target - target.mean(axis=0)) ** 2, axis=0)
    return float(np.sum(sse / np.where(sst > 0, sst, 1.0)))


def choose_lags(setup: FitSetup, train: list[Piece], validation: list[Piece], spec, progress=None) -> tuple[dict, list]:
    """Each of ``spec.channels``' time constants from ``spec.grid_s`` by coordinate descent on
    :func:`lag_score`, those in ``spec.fixed`` held at their given values. The pieces given are
    left lagged by the last candidate tried: apply the choice with :func:`apply_lags` to every set.

    Returns
    -------
    lags : dict
        Channel -> time constant in seconds (the fixed ones included).
    history : list of dict
        ``{"channel", "tau_s", "score"}`` of every candidate tried, in order, after the score
        without lags (``channel`` None).
    """
    inputs = setup.roles.inputs
    for key, names in (("channels", spec.channels), ("fixed", list(spec.fixed))):
        unknown = [c for c in names if c not in inputs]
        if unknown:
            raise ConfigError(f"input_lags.{key} {unknown} are not inputs of the recipe ({inputs})")
    free = [c for c in spec.channels if c not in spec.fixed]
    lags = {**{c: float(t) for c, t in spec.fixed.items()}, **{c: 0.0 for c in free}}
    history = []
    if not free:
        return lags, history
    both = train + validation

    def score(trial):
        apply_lags(both, inputs, trial)
        return lag_score(setup, train, validation)

    best = score(lags)
    history.append({"channel": None, "tau_s": 0.0, "score": best})
    with of(progress).task("input lags", total=spec.sweeps * len(free) * len(spec.grid_s)) as advance:
        for _ in range(spec.sweeps):
            for c in free:
                for tau in spec.grid_s:
                    trial = {**lags, c: tau}
                    s = best if tau == lags[c] else score(trial)
                    history.append({"channel": c, "tau_s": tau, "score": s})
                    if s < best:
                        best, lags = s, trial
                    advance(1)
    return lags, history


def _free_run_score(setup: FitSetup, coef: np.ndarray, validation: list[Piece]) -> float:
    """Σ over states of the validation free runs' squared error over the states' variance (inf if one diverges)."""
    m = model_of(setup, coef, np.zeros((len(setup.output_library), 0))).to_model("lag_score")
    sse, sst = 0.0, 0.0
    for p in validation:
        res = simulate(m, p.t, p.x[0], p.u, p.d, check_bounds=False)
        if not res.success:
            return float("inf")
        sse = sse + np.sum((res.x - p.x_raw) ** 2, axis=0)
        sst = sst + np.sum((p.x_raw - p.x_raw.mean(axis=0)) ** 2, axis=0)
    return float(np.sum(sse / np.where(sst > 0, sst, 1.0)))
