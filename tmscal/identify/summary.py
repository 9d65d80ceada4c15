"""Set summaries, headline figures and simple baselines, for every identify kind.

Every channel is judged in its own unit (RMSE), by its range (NRMSE: RMSE over max - min of the
measurements) and, where it keeps its sign, by SMAPE. Temperatures and flows also get the
pooled figures the BEV recipes gate on (mean / max temperature RMSE, mean flow SMAPE).

The **simple baselines** say what a model must beat: on each test piece, holding the first
measured value (``hold``), the mean of the data the model was fitted on (``mean``), and a
static least-squares fit of the channel on the inputs and disturbances, fitted on that data
(``static``).
"""

from __future__ import annotations

import numpy as np

from tmscal.data import units as UN
from tmscal.identify.evaluate import SetErrors
from tmscal.identify.pieces import Piece, Roles

BASELINES = ("hold", "mean", "static")


def quantity(unit: str) -> str:
    """The quantity of an allow-list unit (``"temperature"``, ``"volume_flow"``, ...), "" if unknown."""
    return UN.UNITS[unit].quantity if unit in UN.UNITS else ""


def is_temperature(unit: str) -> bool:
    return quantity(unit) == "temperature"


def is_flow(unit: str) -> bool:
    return quantity(unit) in ("volume_flow", "mass_flow")


def _pooled(err: SetErrors, channels: list[str], what: str) -> tuple[float, float]:
    vals = [getattr(err, what)[c] for c in channels]
    vals = [v for v in vals if v is not None and np.isfinite(v)]
    return (float(np.mean(vals)), float(np.max(vals))) if vals else (float("nan"), float("nan"))


def set_summary(err: SetErrors, units: dict) -> dict:
    """Top-level figures of one set: every channel's RMSE (in its unit) and NRMSE, their mean and
    max over channels, temperatures' RMSE (mean, max), flows' SMAPE, divergences, the worst piece
    (by temperature RMSE when there are temperatures, else by any channel's NRMSE)."""
    temps = [c for c in err.channels if is_temperature(units[c])]
    flows = [c for c in err.channels if is_flow(units[c])]
    mean_t, max_t = _pooled(err, temps, "rmse")
    mean_f, max_f = _pooled(err, flows, "smape")
    mean_n, max_n = _pooled(err, err.channels, "nrmse")
    worst = None
    if np.isfinite(err.case_rmse).any():
        chans = temps or err.channels
        cols = [err.channels.index(c) for c in chans]
        sub = err.case_rmse[:, cols]
        if not temps:  # channels of different units: compare by range
            rng = np.array([err.nrmse[c] and err.rmse[c] / err.nrmse[c] if np.isfinite(err.nrmse[c]) else 1.0 for c in chans])
            sub = sub / np.where(rng > 0, rng, 1.0)
        sub = np.where(np.isfinite(sub), sub, -np.inf)
        i, j = np.unravel_index(int(np.argmax(sub)), sub.shape)
        worst = {"case": err.names[i], "channel": chans[j], "rmse": float(err.case_rmse[i, cols[j]])}
    return {"mean_sim_rmse_temperature": mean_t, "max_sim_rmse_temperature": max_t,
            "mean_sim_smape_flow": mean_f, "max_sim_smape_flow": max_f,
            "mean_sim_nrmse": mean_n, "max_sim_nrmse": max_n,
            "sim_rmse": dict(err.rmse), "sim_nrmse": dict(err.nrmse),
            "n_diverged": err.n_diverged, "n_cases": len(err.names), "worst_case": worst,
            "worst_case_temperature": worst if temps else None}


WORST_KEYS = ("mean_sim_rmse_temperature", "max_sim_rmse_temperature", "mean_sim_smape_flow", "mean_sim_nrmse", "max_sim_nrmse")


def worst_of(summaries: list[dict]) -> dict:
    """The worst of several datasets' figures: divergences summed, errors their maximum (so a
    recipe's acceptance holds whatever ``[evaluate] datasets`` is set to)."""
    def worst(key):
        vals = [s[key] for s in summaries if s[key] is not None and np.isfinite(s[key])]
        return max(vals) if vals else None

    return {"n_diverged": sum(s["n_diverged"] for s in summaries), "n_cases": sum(s["n_cases"] for s in summaries),
            **{k: worst(k) for k in WORST_KEYS}}


def baselines(fitted_on: list[Piece], test: list[Piece], roles: Roles) -> dict:
    """Each channel's test RMSE of the simple baselines (see the module docstring).

    Returns
    -------
    dict
        Channel -> {baseline: RMSE}, for the states and the outputs.
    """
    channels = [*roles.states, *roles.outputs]
    if not fitted_on or not test:
        return {c: {} for c in channels}

    def measured(p):
        return np.hstack([p.x_raw, p.y_raw])

    def inputs(p):
        return np.hstack([p.u if p.u_cmd is None else p.u_cmd, p.d, np.ones((p.n, 1))])

    Z = np.vstack([measured(p) for p in fitted_on])
    W = np.vstack([inputs(p) for p in fitted_on])
    mean = Z.mean(axis=0)
    coef = np.linalg.lstsq(W, Z, rcond=None)[0]
    sse = {b: np.zeros(len(channels)) for b in BASELINES}
    n = 0
    for p in test:
        a = measured(p)
        sse["hold"] += np.sum((a - a[0]) ** 2, axis=0)
        sse["mean"] += np.sum((a - mean) ** 2, axis=0)
        sse["static"] += np.sum((a - inputs(p) @ coef) ** 2, axis=0)
        n += p.n
    return {c: {b: float(np.sqrt(sse[b][k] / n)) for b in BASELINES} for k, c in enumerate(channels)}
