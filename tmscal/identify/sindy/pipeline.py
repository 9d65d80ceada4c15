"""``tmscal identify`` with ``kind = "sindy"``: the thesis's pipeline, with stability-aware selection,
simulation-error refinement and a refit on train + validation, as an identify kind of the shared
layer (:mod:`tmscal.identify.runner`, which adds the ladder, evaluation datasets, comparisons,
baselines and the shared report).

:meth:`SindyKind.select` (per recipe or ladder rung): read what the recipe leaves ``"auto"``
from the data's scales; filter and differentiate each piece; find fixed relations among the
outputs; choose the actuator lags; fit the output equations; sweep λ for the state equations;
refine the best λ's model on free-run error over training segments (from the sparse fit and/or a
relaxation start, at one or more horizons); free-run every validation piece with each model;
select, among the models that diverge on **no** validation piece, the one with the least
validation error (fewer terms on a tie); do the same per configuration when the recipe asks, and
keep the better of global and switched models. :meth:`SindyKind.finish`: fit the chosen
structure again on train + validation (``split.refit``) and free-run the train and test pieces.
Test errors are reported, never used to choose. What failed or was replaced on the way is an
:class:`~tmscal.identify.runner.IdentifyWarning` of the candidate or the result.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from tmscal.errors import ConfigError, TmscalError
from tmscal.identify import evaluate as E
from tmscal.identify import runner as RN
from tmscal.identify import scales as SC
from tmscal.identify.estimate import Case
from tmscal.identify.pieces import Piece, preprocess
from tmscal.identify.runner import Data, Identified, IdentifyWarning
from tmscal.identify.sindy import structure as S
from tmscal.identify.sindy.input_filters import apply_filters, filter_plan, filtered_roles
from tmscal.identify.sindy.input_lags import apply_lags, choose_lags
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.recipe import SindyRecipe
from tmscal.identify.sindy.refine import refine
from tmscal.identify.sindy.sparse_fit import (
    FitSetup, build_library, contraction_for, fit_models, fit_outputs, physics_families, physics_replaces,
    relaxation_start, rescales_for,
)
from tmscal.models.simulate import simulate
from tmscal.parallel import Executor
from tmscal.progress import of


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
    stage: str  # "sparse" | "per-state λ" | "refined" (| "global ..." in a switched set)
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
class SindyCandidate:
    """One recipe (or ladder rung) fitted and selected on validation, before the refit
    (a :class:`~tmscal.identify.runner.Candidate`)."""

    recipe: SindyRecipe
    data: Data
    pieces: dict
    setup: FitSetup
    judge: E.Judge
    sweep: list
    candidates: list
    selected: Selection
    attribute: str | None
    out_thr: dict
    scale: dict
    input_lags: dict
    lag_history: list
    relations: list
    correlation: tuple | None
    reduction: object
    auto: dict
    stage_s: dict
    warnings: list

    @property
    def key(self) -> tuple:
        return self.selected.key

    @property
    def validation_blocks(self) -> np.ndarray:
        """The score of each window of the selected models' validation free runs."""
        return E.block_scores(self.selected.validation, self.scale)

    def ladder_row(self) -> dict:
        sel = self.selected
        return {"n_active_terms": sum(m.n_active for m in sel.models.values()), "n_diverged_validation": sel.validation.n_diverged,
                "validation_score": sel.score, "stage": ", ".join(sorted({o.stage for o in sel.options.values()})),
                "validation_sim_rmse": dict(sel.validation.rmse), "input_lags_s": self.input_lags,
                "validation_window_scores": [float(f"{v:.4g}") for v in self.validation_blocks]}


@dataclass
class SindyResult(Identified):
    """Everything a SINDy run found (the report and the metrics are built from it)."""

    setup: FitSetup | None = None
    sweep: list = field(default_factory=list)  # all Options of all candidate kinds, for the tables
    candidates: list = field(default_factory=list)  # Selection per kind
    selected: Selection | None = None
    relations: list = field(default_factory=list)
    correlation: tuple | None = None
    reduction: object = None
    output_thresholds: dict = field(default_factory=dict)
    state_scale: dict = field(default_factory=dict)
    input_lags: dict = field(default_factory=dict)  # channel -> τ (s) the model's inputs are lagged by
    lag_history: list = field(default_factory=list)
    auto: dict = field(default_factory=dict)  # recipe key -> the value read from the data

    @property
    def scales(self) -> SC.Scales:
        return self.data.scales


