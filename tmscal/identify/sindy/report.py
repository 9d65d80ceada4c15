"""The SINDy sections of a run's report (after the shared headline, ladder, trajectories and
sets): errors per channel and set as bars, the settings read from the data, the λ selection, the
contraction constraints, equations and refinement, the structure findings, wall time by stage."""

from __future__ import annotations

import numpy as np

from tmscal.document import BarFigure, HeatmapFigure, LineFigure, Panel, Series, Table
from tmscal.identify import report_blocks as B
from tmscal.identify.sindy.pipeline import SindyResult, lam_text as _lam
from tmscal.identify.summary import is_flow


def sections(res: SindyResult, doc) -> None:
    """Append the SINDy sections of ``res`` to ``doc``."""
    _bars(doc, res)
    B.settings_from_data(doc, res.auto, res.scales)
    _selection(doc, res)
    if res.recipe.stability.contraction:
        _stability(doc, res)
    _equations(doc, res)
    _structure(doc, res)
    doc.section("Wall time by stage").tables.append(Table("Wall time by stage [s]", ["stage", "s"], [[k, v] for k, v in res.stage_s.items()]))


def _g(g) -> str:
    return "global" if g is None else str(g)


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
