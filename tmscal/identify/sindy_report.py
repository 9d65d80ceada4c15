"""The report of a SINDy run: the headline, the ladder of structures, the settings read from the
data, errors by set, test trajectories, divergence bounds, the λ selection, the contraction
constraints, equations and refinement, the structure findings, evaluation datasets and
comparisons."""

from __future__ import annotations

import numpy as np

from tmscal.document import BarFigure, Document, HeatmapFigure, LineFigure, Panel, Series, Table
from tmscal.identify import report_blocks as B
from tmscal.identify.sindy import SindyResult, headline
from tmscal.identify.summary import is_flow


def document(res: SindyResult) -> Document:
    """The report document of ``res``."""
    r, h = res.recipe, headline(res)
    doc = Document(f"{r.name}: SINDy identification on {res.dataset.name}")
    _headline(doc, res, h)
    if res.ladder:
        _ladder(doc, res)
    B.trajectories(doc, res.final, res.attribute, res.pieces["test"], res.sets["test"], res.judge, res.units)
    B.sets(doc, res.sets, res.units, notes=[
        f"Split by {r.split.by} (seed {r.seed}): {len(res.pieces['train'])} train, {len(res.pieces['validation'])} "
        f"validation, {len(res.pieces['test'])} test pieces. Validation: the model as selected (fitted on train); "
        f"train and test: the final model ({res.refit.get('fitted_on', 'train')}). Free-run errors are against the "
        "raw measurements."])
    _bars(doc, res)
    B.settings_from_data(doc, res.auto, res.scales)
    B.bounds(doc, res.judge.bounds, res.units, res.judge.margin, res.judge.initial)
    _selection(doc, res)
    if r.stability.contraction:
        _stability(doc, res)
    _equations(doc, res)
    _structure(doc, res)
    B.extrapolation(doc, res.extrapolation, res.units)
    B.comparison(doc, h, res.comparison, [*res.roles.states, *res.roles.outputs], res.units)
    doc.section("Wall time by stage").tables.append(Table("Wall time by stage [s]", ["stage", "s"], [[k, v] for k, v in res.stage_s.items()]))
    return doc


def _g(g) -> str:
    return "global" if g is None else str(g)


def _lam(lam) -> str:
    """A threshold, the per-state list, or a named start, compactly."""
    if isinstance(lam, (list, tuple)):
        return "/".join(f"{v:g}" for v in lam)
    return lam if isinstance(lam, str) else f"{lam:g}"


def _headline(doc, res, h):
    roles = res.roles
    structure = f"the “{h['structure_selected']}” structure of the ladder" if h["structure_selected"] else "the recipe's library"
    what = (f"Model: SINDy with control, {structure}: states {', '.join(roles.states)}"
            f"{'; algebraic outputs ' + ', '.join(roles.outputs) if roles.outputs else ''}; inputs "
            f"{', '.join(roles.inputs) or 'none'}; disturbances {', '.join(roles.disturbances) or 'none'}.")
    stages = h["stage_selected"] if isinstance(h["stage_selected"], str) else ", ".join(f"{k}: {v}" for k, v in h["stage_selected"].items())
    lam = _lam(h["lambda_selected"]) if not isinstance(h["lambda_selected"], dict) else ", ".join(
        f"{k}: {_lam(v)}" for k, v in h["lambda_selected"].items())
    refit = res.refit.get("fitted_on", "train")
    size = (f"Size: {h['n_active_terms']} active terms ({h['model_selected']} model, {stages}, λ {lam}), chosen on "
            f"validation and fitted on {refit}; the test pieces were never used to choose.")
    notes = []
    if res.input_lags:
        notes.append("Actuator lags: " + ", ".join(f"{c} {t:g} s" for c, t in res.input_lags.items()) + ".")
    notes.append("Pass or fail: the status and acceptance at the top of the page; every warning is listed there.")
    B.headline(doc, what, size, res.sets["test"], res.units, res.baselines, notes)


