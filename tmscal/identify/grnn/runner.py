"""``tmscal identify`` with ``kind = "grnn"``: fit a GRNN on a dataset of points, test it, save it.

Every sample of the dataset is a point (a bench campaign's cases are one sample each); the
split deals whole cases out to train / validation / test with the recipe's seed. σ is chosen by
leave-one-out on train + validation (:class:`~tmscal.identify.grnn.estimator.GRNNRegressor`),
whose points are then the GRNN's centres; test points are predicted only at the end. Beside
the GRNN: a linear least-squares map of the same inputs fitted on the same points (the simple
baseline a nonlinear model must beat), and where the dataset's maker knows the noise-free map
(:data:`TRUTH`), the error against it.
"""

from __future__ import annotations

import importlib
import time
from dataclasses import dataclass, field

import numpy as np

from tmscal import metrics as M
from tmscal.data import store
from tmscal.errors import ConfigError, TmscalError
from tmscal.identify.grnn.estimator import GRNNRegressor
from tmscal.identify.grnn.model import GRNNModel
from tmscal.identify.grnn.recipe import GRNNRecipe
from tmscal.identify.runner import load_like, other_plant
from tmscal.identify.splits import split_cases, subset_cases
from tmscal.recipes import runner

TRUTH = {"hetv-bench": "tmscal.plants.hetv_bench:noise_free"}
"""Dataset makers (``provenance["plant"]``) that can give the noise-free outputs of their points:
``fn(dataset, inputs (n, d)) -> outputs (n, o)`` in the dataset's output order."""
BOUND_SHARE = 0.99
"""A σ within this share of a search bound is reported as at the bound."""


@dataclass
class PointErrors:
    """Errors of one set of points, per output (in each output's unit)."""

    outputs: list
    r2: dict
    rmse: dict
    max_abs: dict
    n: int

    @classmethod
    def of(cls, names: list, Y: np.ndarray, P: np.ndarray) -> "PointErrors":
        try:
            r2 = M.r2(Y, P)
        except ValueError:  # an output constant over the points has no variance to explain
            r2 = np.full(len(names), np.nan)
        return cls(list(names), dict(zip(names, map(float, np.atleast_1d(r2)))),
                   dict(zip(names, map(float, np.atleast_1d(M.rmse(Y, P))))),
                   dict(zip(names, map(float, np.max(np.abs(P - Y), axis=0)))), int(Y.shape[0]))


@dataclass
class GRNNFit:
    """Everything a GRNN run found (the report and the metrics are built from it)."""

    recipe: GRNNRecipe
    dataset: object
    inputs: list
    outputs: list
    units: dict
    split: dict
    model: GRNNModel
    fit_s: float
    predict_s: float
    test: PointErrors
    loo: PointErrors
    linear: PointErrors
    truth: PointErrors | None
    test_measured: np.ndarray
    test_predicted: np.ndarray
    evaluate: dict = field(default_factory=dict)
    comparison: list = field(default_factory=list)


def roles(recipe: GRNNRecipe, ds) -> tuple[list, list]:
    """The inputs (default: the dataset's inputs and disturbances) and outputs (default: its outputs)."""
    inputs = recipe.channels.inputs or [*ds.names_by_role("input"), *ds.names_by_role("disturbance")]
    outputs = recipe.channels.outputs or ds.names_by_role("output")
    for what, names in (("inputs", inputs), ("outputs", outputs)):
        if not names:
            raise ConfigError(f"dataset {ds.name!r} has no {what} for the GRNN; name them in [channels] {what}")
        missing = [n for n in names if n not in ds.channel_names]
        if missing:
            raise ConfigError(f"[channels] {what}: dataset {ds.name!r} has no channels {missing} (it has {ds.channel_names})")
    overlap = sorted(set(inputs) & set(outputs))
    if overlap:
        raise ConfigError(f"[channels]: {overlap} are both inputs and outputs")
    return list(inputs), list(outputs)


def _rows(ds, cases: list) -> np.ndarray:
    case = ds.table["case"].to_numpy()
    return np.flatnonzero(np.isin(case, cases))


def _linear(X: np.ndarray, Y: np.ndarray):
    A = np.c_[np.ones(len(X)), X]
    coef, *_ = np.linalg.lstsq(A, Y, rcond=None)
    return lambda Xq: np.c_[np.ones(len(Xq)), Xq] @ coef


def _truth(ds, X: np.ndarray) -> np.ndarray | None:
    target = TRUTH.get(ds.provenance.get("plant"))
    if target is None:
        return None
    module, fn = target.split(":")
    return getattr(importlib.import_module(module), fn)(ds, X)