# --- SINDy's decoupled per-state free runs ----------------------------------------------------
def decoupled(model: SindyModel, j: int) -> SindyModel:
    """State ``j``'s equation alone, the other states read as measured disturbances."""
    others = [s for k, s in enumerate(model.states) if k != j]
    return SindyModel(
        terms=model.terms, coef=model.coef[:, [j]], active=model.active[:, [j]], states=[model.states[j]],
        inputs=model.inputs, disturbances=[*others, *model.disturbances], outputs=model.outputs,
        output_terms=model.output_terms, output_coef=model.output_coef, output_active=model.output_active,
        rescales=model.rescales,
    )


def decoupled_rmse(model: SindyModel, pieces: list[Piece]) -> np.ndarray:
    """Per state, the free-run RMSE of its equation alone (other states measured), pooled over
    ``pieces``; ``inf`` where it diverges on any piece (so a λ can be chosen per state).

    Returns
    -------
    ndarray, shape (n_x,)
    """
    n_x = len(model.states)
    out = np.zeros(n_x)
    for j in range(n_x):
        sub = decoupled(model, j)
        m = sub.to_model(f"decoupled_{model.state_names[j]}")
        others = [k for k in range(n_x) if k != j]
        sse, n = 0.0, 0
        for p in pieces:
            res = simulate(m, p.t, p.x[:1, j], p.u, np.hstack([p.x[:, others], p.d]))
            if not res.success:
                sse = np.inf
                break
            sse += float(np.sum((res.x[:, 0] - p.x_raw[:, j]) ** 2))
            n += p.n
        out[j] = np.sqrt(sse / n) if np.isfinite(sse) and n else np.inf
    return out


def _validate(job: tuple) -> tuple[list, np.ndarray, int]:
    """Full free runs of the validation pieces, each state's decoupled free-run RMSE, and the
    number of divergences on the training pieces given."""
    model, validation, train, judge = job
    return E.free_run_batch((model, validation, judge)), decoupled_rmse(model, validation), _divergences(model, train, judge)


def _divergences(model: SindyModel, pieces: list[Piece], judge) -> int:
    return sum(not r.ok for r in E.free_run_batch((model, pieces, judge)))


# --- refinement -------------------------------------------------------------------------------
def _refine(model: SindyModel, cases: list[Case], spec, seed: int):
    """:func:`~tmscal.identify.sindy.refine.refine` with the recipe's settings (segments in seconds)."""
    dt = float(cases[0].t[1] - cases[0].t[0])
    try:
        (seg_s, n_seg), = spec.horizons()
        return refine(model, cases, segment_samples=max(2, int(round(seg_s / dt)) + 1),
                      n_segments=n_seg, seed=seed, max_iter=spec.max_iter, ridge=spec.ridge)
    except ConfigError as exc:
        if "samples for one segment" in str(exc):
            raise ConfigError(f"{exc}: lower refine.segment_s (now {seg_s:g} s) or set it to \"auto\"") from None
        raise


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
        res = _refine(decoupled(model, j), cases, spec, seed + j)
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
    failed = {n: i["message"] for n, i in per_state.items() if i["status"] == "failed"}
    info = {
        "status": ("refined" if not failed else "partly failed") if ok else "failed", "mode": "decoupled",
        "states": per_state, "message": "; ".join(f"{n}: {m}" for n, m in failed.items()),
        "iterations": sum(i.get("iterations", 0) for i in ok), "wall_s": sum(i.get("wall_s", 0.0) for i in ok),
        "n_segments": spec.horizons()[0][1], "segment_samples": ok[0]["segment_samples"] if ok else None,
        "rmse_before": [per_state.get(n, {}).get("rmse_before", [None])[0] for n in model.state_names],
        "rmse_after": [per_state.get(n, {}).get("rmse_after", [None])[0] for n in model.state_names],
    }
    return info, (model._replace(coef=coef) if ok else None)


def _refine_model(model, train, spec, seed, contraction, executor, progress, where):
    """Refine ``model`` as the recipe says (coupled or decoupled), projected onto the contraction
    constraints when the fit has them; ``(info, refined or None)``."""
    pieces = _sample(train, REFINE_MAX_CASES, seed)
    if spec.mode == "decoupled":
        info, refined = refine_decoupled(model, pieces, spec, seed, executor, progress, f"refine per state{where}")
    else:
        cases = [Case(p.t, p.x, p.u, p.d, p.name) for p in pieces]
        (info, refined), = executor.map(_refine_job, [(model, cases, spec, seed)], progress, f"refine{where}")
    if refined is not None and contraction is not None:
        coef, rows = contraction.project(refined.coef)
        refined = refined._replace(coef=coef, active=coef != 0)
        info["constraints"] = [r.to_dict() if r is not None else None for r in rows]
    return info, refined