def _ladder(doc, res):
    s = doc.section("Ladder of structures", "Each structure is this recipe with the overrides shown, swept over λ, refined on "
                    "free-run error and selected on validation; the one of least validation score (no divergence first) "
                    "is fitted again and tested.")
    chans = res.roles.states
    rows = []
    for r in res.ladder:
        vr = r.get("validation_sim_rmse", {})
        rows.append([("▶ " if r.get("selected") else "") + r["name"], "; ".join(f"{k}={v}" for k, v in r["set"].items()),
                     r["status"] if r["status"] == "fitted" else f"{r['status']}: {r.get('message', '')}",
                     r.get("n_active_terms"), r.get("stage"), r.get("n_diverged_validation"), r.get("validation_score"),
                     *[vr.get(c) for c in chans]])
    s.tables.append(Table("Structures tried (validation)", ["structure", "overrides", "status", "terms", "stage",
                                                            "diverged", "score", *[f"{c} RMSE [{res.units[c]}]" for c in chans]], rows,
                          note="score: the mean over states of the pooled validation RMSE over the state's training spread."))


def _bars(doc, res):
    s = doc.section("Free-run error per channel and set")
    states = list(res.roles.states)
    s.figures.append(BarFigure("Free-run RMSE per state", "RMSE", states,
                               {st: [res.sets[st].rmse[c] for c in states] for st in ("train", "validation", "test")}))
    flows = [c for c in res.roles.outputs if is_flow(res.units[c])]
    if flows:
        s.figures.append(BarFigure("SMAPE per flow", "SMAPE [%]", flows,
                                   {st: [res.sets[st].smape[c] for c in flows] for st in ("train", "validation", "test")}))


def _selection(doc, res):
    s = doc.section(
        "λ sweep and selection",
        "Each λ's sparse model, the per-state-λ model and the refinement of the best are free-run on every validation piece "
        "and on a sample of training pieces. A model that diverges on any of them is rejected; among the rest the least validation score (mean over states of "
        "pooled RMSE over the state's training spread) wins, fewer terms on a tie. When every model diverges, the one that "
        "diverges least is taken and the run is degraded.",
    )
    rows = []
    for o in res.sweep:
        ref = o.refine or {}
        refined = o.stage.endswith("refined")
        rows.append([_g(o.group), _lam(o.lam), o.stage, o.n_active, o.n_diverged, o.n_diverged_train, o.score,
                     ref.get("status") if refined else "", ref.get("cost_before") if refined else None,
                     ref.get("cost_after") if refined else None])
    s.tables.append(Table("Sweep (validation)", ["group", "threshold", "fit", "active terms", "diverged (validation)", "diverged (training sample)", "score",
                                                  "refine status", "segment cost before", "after"], rows))
    for o in res.sweep:
        if o.refine and o.refine.get("status") in ("skipped", "failed", "partly failed"):
            s.text.append(f"Refinement of the selected sparse model [{_g(o.group)}] {o.refine['status']}: {o.refine.get('message', '')}")
    for c in res.candidates:
        s.text.append(f"Candidate {c.kind}: {c.validation.n_diverged} validation divergences, score {c.score:.4g}, "
                      f"{sum(m.n_active for m in c.models.values())} terms.")
    groups = sorted({o.group for o in res.sweep}, key=_g)
    panels = []
    for g in groups:
        opts = [o for o in res.sweep if o.group == g]
        ser = []
        for stage in sorted({o.stage for o in opts}):
            pts = [o for o in opts if o.stage == stage and np.isfinite(o.score)]
            if pts:
                ser.append(Series(f"{stage} ({_g(g)})", np.array([o.n_active for o in pts], float),
                                  np.array([o.score for o in pts]), "scatter"))
        if ser:
            panels.append(Panel(f"validation score [{_g(g)}]", ser))
    if panels:
        s.figures.append(LineFigure("Validation error against model size", "active terms", panels))
    thr = sorted({o.threshold for o in res.sweep if np.isfinite(o.threshold)})
    s.tables.append(Table("Active terms per state and λ (sparse fits)", ["group", "threshold", *res.roles.states], [
        [_g(o.group), o.threshold, *[int(o.model.active[:, j].sum()) for j in range(len(res.roles.states))]]
        for o in res.sweep if o.stage == "sparse"], note=f"thresholds swept: {thr}; thresholds are relative to each target's "
                                                         "rms (λ given to STLSQ is that times √N)"))
    lib = res.setup
    s.tables.append(Table("Library", ["equations", "terms", "names (first 40)"], [
        ["states", len(lib.library), ", ".join(lib.library.names[:40])],
        ["outputs", len(lib.output_library), ", ".join(lib.output_library.names[:40])],
    ]))


