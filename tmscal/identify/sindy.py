"""``tmscal identify`` with ``kind = "sindy"``: the thesis's pipeline, with stability-aware selection
and simulation-error refinement.

Stages (each with a progress bar): cut the dataset into train / validation / test pieces;
filter and differentiate each piece; find fixed relations among the outputs; fit the output
equations; sweep λ for the state equations; refine each λ's model on training segments;
free-run every validation piece with the sparse and the refined model of each λ; select, among
the models that diverge on **no** validation piece, the one with the least validation error
(fewer terms on a tie); do the same per configuration when the recipe asks, and keep the
better of global and switched models; free-run the test pieces, and the pieces of the
``[evaluate]`` datasets. Test errors are reported, never used to choose.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tmscal.data import store
from tmscal.errors import ConfigError, TmscalError
from tmscal.identify import evaluate as E
from tmscal.identify import structure as S
from tmscal.identify.input_lags import apply_lags, choose_lags
from tmscal.identify.pieces import Piece, cut, preprocess, resolve_roles, whole_cases
from tmscal.identify.estimate import Case
from tmscal.identify.refine import refine
from tmscal.identify.sindy_model import SindyModel
from tmscal.identify.sindy_recipe import SindyRecipe
from tmscal.identify.sparse_fit import FitSetup, build_library, canonical_units, fit_models, is_flow, is_temperature, rescales_for
from tmscal.parallel import Executor
from tmscal.progress import of
from tmscal.recipes import runner, set_dotted, validate


REFINE_MAX_CASES = 60
"""Training pieces the refinement draws its segments from (all when fewer)."""

LAG_MAX_CASES = 60
"""Training pieces the actuator lags are chosen on (half as many validation pieces; all when fewer)."""

STABILITY_TRAIN_CASES = 60
"""Training pieces every candidate is also free-run on: a divergence there rejects it like one
on validation (more conditions seen than validation alone holds)."""


@dataclass
class Option:
    """One model of the sweep for one group: a λ, sparse or refined, and its validation errors."""

    group: object
    threshold: float
    stage: str  # "sparse" | "per-state λ" | "refined"
    model: SindyModel
    runs: list
    n_diverged: int
    score: float
    n_active: int
    refine: dict | None = None
    n_diverged_train: int = 0

    @property
    def key(self):
        # stability first (validation and a sample of training pieces), then validation error, then size
        return (self.n_diverged + self.n_diverged_train, self.score if np.isfinite(self.score) else np.inf, self.n_active)

    @property
    def lam(self):
        """The threshold, or one per state for the per-state-λ model."""
        return self.model.meta.get("threshold", self.threshold)


@dataclass
class Selection:
    """The chosen model set of one candidate kind (global or per configuration)."""

    kind: str
    models: dict
    options: dict  # group -> chosen Option
    validation: E.SetErrors
    score: float

    @property
    def key(self):
        return (self.validation.n_diverged, self.score if np.isfinite(self.score) else np.inf,
                sum(m.n_active for m in self.models.values()))


@dataclass
class SindyResult:
    """Everything a SINDy run found (the report and the metrics are built from it)."""

    recipe: SindyRecipe
    dataset: object
    roles: object
    units: dict
    pieces: dict
    setup: FitSetup
    sweep: list  # all Options of all candidate kinds, for the tables
    candidates: list  # Selection per kind
    selected: Selection
    attribute: str | None
    sets: dict  # "train" / "validation" / "test" -> SetErrors
    extrapolation: dict = field(default_factory=dict)
    comparison: list = field(default_factory=list)
    relations: list = field(default_factory=list)
    correlation: tuple | None = None
    reduction: object = None
    output_thresholds: dict = field(default_factory=dict)
    stage_s: dict = field(default_factory=dict)
    state_scale: dict = field(default_factory=dict)
    input_lags: dict = field(default_factory=dict)  # channel -> τ (s) the model's inputs are lagged by
    lag_history: list = field(default_factory=list)


def _validate(job: tuple) -> tuple[list, np.ndarray, int]:
    """Full free runs of the validation pieces, each state's decoupled free-run RMSE, and the
    number of divergences on the training pieces given."""
    model, validation, train = job
    return E.free_run_batch((model, validation)), E.decoupled_rmse(model, validation), _divergences(model, train)


def _divergences(model: SindyModel, pieces: list[Piece]) -> int:
    return sum(not r.ok for r in E.free_run_batch((model, pieces)))


def _refine(model: SindyModel, cases: list[Case], spec, seed: int):
    """:func:`~tmscal.identify.refine.refine` with the recipe's settings (segments in seconds)."""
    dt = float(cases[0].t[1] - cases[0].t[0])
    return refine(model, cases, segment_samples=max(2, int(round(spec.segment_s / dt)) + 1),
                  n_segments=spec.n_segments, seed=seed, max_iter=spec.max_iter, ridge=spec.ridge)


