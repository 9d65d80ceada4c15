"""A grey-box structure fitted whole on output error, on a time split of each recording.

For ``[structure] name`` other than the dyno's: the leading ``fit_fraction`` of every case fits
the structure's parameters by simulation error (:func:`tmscal.identify.estimate.estimate`, one
segment per case from its measured first sample: a pure output-error fit), the rest is free-run
from the measured state at the split and scored; a first-order linear output-error model on the
same split is the baseline (:mod:`.structures`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tmscal.data import store
from tmscal.errors import ConfigError, DataError
from tmscal.identify.estimate import Case, estimate
from tmscal.identify.evaluate import Judge, divergence_bounds, free_run
from tmscal.identify.greybox.lsq import identifiability
from tmscal.identify.greybox.structures import PARAMS, structure_model
from tmscal.identify.pieces import Piece, Roles


@dataclass
class StructureFit:
    """One structure's fit and free runs."""

    name: str
    params: dict
    ci95: dict
    status: str
    findings: list
    fit_rmse: float
    test_rmse: float
    test: list = field(default_factory=list)  # (t, measured, simulated) per case
    wall_s: float = 0.0
    diverged: list = field(default_factory=list)  # per held-out case that diverged: where and how


@dataclass
class WholeResult:
    recipe: object
    dataset: object
    fits: list
    split_index: list
    warnings: list
    stage_s: dict
    step_error: dict


def _starts(name: str, y: np.ndarray, u: np.ndarray, dt: float, given: dict) -> dict:
    """Starting values: the recipe's, else from the data (the steam side above every outlet, the inlet below)."""
    if name == "steam_exchanger":
        base = {"m": 20.0, "hA": 2.0, "kA": 0.1, "T_s": float(np.max(y)) + 20.0, "T_in": float(np.min(y)) - 5.0}
    else:
        dy = np.gradient(y, dt)
        X = np.column_stack([-y, u, np.ones_like(y)])
        a, b, c = np.linalg.lstsq(X, dy, rcond=None)[0]
        base = {"a": float(max(a, 1e-3)), "b": float(b), "c": float(c)}
    unknown = set(given) - set(PARAMS[name])
    if unknown:
        raise ConfigError(f"[structure] start: {sorted(unknown)} are not parameters of {name!r} ({PARAMS[name]})")
    return {**base, **given}


def _fit_one(name: str, cases_fit, cases_test, start: dict, spec, seed: int) -> StructureFit:
    t0 = time.perf_counter()
    model = structure_model(name, start)
    names = list(PARAMS[name])
    lower = np.array([1e-6 if k in ("m", "hA", "kA", "a") else -np.inf for k in names])
    L = min(len(c.t) for c in cases_fit)
    res = estimate(model, model.p, cases_fit, (lower, np.inf), segment_samples=L, n_segments=len(cases_fit), seed=seed,
                   max_iter=spec.max_iter, what=f"{name} output-error fit")
    ident = identifiability(res.jacobian, res.p, names)
    half = res.ci95()
    params = dict(zip(names, (float(v) for v in res.p)))
    test, e, diverged = free_runs(structure_model(name, params), cases_fit, cases_test)
    return StructureFit(name, params, dict(zip(names, (float(h) for h in half))), res.status,
                        ident.findings(), float(res.rmse_after[0]), float(np.sqrt(np.mean(e**2))), test,
                        time.perf_counter() - t0, diverged)


ROLES = Roles(states=["T"], inputs=["W"], disturbances=[], outputs=[])
"""A structure's channels as the shared free run sees them (:func:`structure_model`'s names)."""
UNITS = {"T": "degC"}


def _piece(c: Case) -> Piece:
    return Piece(c.name, {}, c.t, c.x, c.u, c.d, np.zeros((len(c.t), 0)))