def _stability(doc, res):
    st = res.recipe.stability
    s = doc.section(
        "Contraction constraints",
        f"Each state equation is refitted on its sparse support so that its row of the Jacobian's log norm, "
        f"ρᵢ = Jᵢᵢ + Σⱼ (sⱼ/sᵢ)|Jᵢⱼ| with {st.weights} weights, stays ≤ {st.margin:g} 1/s at {st.points} training samples "
        "(and those where a channel is at its extreme); refined models are projected back onto the constraints. "
        "A model that keeps ρᵢ ≤ 0 does not amplify an error of its state; for degree-2 polynomial libraries "
        "the bound holds on the convex hull of the points.",
    )
    rows = []
    for o in res.sweep:
        cons = (o.refine or {}).get("constraints") if o.stage.endswith("refined") else o.model.meta.get("optimizer", {}).get("constraints")
        if o.stage == "per-state λ" or not cons:
            continue
        cells = [f"{c['max_violation_before'] + st.margin:.3g} → {c['max_violation'] + st.margin:.3g}" if c else "" for c in cons]
        rows.append([_g(o.group), _lam(o.lam), o.stage, *cells, sum(c["n_cuts"] for c in cons if c),
                     ", ".join(sorted({c["status"] for c in cons if c}))])
    s.tables.append(Table("Largest ρᵢ [1/s] before → after the constraints", ["group", "threshold", "fit", *res.roles.states, "cuts", "status"], rows))


def _equations(doc, res):
    s = doc.section("Equations of the final model")
    for g, m in res.final.items():
        kept = res.refit.get("groups", {}).get(_g(g), {}).get("kept", "selected")
        s.text.append(f"Model {_g(g)} ({m.n_active} active terms; {'fitted on ' + res.refit['fitted_on'] if kept == 'refit' else 'as selected, fitted on train'}):")
        s.code.append("\n".join(m.equations()))
    for o in res.sweep:
        if o.stage.endswith("refined") and o.refine and o.refine.get("rmse_before"):
            ref = o.refine
            s.tables.append(Table(f"Refinement of the {_lam(o.lam)} model [{_g(o.group)}] ({o.stage})", ["state", "segment RMSE before", "after"],
                                  [[n, b, a] for n, b, a in zip(res.roles.states, ref["rmse_before"], ref["rmse_after"])],
                                  note=f"status {ref['status']}, {ref['iterations']} iterations, {ref['n_segments']} segments of "
                                       f"{ref['segment_samples']} samples, {ref['wall_s']:.1f} s"))


def _structure(doc, res):
    s = doc.section("Structure findings", "Fixed linear relations among the outputs, used to reconstruct dependent outputs "
                    "exactly instead of identifying them; correlations of states and outputs; a state reduction.")
    if res.relations:
        s.tables.append(Table("Linear relations", ["relation", "R²", "RMSE", "max |error|"],
                              [[r.text(), r.r2, r.rmse, r.max_abs_error] for r in res.relations]))
    else:
        s.text.append("No fixed relation among the outputs.")
    if res.input_lags:
        scores = [h["score"] for h in res.lag_history]
        chosen = "" if not scores else (f" chosen from {res.recipe.input_lags.grid_s} s by coordinate descent on the validation "
                                        f"error of the least-squares fit of the output equations (the state equations' free runs "
                                        f"without outputs): {scores[0]:.4g} without lags, {min(scores):.4g} with them.")
        fixed = res.recipe.input_lags.fixed
        s.tables.append(Table("Actuator lags of the inputs", ["input", "τ [s]", "how"],
                              [[c, t, "fixed" if c in fixed else "chosen"] for c, t in res.input_lags.items()],
                              note=f"Lags{chosen} The equations read the lagged commands (the actuator positions); the model "
                                   "of the commands, SindyModel.to_model(commands=True), carries each actuator as a state."))
    if res.correlation is not None:
        C, names = res.correlation
        s.figures.append(HeatmapFigure("Correlation of states and outputs (training)", names, names, np.asarray(C), -1.0, 1.0))
    red = res.reduction
    if red is not None:
        s.tables.append(Table("State reduction", ["dropped state", "from", "R² (validation)", "RMSE (validation)"],
                              [[n, ", ".join(v["from"]), v["r2"], v["rmse"]] for n, v in red.reconstruction.items()],
                              note=f"kept: {', '.join(red.kept)}; threshold |r| ≥ {res.recipe.structure.reduce_threshold}. "
                                   "Reported, not applied: the identified model keeps every state."))