def _refine_job(job: tuple) -> tuple[dict, SindyModel | None]:
    """Refine one sparse model on segments of the training cases (all states together)."""
    model, cases, spec, seed = job
    try:
        res = _refine(model, cases, spec, seed)
    except TmscalError as exc:
        return {"status": "failed", "message": str(exc)}, None
    return res.to_dict(), res.model


def _refine_state(job: tuple) -> tuple[int, dict, np.ndarray | None]:
    """Refine state ``j``'s equation alone, the other states fed from measurements."""
    model, j, pieces, spec, seed = job
    others = [k for k in range(len(model.states)) if k != j]
    cases = [Case(p.t, p.x[:, [j]], p.u, np.hstack([p.x[:, others], p.d]), p.name) for p in pieces]
    try:
        res = _refine(E.decoupled(model, j), cases, spec, seed + j)
    except TmscalError as exc:
        return j, {"status": "failed", "message": str(exc)}, None
    return j, res.to_dict(), res.model.coef[:, 0]


def refine_decoupled(model: SindyModel, pieces: list[Piece], spec, seed: int, executor, progress, label) -> tuple[dict, SindyModel | None]:
    """Refine each state's equation on its own free-run error over training segments, with the
    other states as measured (one small problem per state, in parallel), and assemble the model.

    A state whose refinement fails keeps its sparse-fit coefficients; None if all fail.
    """
    jobs = [(model, j, pieces, spec, seed) for j in range(len(model.states)) if model.active[:, j].any()]
    coef = model.coef.copy()
    per_state = {}
    for j, info, c in executor.map(_refine_state, jobs, progress, label):
        per_state[model.state_names[j]] = info
        if c is not None:
            coef[:, j] = c
    ok = [i for i in per_state.values() if i["status"] != "failed"]
    info = {
        "status": "refined" if ok else "failed", "mode": "decoupled", "states": per_state,
        "iterations": sum(i.get("iterations", 0) for i in ok), "wall_s": sum(i.get("wall_s", 0.0) for i in ok),
        "n_segments": spec.n_segments, "segment_samples": ok[0]["segment_samples"] if ok else None,
        "rmse_before": [per_state.get(n, {}).get("rmse_before", [None])[0] for n in model.state_names],
        "rmse_after": [per_state.get(n, {}).get("rmse_after", [None])[0] for n in model.state_names],
    }
    return info, (model._replace(coef=coef) if ok else None)


def _option(group, threshold, stage, model, runs, validation, setup, scale, info=None, n_train=0) -> Option:
    """An option with its validation score (``runs``: its free runs of ``validation``, in order)."""
    err = E.errors(validation, runs, setup.roles.states, setup.roles.outputs, setup.units)
    return Option(group, threshold, stage, model, runs, err.n_diverged, E.score(err, scale), model.n_active, info, n_train)


def _sample(pieces: list, limit: int, seed: int) -> list:
    """A seeded sample of at most ``limit`` pieces, in their order."""
    rng = np.random.default_rng(seed)
    idx = sorted(rng.choice(len(pieces), size=min(limit, len(pieces)), replace=False)) if pieces else []
    return [pieces[i] for i in idx]