def free_runs(fitted, cases_fit: list, cases_test: list) -> tuple[list, np.ndarray, list]:
    """Free runs of ``fitted`` over the held-out parts, judged by the shared divergence rule with
    bounds from the fitted parts.

    Returns
    -------
    test : list of (t, measured, simulated)
        Per held-out part; ``simulated`` is NaN where the run diverged.
    errors : ndarray, shape (n,)
        Simulated minus measured, every part concatenated.
    diverged : list of str
        Per part that diverged: its name, where and how.
    """
    jd = Judge(ROLES, UNITS, divergence_bounds([_piece(c) for c in cases_fit], ROLES, UNITS), initial="raw")
    test, errs, diverged = [], [], []
    for c in cases_test:
        run = free_run(fitted, _piece(c), jd, simulate_options={"method": "rk4"})
        if not run.ok:
            diverged.append(f"{c.name}: {run.message or run.status}")
        ys = run.x[:, 0] if run.ok else np.full(len(c.t), np.nan)
        test.append((c.t, c.x[:, 0], ys))
        errs.append(ys - c.x[:, 0])
    return test, np.concatenate(errs), diverged


def _after_steps(fit: StructureFit, cases_test, max_lag_s: float, dt: float) -> dict:
    """What the structure leaves: the correlation of its free-run error with the input's changes ``Δu`` at
    lags 0..``max_lag_s``. A first-order structure answers a flow change monotonically; a recording that
    first moves the other way (non-minimum phase) leaves an error that follows ``Δu`` within seconds."""
    lags = np.arange(0, int(round(max_lag_s / dt)) + 1)
    n_tot, e_all, du_all = 0, [], []
    for (t, y, ys), c in zip(fit.test, cases_test):
        e = ys - y
        du = np.diff(c.u[: len(e), 0], prepend=c.u[0, 0])
        e_all.append(e - e.mean())
        du_all.append(du - du.mean())
    corr = []
    for lag in lags:
        a = np.concatenate([e[lag:] for e in e_all])
        b = np.concatenate([d[: len(d) - lag] for d in du_all])
        corr.append(float(a @ b / np.sqrt((a @ a) * (b @ b))) if a.size else 0.0)
    n_tot = sum(len(e) for e in e_all)
    k = int(np.argmax(np.abs(corr)))
    return {"max_abs_corr": abs(corr[k]), "lag_s": float(lags[k] * dt), "corr": corr,
            "significant": abs(corr[k]) > 2.0 / np.sqrt(max(n_tot, 1)), "threshold": 2.0 / np.sqrt(max(n_tot, 1))}


def identify_structure(recipe, *, store_dir=None, progress=None) -> WholeResult:
    """Fit ``recipe.structure.name`` and the first-order baseline on each case's leading part; free-run the rest."""
    t_all = time.perf_counter()
    spec = recipe.structure
    if recipe.dataset is None:
        raise ConfigError(f"{recipe.path}: the greybox kind needs `dataset`")
    ds = store.load(recipe.dataset, store_dir)
    for ch in (spec.input, spec.output):
        if ch not in ds.channel_names:
            raise DataError(f"dataset {ds.name!r} has no channel {ch!r} ([structure] input / output)")
    dt = float(ds.dt)
    fit_cases, test_cases, splits = [], [], []
    for i, sl in enumerate(ds.case_slices()):
        fr = ds.table.iloc[sl]
        n = len(fr)
        k = int(round(spec.fit_fraction * n))
        if k < 10 or n - k < 10:
            raise DataError(f"dataset {ds.name!r}, case {i}: {n} samples are too few for a {spec.fit_fraction:g} split")
        t, y, u = fr["t"].to_numpy(), fr[[spec.output]].to_numpy(), fr[[spec.input]].to_numpy()
        fit_cases.append(Case(t[:k] - t[0], y[:k], u[:k], np.zeros((k, 0)), f"case{i}-fit"))
        test_cases.append(Case(t[k - 1:] - t[k - 1], y[k - 1:], u[k - 1:], np.zeros((n - k + 1, 0)), f"case{i}-test"))
        splits.append(k)
    y0, u0 = fit_cases[0].x[:, 0], fit_cases[0].u[:, 0]
    fits = [_fit_one(name, fit_cases, test_cases, _starts(name, y0, u0, dt, spec.start if name == spec.name else {}),
                     spec, recipe.seed) for name in dict.fromkeys([spec.name, spec.baseline])]
    warnings = [(f"{f.name}_not_converged", f"{f.name}: output-error fit ended with {f.status}") for f in fits
                if f.status in ("max_nfev", "improper_input")]
    warnings += [(f"{f.name}_diverged", f"{f.name}: the free run diverged on {len(f.diverged)} of {len(test_cases)} held-out "
                  f"parts (test RMSE not defined); first: {f.diverged[0]}") for f in fits if f.diverged]
    steps = _after_steps(fits[0], test_cases, spec.step_window_s, dt)
    return WholeResult(recipe, ds, fits, splits, warnings, {f.name: f.wall_s for f in fits} | {"total": time.perf_counter() - t_all},
                       steps)