# --- the sweep and the selection --------------------------------------------------------------
def _option(group, threshold, stage, model, runs, validation, judge, scale, info=None, n_train=0) -> Option:
    """An option with its validation score (``runs``: its free runs of ``validation``, in order)."""
    err = E.errors(validation, runs, judge)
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


def _sweep_group(setup, judge, group, train, validation, recipe, executor, progress, scale, tau, base=None):
    models, contraction, out_thr = fit_models(setup, train, validation, base)
    thresholds = recipe.optimizer.thresholds
    where = "" if group is None else f" [{group}]"
    probe = _sample(train, STABILITY_TRAIN_CASES, recipe.seed)
    checked = executor.map(_validate, [(m, validation, probe, judge) for m in models], progress, f"λ sweep{where}")
    options = [_option(group, t, "sparse", m, runs, validation, judge, scale, n_train=k)
               for t, m, (runs, _, k) in zip(thresholds, models, checked)]
    if len(models) > 1:
        mixed = _per_state(models, np.array([d for _, d, _ in checked]), thresholds)
        options.append(_option(group, float("nan"), "per-state λ", mixed, E.free_run_batch((mixed, validation, judge)),
                               validation, judge, scale, n_train=_divergences(mixed, probe, judge)))
    spec = recipe.refine
    best = min(options, key=lambda o: o.key)
    if not (spec.enabled and best.n_active and train):
        return options, out_thr
    if spec.mode == "coupled" and best.n_active > spec.max_terms:
        best.refine = {"status": "skipped", "message": f"{best.n_active} active terms > refine.max_terms = {spec.max_terms}"}
        return options, out_thr
    starts = []
    if "sparse" in spec.starts:
        starts.append(("refined", best))
    if "relaxation" in spec.starts:
        relax = _relaxation_model(setup, train, tau, best.model)
        if relax is not None:
            starts.append(("relaxation refined", replace(best, model=relax, threshold=float("nan"), refine=None)))
    for stage, start in starts:
        for seg_s, n_seg in spec.horizons():
            one = spec.model_copy(update={"segment_s": seg_s, "n_segments": n_seg})
            info, refined = _refine_model(start.model, train, one, recipe.seed, contraction, executor, progress, where)
            info["segment_s"] = seg_s
            if start.refine is None or start.refine.get("status") == "failed":
                start.refine = info  # what the sweep table shows of the start's refinement
            if refined is not None:
                options.append(_option(group, start.threshold, stage, refined, E.free_run_batch((refined, validation, judge)),
                                       validation, judge, scale, info, n_train=_divergences(refined, probe, judge)))
            elif stage != "refined":
                options.append(replace(start, stage=f"{stage} (failed)", score=float("inf"), n_diverged=len(validation),
                                       refine=info))
    return options, out_thr


def _relaxation_model(setup, train, tau, like: SindyModel) -> SindyModel | None:
    """The relaxation start (:func:`~tmscal.identify.sindy.sparse_fit.relaxation_start`) as a model with
    ``like``'s output equations, or None when the library lacks its terms."""
    coef = relaxation_start(setup, train, tau)
    if coef is None:
        return None
    return like._replace(coef=coef, active=coef != 0, meta={**like.meta, "threshold": "relaxation", "lambda": None})


def pick(options: list[Option], prefer: str = "validation") -> Option:
    """The option of least :attr:`Option.key` (no divergence, then validation score, then size);
    with ``prefer = "refined"`` the best refined one instead, unless it diverges more often than that."""
    best = min(options, key=lambda o: o.key)
    refined = [o for o in options if o.stage in REFINED_STAGES and o.key[0] <= best.key[0]]
    return min(refined, key=lambda o: o.key) if prefer == "refined" and refined else best


REFINED_STAGES = ("refined", "relaxation refined")


def _select(kind, groups, options_by_group, validation_by_group, judge, scale, prefer="validation") -> Selection:
    chosen = {g: pick(options_by_group[g], prefer) for g in groups}
    pieces = [p for g in groups for p in validation_by_group[g]]
    runs = [r for g in groups for r in chosen[g].runs]
    err = E.errors(pieces, runs, judge)
    return Selection(kind, {g: o.model for g, o in chosen.items()}, chosen, err, E.score(err, scale))