def _per_state(models: list[SindyModel], rmse: np.ndarray, thresholds) -> SindyModel:
    """The model whose state ``j`` takes the equation of the λ with the least decoupled RMSE."""
    best = np.argmin(rmse, axis=0)
    coef = np.column_stack([models[b].coef[:, j] for j, b in enumerate(best)])
    base = models[0]
    return base._replace(coef=coef, active=coef != 0,
                         meta={**base.meta, "threshold": [float(thresholds[b]) for b in best], "lambda": "per state"})


def _sweep_group(setup, group, train, validation, recipe, executor, progress, scale, base=None):
    models, contraction, out_thr = fit_models(setup, train, validation, base)
    thresholds = recipe.optimizer.thresholds
    where = "" if group is None else f" [{group}]"
    probe = _sample(train, STABILITY_TRAIN_CASES, recipe.seed)
    checked = executor.map(_validate, [(m, validation, probe) for m in models], progress, f"λ sweep{where}")
    options = [_option(group, t, "sparse", m, runs, validation, setup, scale, n_train=k)
               for t, m, (runs, _, k) in zip(thresholds, models, checked)]
    if len(models) > 1:
        mixed = _per_state(models, np.array([d for _, d, _ in checked]), thresholds)
        options.append(_option(group, float("nan"), "per-state λ", mixed, E.free_run_batch((mixed, validation)),
                               validation, setup, scale, n_train=_divergences(mixed, probe)))
    spec = recipe.refine
    best = min(options, key=lambda o: o.key)
    if not (spec.enabled and best.n_active and train):
        return options, out_thr
    if spec.mode == "coupled" and best.n_active > spec.max_terms:
        best.refine = {"status": "skipped", "message": f"{best.n_active} active terms > refine.max_terms = {spec.max_terms}"}
        return options, out_thr
    if spec.mode == "decoupled":
        info, refined = refine_decoupled(best.model, _sample(train, REFINE_MAX_CASES, recipe.seed), spec, recipe.seed,
                                         executor, progress, f"refine per state{where}")
    else:
        cases = [Case(p.t, p.x, p.u, p.d, p.name) for p in _sample(train, REFINE_MAX_CASES, recipe.seed)]
        (info, refined), = executor.map(_refine_job, [(best.model, cases, spec, recipe.seed)], progress, f"refine{where}")
    best.refine = info
    if refined is not None and contraction is not None:
        coef, rows = contraction.project(refined.coef)
        refined = refined._replace(coef=coef, active=coef != 0)
        info["constraints"] = [r.to_dict() if r is not None else None for r in rows]
    if refined is not None:
        options.append(_option(group, best.threshold, "refined", refined, E.free_run_batch((refined, validation)),
                               validation, setup, scale, info, n_train=_divergences(refined, probe)))
    return options, out_thr


def pick(options: list[Option], prefer: str = "validation") -> Option:
    """The option of least :attr:`Option.key` (no divergence, then validation score, then size);
    with ``prefer = "refined"`` the refined one instead, unless it diverges more often than that."""
    best = min(options, key=lambda o: o.key)
    refined = [o for o in options if o.stage == "refined" and o.key[0] <= best.key[0]]
    return refined[0] if prefer == "refined" and refined else best


def _select(kind, groups, options_by_group, validation_by_group, setup, scale, prefer="validation") -> Selection:
    chosen = {g: pick(options_by_group[g], prefer) for g in groups}
    pieces = [p for g in groups for p in validation_by_group[g]]
    runs = [r for g in groups for r in chosen[g].runs]
    err = E.errors(pieces, runs, setup.roles.states, setup.roles.outputs, setup.units)
    return Selection(kind, {g: o.model for g, o in chosen.items()}, chosen, err, E.score(err, scale))


