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
from tmscal.identify.gram import accumulate_gram
from tmscal.identify.pieces import Piece
from tmscal.identify.sparse_fit import FitSetup, output_regression, state_regression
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
    the squared error summed over targets, each over its validation variance."""
    theta_of, target_of = _regression(setup)
    gram = accumulate_gram((theta_of(p), target_of(p)) for p in train)
    norms = np.sqrt(np.diag(gram.G))
    live = norms > 0
    Gn = gram.G[np.ix_(live, live)] / np.outer(norms[live], norms[live])
    coef = np.zeros(gram.b.shape)
    coef[live] = np.linalg.lstsq(Gn, gram.b[live] / norms[live, None], rcond=None)[0] / norms[live, None]
    sse, sst = 0.0, 0.0
    for p in validation:
        target = target_of(p)
        sse = sse + np.sum((theta_of(p) @ coef - target) ** 2, axis=0)
        sst = sst + np.sum((target - target.mean(axis=0)) ** 2, axis=0)
    return float(np.sum(sse / np.where(sst > 0, sst, 1.0)))


def choose_lags(setup: FitSetup, train: list[Piece], validation: list[Piece], spec, progress=None) -> tuple[dict, list]:
    """Each of ``spec.channels``' time constants from ``spec.grid_s`` by coordinate descent on
    :func:`lag_score`. The pieces given are left lagged by the last candidate tried: apply the
    choice with :func:`apply_lags` to every set.

    Returns
    -------
    lags : dict
        Channel -> time constant in seconds.
    history : list of dict
        ``{"channel", "tau_s", "score"}`` of every candidate tried, in order, after the score
        without lags (``channel`` None).
    """
    inputs = setup.roles.inputs
    unknown = [c for c in spec.channels if c not in inputs]
    if unknown:
        raise ConfigError(f"input_lags.channels {unknown} are not inputs of the recipe ({inputs})")
    lags = {c: 0.0 for c in spec.channels}
    history = []
    both = train + validation

    def score(trial):
        apply_lags(both, inputs, trial)
        return lag_score(setup, train, validation)

    best = score(lags)
    history.append({"channel": None, "tau_s": 0.0, "score": best})
    with of(progress).task("input lags", total=spec.sweeps * len(spec.channels) * len(spec.grid_s)) as advance:
        for _ in range(spec.sweeps):
            for c in spec.channels:
                for tau in spec.grid_s:
                    trial = {**lags, c: tau}
                    s = best if tau == lags[c] else score(trial)
                    history.append({"channel": c, "tau_s": tau, "score": s})
                    if s < best:
                        best, lags = s, trial
                    advance(1)
    return lags, history