def _groups(recipe, kind, train, val):
    if kind == "global":
        return [None], {None: train}, {None: val}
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
    return groups, tr, va


def select_model(recipe: SindyRecipe, setup: FitSetup, judge, pieces: dict, executor: Executor, progress, scale, tau):
    """Sweep, refine, validate and select over the recipe's candidate kinds."""
    sweep, candidates, out_thr, per_group = [], [], {}, {}
    train, val = pieces["train"], pieces["validation"]
    for kind in (k for k in recipe.models.candidates if k != "switched"):
        groups, tr, va = _groups(recipe, kind, train, val)
        base = None
        if kind == "per_configuration" and recipe.models.borrow and "global" in per_group:
            base = candidates[0].models[None].coef
        opts = {}
        for g in groups:
            opts[g], out_thr[g] = _sweep_group(setup, judge, g, tr[g], va[g], recipe, executor, progress, scale, tau, base)
            sweep += opts[g]
        candidates.append(_select(kind, groups, opts, va, judge, scale, recipe.refine.prefer))
        per_group[kind] = (groups, opts, va)
    if "switched" in recipe.models.candidates:
        candidates.append(_switched(per_group, val, judge, scale, recipe.refine.prefer))
    best = min(candidates, key=lambda c: c.key)
    return best, candidates, sweep, out_thr


def _switched(per_group: dict, val: list[Piece], judge, scale, prefer) -> Selection:
    """Per configuration, the better on that configuration's validation pieces of its own model
    and the global models (a configuration with little data may be better served by the model
    fitted on all of them)."""
    groups, opts, va = per_group["per_configuration"]
    global_opts = per_group["global"][1][None]
    options = {}
    for g in groups:
        idx = [i for i, p in enumerate(val) if any(p is q for q in va[g])]
        as_group = [_option(g, o.threshold, f"global {o.stage}", o.model, [o.runs[i] for i in idx], va[g], judge, scale,
                            o.refine, o.n_diverged_train) for o in global_opts]
        options[g] = opts[g] + as_group
    return _select("switched", groups, options, va, judge, scale, prefer)