def select_model(recipe: SindyRecipe, setup: FitSetup, pieces: dict, executor: Executor, progress, scale):
    """Sweep, refine, validate and select over the recipe's candidate kinds."""
    sweep, candidates, out_thr, per_group = [], [], {}, {}
    train, val = pieces["train"], pieces["validation"]
    for kind in (k for k in recipe.models.candidates if k != "switched"):
        if kind == "global":
            groups = [None]
            tr, va = {None: train}, {None: val}
        else:
            attr = recipe.models.attribute
            missing = [p.name for p in train + val if attr not in p.attrs]
            if missing:
                raise ConfigError(f"models.candidates has per_configuration, but case {missing[0]!r} has no attribute {attr!r}")
            groups = sorted({p.attrs[attr] for p in train})
            tr = {g: [p for p in train if p.attrs[attr] == g] for g in groups}
            va = {g: [p for p in val if p.attrs[attr] == g] for g in groups}
            lonely = [g for g in groups if not va[g]]
            if lonely:
                raise ConfigError(f"per_configuration: no validation case for {attr} = {lonely[0]!r}")
        base = None
        if kind == "per_configuration" and recipe.models.borrow and "global" in per_group:
            base = candidates[0].models[None].coef
        opts = {}
        for g in groups:
            opts[g], out_thr[g] = _sweep_group(setup, g, tr[g], va[g], recipe, executor, progress, scale, base)
            sweep += opts[g]
        candidates.append(_select(kind, groups, opts, va, setup, scale, recipe.refine.prefer))
        per_group[kind] = (groups, opts, va)
    if "switched" in recipe.models.candidates:
        candidates.append(_switched(per_group, val, setup, scale, recipe.refine.prefer))
    best = min(candidates, key=lambda c: c.key)
    return best, candidates, sweep, out_thr


def _switched(per_group: dict, val: list[Piece], setup, scale, prefer) -> Selection:
    """Per configuration, the better on that configuration's validation pieces of its own model
    and the global models (a configuration with little data may be better served by the model
    fitted on all of them)."""
    groups, opts, va = per_group["per_configuration"]
    global_opts = per_group["global"][1][None]
    options = {}
    for g in groups:
        idx = [i for i, p in enumerate(val) if any(p is q for q in va[g])]
        as_group = [_option(g, o.threshold, f"global {o.stage}", o.model, [o.runs[i] for i in idx], va[g], setup, scale,
                            o.refine, o.n_diverged_train) for o in global_opts]
        options[g] = opts[g] + as_group
    return _select("switched", groups, options, va, setup, scale, prefer)


def _evaluate(models, attribute, pieces, setup, executor, progress, label) -> E.SetErrors:
    groups: dict = {}
    for i, p in enumerate(pieces):
        groups.setdefault(id(E.model_for(models, attribute, p)), []).append(i)
    jobs, order = [], []
    n_batches = max(1, 2 * executor.jobs)
    for idx in groups.values():
        m = E.model_for(models, attribute, pieces[idx[0]])
        for chunk in np.array_split(np.array(idx), min(n_batches, len(idx))):
            jobs.append((m, [pieces[i] for i in chunk], True))
            order += list(chunk)
    runs_nested = executor.map(E.free_run_batch, jobs, progress, label)
    runs = [None] * len(pieces)
    for i, r in zip(order, (r for batch in runs_nested for r in batch)):
        runs[i] = r
    return E.errors(pieces, runs, setup.roles.states, setup.roles.outputs, setup.units)


def _structure(recipe, roles, pieces):
    train = pieces["train"]
    relations = []
    if recipe.structure.relations and roles.outputs:
        Y = np.vstack([p.y_raw for p in train])
        relations = S.find_linear_relations(Y, roles.outputs, min_r2=recipe.structure.min_r2)
    names = [*roles.states, *roles.outputs]
    X = np.vstack([np.hstack([p.x_raw, p.y_raw]) for p in train])
    corr = S.correlation_matrix(X, names)
    reduction = None
    if len(roles.states) > 1:
        reduction = S.reduce_states(np.vstack([p.x_raw for p in train]), roles.states,
                                    threshold=recipe.structure.reduce_threshold,
                                    X_eval=np.vstack([p.x_raw for p in pieces["validation"]]))
    return relations, corr, reduction