def metrics(res: WholeResult) -> dict:
    main, *rest = res.fits
    out = {
        "structure": main.name,
        "test_sim_rmse_K": main.test_rmse,
        "fit_sim_rmse_K": main.fit_rmse,
        "parameters": {k: {"value": v, "ci95": res.fits[0].ci95[k] if np.isfinite(res.fits[0].ci95[k]) else None}
                       for k, v in main.params.items()},
        "error_vs_input_changes": {k: v for k, v in res.step_error.items() if k != "corr"},
        "wall_s": res.stage_s,
    }
    for f in rest:
        out["baseline"] = {"structure": f.name, "test_sim_rmse_K": f.test_rmse, "fit_sim_rmse_K": f.fit_rmse,
                           "parameters": f.params}
        out["delta_test_sim_rmse_K"] = f.test_rmse - main.test_rmse
    return out


def document(res: WholeResult, m: dict):
    from tmscal.document import Document, LineFigure, Panel, Series, Table

    main, *rest = res.fits
    doc = Document(f"identify greybox: {res.recipe.name}")
    base = rest[0] if rest else None
    text = [f"The {main.name} structure fitted on output error to the first {100 * res.recipe.structure.fit_fraction:g} % of "
            f"{res.dataset.name!r}, free-run over the rest: RMSE {main.test_rmse:.3g} K"
            + (f"; the first-order linear output-error model on the same split: {base.test_rmse:.3g} K." if base else ".")]
    se = res.step_error
    if se["significant"]:
        text.append(f"Its free-run error follows the flow's changes: correlation {se['max_abs_corr']:.2f} at a lag of "
                    f"{se['lag_s']:g} s (noise level {se['threshold']:.2f}). A first-order structure answers a flow change "
                    "monotonically toward its new steady state; the recording first moves the other way (the "
                    "non-minimum-phase response the DaISy description names, from the tube wall's and the steam's own "
                    "dynamics that a lumped single-volume exchanger does not have), and that shows here.")
    else:
        text.append(f"Its free-run error does not follow the flow's changes beyond noise (largest correlation "
                    f"{se['max_abs_corr']:.2f} at {se['lag_s']:g} s, noise level {se['threshold']:.2f}).")
    doc.section("Headline", *text)
    for f in res.fits:
        sec = doc.section(f"Structure: {f.name}", f"output-error fit: {f.status}, {f.wall_s:.2f} s", *f.findings)
        sec.tables.append(Table("parameters", ["parameter", "value", "± 95 %"],
                                [[k, v, f.ci95[k] if np.isfinite(f.ci95[k]) else None] for k, v in f.params.items()]))
    for i, _ in enumerate(main.test):
        t, y, ys = main.test[i]
        series = [Series("measured", t, y), Series(main.name, t, ys, "dashed")]
        if base:
            series.append(Series(base.name, base.test[i][0], base.test[i][2], "dashed"))
        doc.section("Free run on the held-out part").figures.append(
            LineFigure(f"case {i}: the last {100 * (1 - res.recipe.structure.fit_fraction):g} %", "t (s)",
                       [Panel("outlet (degC)", series)]))
    return doc