# --- the refit on train + validation --------------------------------------------------------
def _fit_structure(setup, option: Option, fit_pieces, out_thr, recipe, executor, progress, where, base=None):
    """The chosen option's structure fitted on ``fit_pieces``: a sparse option's regression again
    at its λ (one, or one per state); a refined option's terms refined again on free-run error
    over segments of ``fit_pieces``, from the selected coefficients (so in at most half the
    iterations), at the selected horizon, with the output equations fitted again at their λ."""
    if option.stage.endswith("refined"):
        out_coef, out_active, _ = fit_outputs(setup, fit_pieces, [], out_thr)
        start = option.model._replace(output_coef=out_coef, output_active=out_active)
        spec = recipe.refine.model_copy(update={"max_iter": max(5, recipe.refine.max_iter // 2)})  # from a near optimum
        if option.refine and "segment_s" in option.refine:  # the horizon the selected refinement used
            seg = option.refine["segment_s"]
            spec = spec.model_copy(update={"segment_s": seg, "n_segments": dict(spec.horizons()).get(seg, spec.horizons()[0][1])})
        info, refined = _refine_model(start, fit_pieces, spec, recipe.seed, contraction_for(setup, fit_pieces, out_coef),
                                      executor, progress, f"{where} (refit)")
        return (refined if refined is not None else start), info
    lam = option.lam
    per_state = isinstance(lam, (list, tuple))
    thresholds = sorted(set(lam)) if per_state else [float(lam)]
    sub = replace(setup, optimizer=setup.optimizer.model_copy(update={"thresholds": thresholds}))
    models, _, _ = fit_models(sub, fit_pieces, [], base, output_thresholds=out_thr)
    if not per_state:
        return models[0], None
    coef = np.column_stack([models[thresholds.index(t)].coef[:, j] for j, t in enumerate(lam)])
    return models[0]._replace(coef=coef, active=coef != 0,
                              meta={**models[0].meta, "threshold": list(lam), "lambda": "per state"}), None


def refit(fitted: SindyCandidate, executor, progress) -> tuple[dict, dict, list]:
    """The selected structure of each group fitted on its train + validation pieces.

    A refitted model that diverges on more of those pieces than the selected one is not used
    (the selected one is, with a warning). Returns the final models, what was done, warnings.
    """
    recipe, sel = fitted.recipe, fitted.selected
    train, val = fitted.pieces["train"], fitted.pieces["validation"]
    warnings = []
    info = {"enabled": recipe.split.refit, "fitted_on": "train", "groups": {}}
    if not recipe.split.refit:
        return dict(sel.models), info, warnings
    info["fitted_on"] = "train + validation"
    judge = fitted.judge
    refit_global = None
    if any(o.stage.startswith("global ") for o in sel.options.values()) or (
            sel.kind == "per_configuration" and recipe.models.borrow and "global" in recipe.models.candidates):
        g_opt = fitted.candidates[0].options[None]
        refit_global, _ = _fit_structure(fitted.setup, g_opt, train + val, fitted.out_thr.get(None), recipe, executor,
                                         progress, " [global]")
    groups, tr, va = _groups(recipe, "global" if sel.kind == "global" else "per_configuration", train, val)
    final = {}
    for g in groups:
        o = sel.options[g]
        where = "" if g is None else f" [{g}]"
        fit_pieces = tr[g] + va[g]
        if o.stage.startswith("global ") and refit_global is not None:
            model, rinfo = refit_global, None
        else:
            base = refit_global.coef if (g is not None and recipe.models.borrow and refit_global is not None) else None
            model, rinfo = _fit_structure(fitted.setup, o, fit_pieces, fitted.out_thr.get(g), recipe, executor, progress,
                                          where, base)
        if rinfo is not None and rinfo.get("status") in ("failed", "partly failed"):
            warnings.append(IdentifyWarning("refine_failed", f"the refinement of the refit{where} failed: {rinfo.get('message')}"))
        probe = _sample(fit_pieces, STABILITY_TRAIN_CASES, recipe.seed)
        n_new, n_old = _divergences(model, probe, judge), _divergences(o.model, probe, judge)
        kept = "refit"
        if n_new > n_old:
            kept = "selected"
            model = o.model
            warnings.append(IdentifyWarning("refit_rejected", f"the model refitted on train + validation{where} diverges on {n_new} "
                                    f"of {len(probe)} of those pieces, the selected one on {n_old}: the selected model "
                                    "(fitted on training only) is used", degrades=False))
        final[g] = model
        info["groups"]["global" if g is None else str(g)] = {"kept": kept, "pieces": len(fit_pieces), "n_active": model.n_active,
                                                             "refine": rinfo}
    return final, info, warnings


# --- data preparation ---------------------------------------------------------------------------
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


def _setup(recipe: SindyRecipe, units, roles, train, relations, bounds) -> FitSetup:
    xud = [*roles.states, *roles.inputs, *roles.disturbances]
    library = build_library(recipe.library, [*xud, *roles.outputs], xud)
    output_library = build_library(recipe.output_library, xud, xud)
    return FitSetup(
        roles=roles, units=units, library=library, output_library=output_library,
        rescales=rescales_for(recipe.scaling, roles, units, train), optimizer=recipe.optimizer,
        normalize_columns=recipe.scaling.normalize_columns, normalize_targets=recipe.scaling.normalize_targets,
        relations=relations if recipe.structure.use_relations else [], stability=recipe.stability, bounds=bounds,
    )


def resolve_auto(recipe: SindyRecipe, sc: SC.Scales, roles, units) -> tuple[SindyRecipe, dict]:
    """The recipe with every ``"auto"`` setting read from the data's scales, and what was set.

    Raises
    ------
    ConfigError
        ``library.families`` asks for the physics families and the channels' units allow none.
    """
    done: dict = {}
    updates: dict = {}
    if recipe.filter.window == "auto":
        w = SC.filter_window(sc)
        updates["filter"] = recipe.filter.model_copy(update={"window": w, "kind": recipe.filter.kind if w > 1 else "none"})
        done["filter.window"] = w
    opts = dict(recipe.derivatives.options)
    if opts.get("window_length") == "auto":
        w = SC.savgol_window(sc)
        if w is None or recipe.derivatives.method != "smoothed_fd":
            opts.pop("window_length")
            method = recipe.derivatives.method if w is not None else "central"
            updates["derivatives"] = recipe.derivatives.model_copy(update={"options": opts, "method": method})
            done["derivatives.method"] = method
        else:
            opts["window_length"] = w
            opts["polyorder"] = min(int(opts.get("polyorder", 3)), w - 2)
            updates["derivatives"] = recipe.derivatives.model_copy(update={"options": opts})
            done["derivatives.options.window_length"] = w
    ref = {}
    if recipe.refine.segment_s == "auto":
        ref["segment_s"] = [(L - 1) * sc.dt for L in SC.segment_samples(sc)]
        done["refine.segment_s"] = ref["segment_s"]
    if recipe.refine.n_segments == "auto":
        n_theta = 4 * (len(roles.states) + len(roles.inputs) + len(roles.disturbances) + 1)
        ref["n_segments"] = [SC.n_segments(sc, int(round(v / sc.dt)) + 1, len(roles.states), n_theta)
                             for v in np.atleast_1d(ref.get("segment_s", recipe.refine.segment_s))]
        done["refine.n_segments"] = ref["n_segments"]
    if ref:
        updates["refine"] = recipe.refine.model_copy(update=ref)
    for section, key, rule in (("input_lags", "grid_s", SC.lag_grid), ("input_filters", "tau_s", SC.filter_bank)):
        spec, resolved = getattr(recipe, section), {}
        if spec.channels == "all":
            resolved["channels"] = list(roles.inputs)
        if getattr(spec, key) == "auto":
            resolved[key] = rule(sc)
        done.update({f"{section}.{k}": v for k, v in resolved.items()})
        if resolved:
            updates[section] = spec.model_copy(update=resolved)
    fams = recipe.library.families
    if any(f.get("kind") == "physics" for f in fams):
        derived = physics_families(roles, units)
        if not derived:
            raise ConfigError("library.families: the channels' units allow no physics family (advection needs a flow and "
                              "two temperatures, ram_air a speed, joule a current, a heater's power a voltage)")
        fams = [g for f in fams for g in (derived if f.get("kind") == "physics" else [f])]
        lib = {"families": fams}
        replaced = physics_replaces(roles, units)
        if replaced and recipe.library.vars is None:
            lib["vars"] = [c for c in [*roles.states, *roles.inputs, *roles.disturbances] if c not in replaced]
            done["library.vars"] = lib["vars"]
        updates["library"] = recipe.library.model_copy(update=lib)
        done["library.families"] = [f"{f['kind']}" for f in derived]
    return (recipe.model_copy(update=updates) if updates else recipe), done


def fit_select(recipe: SindyRecipe, data: Data, executor: Executor, progress) -> SindyCandidate:
    """Prepare the pieces of ``recipe`` (its ``"auto"`` settings read from the data's scales), fit and select on validation."""
    t0 = time.perf_counter()
    stage_s, warnings = {}, []
    roles, units, sc = data.roles, data.units, data.scales
    given = recipe
    recipe, auto = resolve_auto(recipe, sc, roles, units)
    pieces = data.pieces()
    plan = _plan(recipe, roles)
    if plan:
        # the copies hold the slow memory: the other settings follow the time constants left to the states
        for s in ("train", "validation", "test"):
            apply_filters(pieces[s], roles.inputs, plan)
        sc = SC.data_scales(pieces["train"])
        recipe, again = resolve_auto(given.model_copy(update={"input_filters": recipe.input_filters}), sc, roles, units)
        auto = {**auto, **again, "time constants with the input copies (s)": [float(f"{v:.4g}") for v in sc.tau]}
    with of(progress).task("filter and derivatives", total=3) as advance:
        for s in ("train", "validation", "test"):
            preprocess(pieces[s], roles, recipe.filter, recipe.derivatives)
            advance(1)
    stage_s["preprocess"] = time.perf_counter() - t0
    relations, corr, reduction = _structure(recipe, roles, pieces)
    judge = data.judge(recipe.evaluate.initial_state)
    if plan:
        roles = filtered_roles(roles, plan)
        units = {**units, **{n: units[c] for n, (c, _) in plan.items()}}
    setup = _setup(recipe, units, roles, pieces["train"], relations, judge.bounds)
    lags, lag_history = {}, []
    if recipe.input_lags.channels or recipe.input_lags.fixed:
        t_lag = time.perf_counter()
        try:
            chosen, lag_history = choose_lags(setup, _sample(pieces["train"], LAG_MAX_CASES, recipe.seed),
                                              _sample(pieces["validation"], LAG_MAX_CASES // 2, recipe.seed),
                                              recipe.input_lags, progress)
            lags.update(chosen)
        except ConfigError:
            raise
        except TmscalError as exc:
            warnings.append(IdentifyWarning("input_lags_failed", f"the actuator lags could not be chosen ({exc}); the model reads "
                                            "the inputs without them"))
        stage_s["input_lags"] = time.perf_counter() - t_lag
    if lags:
        for s in ("train", "validation", "test"):
            apply_lags(pieces[s], roles.inputs, lags)
    train_x = np.vstack([p.x_raw for p in pieces["train"]])
    spread = train_x.std(axis=0)
    scale = {s: float(spread[j]) if spread[j] > 0 else 1.0 for j, s in enumerate(roles.states)}
    t1 = time.perf_counter()
    best, candidates, sweep, out_thr = select_model(recipe, setup, judge, pieces, executor, progress, scale, sc.tau_slow)
    stage_s["select"] = time.perf_counter() - t1
    for o in sweep:
        if o.refine and o.refine.get("status") in ("failed", "partly failed"):
            where = "" if o.group is None else f" [{o.group}]"
            warnings.append(IdentifyWarning("refine_failed", f"the refinement{where} the recipe asks for failed: {o.refine['message']}"))
        elif o.refine and o.refine.get("status") == "skipped":
            warnings.append(IdentifyWarning("refine_skipped", f"refinement skipped: {o.refine['message']}", degrades=False))
    attribute = None if best.kind == "global" else recipe.models.attribute
    return SindyCandidate(recipe, data, pieces, setup, judge, sweep, candidates, best, attribute, out_thr, scale, lags,
                          lag_history, relations, corr, reduction, auto, stage_s, warnings)


def lam_text(lam) -> str:
    """A threshold, the per-state list, or a named start, compactly."""
    if isinstance(lam, (list, tuple)):
        return "/".join(f"{v:g}" for v in lam)
    return lam if isinstance(lam, str) else f"{lam:g}"


def _plan(recipe: SindyRecipe, roles) -> dict:
    """The filtered input copies of a resolved recipe (copy -> (input, τ))."""
    return filter_plan(roles.inputs, recipe.input_filters.channels, recipe.input_filters.tau_s)


class SindyKind:
    """The SINDy identify kind (see :class:`tmscal.identify.runner.IdentifyKind`)."""

    name = "sindy"
    recipe_class = SindyRecipe

    uses_earlier_rungs = True

    def select(self, recipe: SindyRecipe, data: Data, executor, progress, earlier=()) -> SindyCandidate:
        if recipe.latent.n_states:
            from tmscal.identify.sindy import latent

            return latent.select(recipe, data, list(earlier), executor, progress)
        return fit_select(recipe, data, executor, progress)

    def finish(self, cand: SindyCandidate, executor, progress) -> SindyResult:
        stage_s = dict(cand.stage_s)
        t0 = time.perf_counter()
        latent = cand.recipe.latent.n_states > 0
        if latent:
            from tmscal.identify.sindy.latent import apply_latent
            from tmscal.identify.sindy.latent import refit as latent_refit

            final, refit_info, warnings = latent_refit(cand, executor, progress)
            # the latent columns follow the final model's dynamics
            cand = replace(cand, pieces={s: apply_latent(v, final[None]) for s, v in cand.pieces.items()})
        else:
            final, refit_info, warnings = refit(cand, executor, progress)
        stage_s["refit"] = time.perf_counter() - t0
        filters = {n: list(v) for n, v in _plan(cand.recipe, cand.data.roles).items()}
        for m in (*final.values(), *cand.selected.models.values()):
            m.meta["input_lags_s"] = cand.input_lags
            m.meta["input_filters"] = filters
        t1 = time.perf_counter()
        sets = {"validation": cand.selected.validation}
        for s in ("test", "train"):
            sets[s] = E.evaluate_set(final, cand.attribute, cand.pieces[s], cand.judge, executor, progress, f"free run: {s}")
        stage_s["evaluate"] = time.perf_counter() - t1
        return SindyResult(
            cand.recipe, cand.data, cand.pieces, cand.judge, final, cand.attribute, sets, refit=refit_info,
            warnings=warnings, stage_s=stage_s, setup=cand.setup, sweep=cand.sweep, candidates=cand.candidates,
            selected=cand.selected, relations=cand.relations, correlation=cand.correlation, reduction=cand.reduction,
            output_thresholds=cand.out_thr, state_scale=cand.scale, input_lags=cand.input_lags,
            lag_history=cand.lag_history, auto=cand.auto,
        )

    def prepare(self, res: SindyResult, pieces: list) -> None:
        preprocess(pieces, res.roles, res.recipe.filter, res.recipe.derivatives)
        apply_filters(pieces, res.roles.inputs, _plan(res.recipe, res.roles))
        if res.input_lags:
            apply_lags(pieces, res.setup.roles.inputs, res.input_lags)
        model = res.final.get(None)
        if model is not None and "latent" in model.meta:
            from tmscal.identify.sindy.latent import apply_latent

            pieces[:] = apply_latent(pieces, model)

    def headline(self, res: SindyResult) -> dict:
        sel = res.selected
        one = sel.kind == "global"
        return {
            "model_selected": sel.kind,
            "lambda_selected": sel.options[None].lam if one else {str(g): o.lam for g, o in sel.options.items()},
            "stage_selected": sel.options[None].stage if one else {str(g): o.stage for g, o in sel.options.items()},
            "n_active_terms": int(sum(m.n_active for m in res.final.values())),
            "validation_score": sel.score,
        }

    def describe(self, res: SindyResult, h: dict) -> tuple[str, str, list]:
        roles = res.roles
        structure = f"the “{h['structure_selected']}” structure of the ladder" if h["structure_selected"] else "the recipe's library"
        what = (f"Model: SINDy with control, {structure}: states {', '.join(roles.states)}"
                f"{'; algebraic outputs ' + ', '.join(roles.outputs) if roles.outputs else ''}; inputs "
                f"{', '.join(roles.inputs) or 'none'}; disturbances {', '.join(roles.disturbances) or 'none'}.")
        stages = h["stage_selected"] if isinstance(h["stage_selected"], str) else ", ".join(
            f"{k}: {v}" for k, v in h["stage_selected"].items())
        lam = lam_text(h["lambda_selected"]) if not isinstance(h["lambda_selected"], dict) else ", ".join(
            f"{k}: {lam_text(v)}" for k, v in h["lambda_selected"].items())
        size = (f"Size: {h['n_active_terms']} active terms ({h['model_selected']} model, {stages}, λ {lam}), chosen on "
                f"validation and fitted on {res.refit.get('fitted_on', 'train')}; the test pieces were never used to choose.")
        notes = []
        if res.input_lags:
            notes.append("Actuator lags: " + ", ".join(f"{c} {t:g} s" for c, t in res.input_lags.items()) + ".")
        model = res.final.get(None)
        lat = model.meta.get("latent") if isinstance(model, SindyModel) else None
        if lat:
            lam = np.linalg.eigvals(np.asarray(lat["A"]))
            notes.append(f"Latent states {', '.join(lat['states'])}: z' = A z + B u over {', '.join(lat['sources'])}, time "
                         f"constants {', '.join(f'{-1 / v.real:.4g}' for v in lam if v.real < 0) or 'none (not stable)'} s "
                         "(from A's eigenvalues); each test piece starts them from the inputs logged before it.")
        return what, size, notes

    def metrics(self, res: SindyResult) -> dict:
        return {"relations": [r.text() for r in res.relations], "input_lags_s": res.input_lags,
                "settings_from_data": res.auto, "scales": res.scales.to_dict()}

    def document(self, res: SindyResult, doc) -> None:
        from tmscal.identify.sindy.report import sections

        sections(res, doc)

    def save(self, res: SindyResult, artifacts) -> None:
        for g, m in res.final.items():
            m.save(artifacts / ("model.json" if g is None else f"model-{g}.json"))
        # the candidates not selected too, as fitted on train (a controller may want the global model of a switched run)
        for sel in res.candidates:
            if sel is not res.selected:
                for g, m in sel.models.items():
                    m.save(artifacts / "candidates" / sel.kind / ("model.json" if g is None else f"model-{g}.json"))


SINDY = RN.register_kind(SindyKind())


def identify(recipe: SindyRecipe, executor: Executor | None = None, progress=None, *, compare: bool = True,
             store_dir=None) -> SindyResult:
    """The whole run of ``recipe`` (:func:`tmscal.identify.runner.identify` of the SINDy kind)."""
    return RN.identify(SINDY, recipe, executor, progress, compare=compare, store_dir=store_dir)


def headline(res: SindyResult) -> dict:
    """The selection and the headline errors (also one row of the model comparison)."""
    return RN.headline(SINDY, res)


def metrics(res: SindyResult) -> dict:
    """``summary.json`` metrics."""
    return RN.metrics(SINDY, res)