def _setup(recipe: SindyRecipe, ds, roles, train, relations) -> FitSetup:
    units = canonical_units(ds, roles)
    xud = [*roles.states, *roles.inputs, *roles.disturbances]
    library = build_library(recipe.library, [*xud, *roles.outputs], xud)
    output_library = build_library(recipe.output_library, xud, xud)
    return FitSetup(
        roles=roles, units=units, library=library, output_library=output_library,
        rescales=rescales_for(recipe.scaling, roles, units, train), optimizer=recipe.optimizer,
        normalize_columns=recipe.scaling.normalize_columns, normalize_targets=recipe.scaling.normalize_targets,
        relations=relations if recipe.structure.use_relations else [], stability=recipe.stability,
    )


def identify(recipe: SindyRecipe, executor: Executor | None = None, progress=None, *, compare: bool = True, store_dir=None) -> SindyResult:
    """Run the whole pipeline of ``recipe``.

    Parameters
    ----------
    recipe : SindyRecipe
    executor : Executor, optional
        Runs the λ sweep's refinement and free runs, and the test free runs (serial by default).
    progress : Progress, optional
    compare : bool
        Also fit the recipe's ``[[compare]]`` variants.
    store_dir : path, optional
        The dataset store (default: the working store, then the shipped datasets).

    Returns
    -------
    SindyResult
    """
    executor = executor or Executor()
    stage_s = {}
    t0 = time.perf_counter()
    if not recipe.dataset:
        raise ConfigError(f"recipe {recipe.name!r} names no dataset; give --dataset NAME")
    ds = store.load(recipe.dataset, store_dir)
    roles = resolve_roles(ds, recipe.channels)
    pieces = cut(ds, roles, recipe.split, recipe.seed)
    with of(progress).task("filter and derivatives", total=3) as advance:
        for s in ("train", "validation", "test"):
            preprocess(pieces[s], roles, recipe.filter, recipe.derivatives)
            advance(1)
    stage_s["preprocess"] = time.perf_counter() - t0
    relations, corr, reduction = _structure(recipe, roles, pieces)
    setup = _setup(recipe, ds, roles, pieces["train"], relations)
    lags, lag_history = {}, []
    if recipe.input_lags.channels:
        t_lag = time.perf_counter()
        lags, lag_history = choose_lags(setup, _sample(pieces["train"], LAG_MAX_CASES, recipe.seed),
                                        _sample(pieces["validation"], LAG_MAX_CASES // 2, recipe.seed), recipe.input_lags, progress)
        for s in ("train", "validation", "test"):
            apply_lags(pieces[s], roles.inputs, lags)
        stage_s["input_lags"] = time.perf_counter() - t_lag
    train_x = np.vstack([p.x_raw for p in pieces["train"]])
    spread = train_x.std(axis=0)
    scale = {s: float(spread[j]) if spread[j] > 0 else 1.0 for j, s in enumerate(roles.states)}

    t1 = time.perf_counter()
    best, candidates, sweep, out_thr = select_model(recipe, setup, pieces, executor, progress, scale)
    stage_s["select"] = time.perf_counter() - t1
    attribute = None if best.kind == "global" else recipe.models.attribute

    t2 = time.perf_counter()
    sets = {}
    for s in ("validation", "test", "train"):
        sets[s] = _evaluate(best.models, attribute, pieces[s], setup, executor, progress, f"free run: {s}")
    stage_s["evaluate"] = time.perf_counter() - t2
    for m in best.models.values():
        m.meta["input_lags_s"] = lags

    result = SindyResult(recipe, ds, roles, setup.units, pieces, setup, sweep, candidates, best, attribute, sets,
                         relations=relations, correlation=corr, reduction=reduction, output_thresholds=out_thr,
                         state_scale=scale, input_lags=lags, lag_history=lag_history)
    t3 = time.perf_counter()
    for name in recipe.evaluate.datasets:
        result.extrapolation[name] = evaluate_on(result, name, executor, progress, store_dir)
    stage_s["extrapolation"] = time.perf_counter() - t3
    if compare:
        t4 = time.perf_counter()
        result.comparison = [compare_variant(recipe, v, executor, progress, store_dir) for v in recipe.compare]
        _deltas(result)
        stage_s["compare"] = time.perf_counter() - t4
    stage_s["total"] = time.perf_counter() - t0
    result.stage_s = stage_s
    return result


def evaluate_on(result: SindyResult, name: str, executor, progress, store_dir=None) -> E.SetErrors:
    """Free-run the selected model on every case of dataset ``name`` (fitted elsewhere)."""
    ds = store.load(name, store_dir)
    roles = result.roles
    missing = [c for c in roles.all if c not in ds.channel_names]
    if missing:
        raise ConfigError(f"[evaluate] dataset {name!r} lacks the model's channels {missing}")
    for c in roles.all:
        if ds.channel(c).unit != result.units[c]:
            raise ConfigError(f"[evaluate] dataset {name!r}: channel {c!r} is in {ds.channel(c).unit}, the model's in {result.units[c]}")
    pieces = whole_cases(ds, roles)
    preprocess(pieces, roles, result.recipe.filter, result.recipe.derivatives)
    if result.input_lags:
        apply_lags(pieces, roles.inputs, result.input_lags)
    return _evaluate(result.selected.models, result.attribute, pieces, result.setup, executor, progress, f"free run: {name}")


def compare_variant(recipe: SindyRecipe, variant, executor, progress, store_dir=None) -> dict:
    """Fit a ``[[compare]]`` variant of ``recipe`` on the same split; its validation and test errors."""
    data = recipe.model_dump(mode="json", exclude={"compare", "evaluate", "acceptance"})
    for key, value in variant.set.items():
        set_dotted(data, key, value, f"[[compare]] {variant.name}: {key}")
    vr = validate(SindyRecipe, {**data, "compare": [], "evaluate": {"datasets": []}}, f"[[compare]] {variant.name!r}")
    vr.name = f"{recipe.name}:{variant.name}"
    res = identify(vr, executor, progress, compare=False, store_dir=store_dir)
    row = {"name": variant.name, "set": variant.set}
    row.update(headline(res))
    return row


def _deltas(result: SindyResult) -> None:
    """Each comparison row's test errors minus this recipe's (positive: this recipe is better)."""
    h = headline(result)
    for row in result.comparison:
        for k in ("mean_test_sim_rmse_temperature", "max_test_sim_rmse_temperature", "mean_test_sim_smape_flow"):
            a, b = row.get(k), h.get(k)
            row[f"delta_{k}"] = a - b if a is not None and b is not None and np.isfinite(a) and np.isfinite(b) else None


def _pooled(err: E.SetErrors, channels: list[str], what: str) -> tuple[float, float]:
    vals = [getattr(err, what)[c] for c in channels]
    vals = [v for v in vals if np.isfinite(v)]
    return (float(np.mean(vals)), float(np.max(vals))) if vals else (float("nan"), float("nan"))


def set_summary(err: E.SetErrors, units: dict) -> dict:
    """Top-level figures of one set: temperatures' RMSE (mean, max), flows' SMAPE, divergences."""
    temps = [c for c in err.channels if is_temperature(units[c])]
    flows = [c for c in err.channels if is_flow(units[c])]
    mean_t, max_t = _pooled(err, temps, "rmse")
    mean_f, max_f = _pooled(err, flows, "smape")
    worst = None
    if np.isfinite(err.case_rmse).any() and temps:
        cols = [err.channels.index(c) for c in temps]
        sub = np.where(np.isfinite(err.case_rmse[:, cols]), err.case_rmse[:, cols], -np.inf)
        i, j = np.unravel_index(int(np.argmax(sub)), sub.shape)
        worst = {"case": err.names[i], "channel": temps[j], "rmse": float(sub[i, j])}
    return {"mean_sim_rmse_temperature": mean_t, "max_sim_rmse_temperature": max_t,
            "mean_sim_smape_flow": mean_f, "max_sim_smape_flow": max_f,
            "n_diverged": err.n_diverged, "n_cases": len(err.names), "worst_case_temperature": worst}


def _worst(summaries: list[dict]) -> dict:
    """The worst of several datasets' figures: divergences summed, errors their maximum (so a
    recipe's acceptance holds whatever ``[evaluate] datasets`` is set to)."""
    def worst(key):
        vals = [s[key] for s in summaries if s[key] is not None and np.isfinite(s[key])]
        return max(vals) if vals else None

    return {"n_diverged": sum(s["n_diverged"] for s in summaries), "n_cases": sum(s["n_cases"] for s in summaries),
            **{k: worst(k) for k in ("mean_sim_rmse_temperature", "max_sim_rmse_temperature", "mean_sim_smape_flow")}}


def headline(res: SindyResult) -> dict:
    """The selection and the headline errors (also one row of the model comparison)."""
    test, val = set_summary(res.sets["test"], res.units), set_summary(res.sets["validation"], res.units)
    sel = res.selected
    return {
        "model_selected": sel.kind,
        "lambda_selected": {str(g): o.lam for g, o in sel.options.items()} if sel.kind != "global" else sel.options[None].lam,
        "stage_selected": {str(g): o.stage for g, o in sel.options.items()} if sel.kind != "global" else sel.options[None].stage,
        "n_active_terms": int(sum(m.n_active for m in sel.models.values())),
        "validation_score": sel.score,
        "mean_test_sim_rmse_temperature": test["mean_sim_rmse_temperature"],
        "max_test_sim_rmse_temperature": test["max_sim_rmse_temperature"],
        "mean_test_sim_smape_flow": test["mean_sim_smape_flow"],
        "n_diverged_test": test["n_diverged"],
        "n_diverged_validation": val["n_diverged"],
        "mean_validation_sim_rmse_temperature": val["mean_sim_rmse_temperature"],
    }


def metrics(res: SindyResult) -> dict:
    """``summary.json`` metrics (the keys issue 5 names, and the per-channel figures)."""
    out = headline(res)
    out["states"] = {}
    for c in [*res.roles.states, *res.roles.outputs]:
        entry = {}
        for s, err in res.sets.items():
            entry[f"{s}_sim_rmse"] = err.rmse[c]
            entry[f"{s}_sim_smape"] = err.smape[c]
            if c in err.deriv_rmse:
                entry[f"{s}_deriv_rmse"] = err.deriv_rmse[c]
        out["states"][c] = entry
    out["sets"] = {s: set_summary(err, res.units) for s, err in res.sets.items()}
    out["extrapolation"] = {n: set_summary(err, res.units) for n, err in res.extrapolation.items()}
    if res.extrapolation:
        out["extrapolation_all"] = _worst(list(out["extrapolation"].values()))
    out["relations"] = [r.text() for r in res.relations]
    out["input_lags_s"] = res.input_lags
    out["comparison"] = {row["name"]: {k: v for k, v in row.items() if k not in ("name", "set")} for row in res.comparison}
    out["wall_s"] = res.stage_s
    return out


@runner("sindy")
def run_sindy(recipe: SindyRecipe, ctx):
    """The ``sindy`` runner: identify, save the selected models, build the report."""
    from tmscal.identify.sindy_report import document

    res = identify(recipe, ctx.executor, ctx.progress, store_dir=ctx.store)
    if ctx.artifacts is not None:
        for g, m in res.selected.models.items():
            m.save(ctx.artifacts / ("model.json" if g is None else f"model-{g}.json"))
        # the candidates not selected too (a controller may want the global model of a switched run)
        for sel in res.candidates:
            if sel is not res.selected:
                for g, m in sel.models.items():
                    m.save(ctx.artifacts / "candidates" / sel.kind / ("model.json" if g is None else f"model-{g}.json"))
    return metrics(res), document(res), {"name": res.dataset.name, "sha256": res.dataset.content_sha256()}