def _split(recipe: GRNNRecipe, ds) -> dict:
    """Case indices of train / validation / test (of ``split.subset`` cases when it is given)."""
    sp, cases = recipe.split, list(range(ds.n_cases))
    if sp.subset is not None:
        cases = subset_cases(ds.cases, sp.subset, sp.stratify, recipe.seed)
    dealt = split_cases([ds.cases[i] for i in cases], sp.fractions, sp.stratify, recipe.seed)
    return {s: [cases[i] for i in idx] for s, idx in dealt.items()}


def fit(recipe: GRNNRecipe, store_dir=None, dataset=None) -> GRNNFit:
    """Split, fit (σ by LOO on train + validation), and test the GRNN of ``recipe``."""
    ds = dataset if dataset is not None else store.load(recipe.dataset, store_dir)
    inputs, outputs = roles(recipe, ds)
    split = _split(recipe, ds)
    fit_rows = _rows(ds, split["train"] + split["validation"])
    test_rows = _rows(ds, split["test"])
    X = ds.table[inputs].to_numpy(float)
    Y = ds.table[outputs].to_numpy(float)
    g = recipe.grnn
    est = GRNNRegressor(sigma=g.sigma, select=g.select, per_output=g.per_output, sigma_bounds=g.sigma_bounds, max_iter=g.max_iter,
                        loo_points=g.loo_points, random_state=recipe.seed)
    t0 = time.perf_counter()
    try:
        est.fit(X[fit_rows], Y[fit_rows])
    except ValueError as exc:
        raise ConfigError(f"[grnn]: {exc}") from None
    fit_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    P = est.predict(X[test_rows]).reshape(len(test_rows), -1)
    predict_s = time.perf_counter() - t1
    loo = est.loo_predict()
    lin = _linear(X[fit_rows], Y[fit_rows])
    units = {c: ds.channel(c).unit for c in inputs + outputs}
    truth = _truth(ds, X[test_rows])
    model = GRNNModel(inputs, outputs, [units[c] for c in inputs], [units[c] for c in outputs], est, {
        "dataset": ds.name, "dataset_sha256": ds.content_sha256(), "seed": recipe.seed,
        "split_fractions": list(recipe.split.fractions), "n_centres": int(len(fit_rows)),
        "selection": [{k: v for k, v in s.items() if not k.startswith("scan")} for s in est.selection_],
    })
    return GRNNFit(
        recipe=recipe, dataset=ds, inputs=inputs, outputs=outputs, units=units, split=split, model=model,
        fit_s=fit_s, predict_s=predict_s,
        test=PointErrors.of(outputs, Y[test_rows], P), loo=PointErrors.of(outputs, Y[fit_rows], loo),
        linear=PointErrors.of(outputs, Y[test_rows], lin(X[test_rows])),
        truth=None if truth is None else PointErrors.of(outputs, truth, P),
        test_measured=Y[test_rows], test_predicted=P,
    )


def evaluate_on(res: GRNNFit, ds) -> PointErrors:
    """The fitted GRNN's errors on every point of dataset ``ds`` (fitted elsewhere; ``load_like``)."""
    X, Y = ds.table[res.inputs].to_numpy(float), ds.table[res.outputs].to_numpy(float)
    return PointErrors.of(res.outputs, Y, res.model.predict(X))


def _unit_key(unit: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in unit)


def output_metrics(res: GRNNFit) -> dict:
    out = {}
    for k in res.outputs:
        u = _unit_key(res.units[k])
        entry = {"r2_test": res.test.r2[k], f"rmse_test_{u}": res.test.rmse[k], f"max_abs_test_{u}": res.test.max_abs[k],
                 "r2_loo": res.loo.r2[k], f"rmse_loo_{u}": res.loo.rmse[k],
                 "r2_test_linear": res.linear.r2[k], f"rmse_test_linear_{u}": res.linear.rmse[k]}
        if res.truth is not None:
            entry[f"rmse_vs_map_{u}"] = res.truth.rmse[k]
        out[k] = entry
    return out


def sigma_table(res: GRNNFit) -> dict:
    """σ per input (standardised units), or per output and input when each output has its own."""
    s = res.model.estimator.sigma_
    rows = {name: dict(zip(res.inputs, map(float, row))) for name, row in zip(res.outputs, s)}
    return rows if s.shape[0] > 1 else dict(zip(res.inputs, map(float, s[0])))


def headline(res: GRNNFit) -> dict:
    rm = [v for v in res.test.rmse.values()]
    return {"min_r2_test": min(res.test.r2.values()), "max_rmse_test": max(rm),
            "mean_r2_test": float(np.mean(list(res.test.r2.values()))), "select_s": res.model.estimator.select_s_,
            "fit_s": res.fit_s}


def metrics(res: GRNNFit) -> dict:
    est = res.model.estimator
    out = {
        "outputs": output_metrics(res),
        "sigma": sigma_table(res),
        "sigma_raw": {name: dict(zip(res.inputs, map(float, row))) for name, row in
                      zip(res.outputs if est.sigma_.shape[0] > 1 else ["all"], est.sigma_raw())},
        **headline(res),
        "predict_s": res.predict_s,
        "n_centres": int(est.centres_.shape[0]), "n_loo": int(est.n_loo_), "n_test": res.test.n,
        "n_cases": {k: len(v) for k, v in res.split.items()},
        "select": res.recipe.grnn.select, "per_output": res.recipe.grnn.per_output,
        "search": {label: {k: v for k, v in info.items() if not k.startswith("scan")}
                   for label, info in zip(res.outputs if est.sigma_.shape[0] > 1 else ["all"], est.selection_)},
        "evaluate": {n: {"outputs": {k: {"r2": e.r2[k], "rmse": e.rmse[k]} for k in e.outputs},
                         "min_r2": min(e.r2.values()), "max_rmse": max(e.rmse.values()), "n": e.n}
                     for n, e in res.evaluate.items()},
        "comparison": {row["name"]: {k: v for k, v in row.items() if k not in ("name", "set")} for row in res.comparison},
    }
    return out


def _warnings(res: GRNNFit, ctx) -> None:
    est = res.model.estimator
    if res.recipe.grnn.select != "none" and not est.selection_:
        ctx.warn("sigma_not_selected", f"σ was not chosen by leave-one-out ({est.centres_.shape[0]} points are too few): "
                 f"the GRNN uses the recipe's sigma = {res.recipe.grnn.sigma}")
    for i, info in enumerate(est.selection_):
        if info["status"] != "ok":
            ctx.warn("sigma_search", f"the σ search (row {i}) stopped with {info['status']!r}; the best LOO point found is used "
                     f"(LOO error {info['loo_mse']:.3g}, ≤ its start's {info['loo_mse_start']:.3g})", degrades=False)
    if est.selection_ and est.n_loo_ < est.centres_.shape[0]:
        ctx.warn("sigma_on_subsample", f"σ was chosen on {est.n_loo_} of the {est.centres_.shape[0]} fitting points "
                 f"([grnn] loo_points); all of them are centres", degrades=False)
    lo, hi = res.recipe.grnn.sigma_bounds
    for i, row in enumerate(est.sigma_):
        at = [res.inputs[k] for k, s in enumerate(row) if s >= BOUND_SHARE * hi or s <= lo / BOUND_SHARE]
        if at and est.selection_:
            ctx.warn("sigma_at_bound", f"σ of {', '.join(at)} is at a search bound {res.recipe.grnn.sigma_bounds}: at the upper "
                     "bound the GRNN ignores that input (the data do not resolve its effect)", degrades=False)


def _compare(res: GRNNFit, variant, ctx) -> dict:
    """A ``[[compare]]`` variant fitted on the same split: its headline row, or ``status = "failed"``
    with the message (and a warning), as the shared layer's comparisons do."""
    row = {"name": variant.name, "set": variant.set}
    try:
        other = fit(res.recipe.compared(variant), ctx.store, dataset=res.dataset)
    except TmscalError as exc:
        ctx.warn("comparison_failed", f"[[compare]] {variant.name!r} failed: {exc}")
        return {**row, "status": "failed", "message": str(exc)}
    row.update({"status": "ok", **headline(other),
                "outputs": {k: {"r2_test": other.test.r2[k], "rmse_test": other.test.rmse[k]} for k in other.outputs}})
    row["delta_min_r2_test"] = headline(res)["min_r2_test"] - row["min_r2_test"]
    return row


@runner("grnn")
def run_grnn(recipe: GRNNRecipe, ctx):
    """The ``grnn`` runner: fit and test, the ``[evaluate]`` datasets, the ``[[compare]]`` variants, the artifact, the report."""
    from tmscal.identify.grnn.report import document

    res = fit(recipe, ctx.store)
    for name in recipe.evaluate.datasets:
        ds = load_like(name, res.inputs + res.outputs, res.units, "GRNN", ctx.store)
        res.evaluate[name] = evaluate_on(res, ds)
        other = other_plant(res.dataset, ds)
        if other:
            ctx.warn("evaluate_other_plant", other, degrades=False)
    res.comparison = [_compare(res, variant, ctx) for variant in recipe.compare]
    _warnings(res, ctx)
    if ctx.artifacts is not None:
        res.model.save(ctx.artifacts / "grnn.json")
    return metrics(res), document(res), {"name": res.dataset.name, "sha256": res.dataset.content_sha256()}
