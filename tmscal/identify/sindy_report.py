"""The report of a SINDy run: tables like the thesis's B.1–B.12, its bar charts (Figs. 4.1–4.4),
trajectories, equations, the λ selection, the structure findings and the refinement."""

from __future__ import annotations

import numpy as np

from tmscal.document import BarFigure, Document, HeatmapFigure, LineFigure, Panel, Series, Table
from tmscal.identify import evaluate as E
from tmscal.identify.sindy import SindyResult, headline, set_summary
from tmscal.identify.sparse_fit import is_flow

TRAJECTORY_CHANNELS = 4


def document(res: SindyResult) -> Document:
    """The report document of ``res``."""
    r, h = res.recipe, headline(res)
    doc = Document(f"{r.name}: SINDy identification on {res.dataset.name}")
    _summary(doc, res, h)
    _sets(doc, res)
    _selection(doc, res)
    if res.recipe.stability.contraction:
        _stability(doc, res)
    _trajectories(doc, res)
    _equations(doc, res)
    _structure(doc, res)
    if res.extrapolation:
        _extrapolation(doc, res)
    if res.comparison:
        _comparison(doc, res)
    return doc


def _g(g) -> str:
    return "global" if g is None else str(g)


def _lam(lam) -> str:
    """A threshold, or the per-state list, compactly."""
    return "/".join(f"{v:g}" for v in lam) if isinstance(lam, (list, tuple)) else f"{lam:g}"


def _summary(doc, res, h):
    roles = res.roles
    n = {s: len(p) for s, p in res.pieces.items()}
    s = doc.section(
        "Summary",
        f"States {', '.join(roles.states)}; inputs {', '.join(roles.inputs) or 'none'}; disturbances "
        f"{', '.join(roles.disturbances) or 'none'}; algebraic outputs {', '.join(roles.outputs) or 'none'}.",
        f"Split by {res.recipe.split.by} (seed {res.recipe.seed}): {n['train']} train, {n['validation']} validation, "
        f"{n['test']} test pieces; every choice below is made on validation, test is only reported. Free-run errors are "
        f"against the raw measurements.",
        f"Selected: {h['model_selected']} model, λ {h['lambda_selected']}, {h['stage_selected']}, "
        f"{h['n_active_terms']} active terms.",
    )
    rows = []
    for name, err in res.sets.items():
        ss = set_summary(err, res.units)
        rows.append([name, ss["n_cases"], ss["n_diverged"], ss["mean_sim_rmse_temperature"], ss["max_sim_rmse_temperature"],
                     ss["mean_sim_smape_flow"]])
    s.tables.append(Table("Free run by set", ["set", "pieces", "diverged", "mean T RMSE [K]", "max T RMSE [K]", "mean flow SMAPE [%]"], rows))
    s.tables.append(Table("Library", ["equations", "terms", "names (first 40)"], [
        ["states", len(res.setup.library), ", ".join(res.setup.library.names[:40])],
        ["outputs", len(res.setup.output_library), ", ".join(res.setup.output_library.names[:40])],
    ], note="Thresholds are relative to each target's rms (see the recipe docs); λ given to STLSQ is that times √N."))
    s.tables.append(Table("Wall time by stage [s]", ["stage", "s"], [[k, v] for k, v in res.stage_s.items()]))


def _sets(doc, res):
    s = doc.section("Errors per channel (Tables B.1–B.4)", "Free-run RMSE and SMAPE per channel and set; derivative RMSE of the fitted right-hand side.")
    chans = [*res.roles.states, *res.roles.outputs]
    rows = []
    for c in chans:
        row = [c, res.units[c]]
        for st in ("train", "validation", "test"):
            e = res.sets[st]
            row += [e.rmse[c], e.smape[c]]
        row.append(res.sets["test"].deriv_rmse.get(c))
        rows.append(row)
    s.tables.append(Table("Free-run errors", ["channel", "unit", "train RMSE", "train SMAPE %", "validation RMSE",
                                              "validation SMAPE %", "test RMSE", "test SMAPE %", "test deriv RMSE"], rows))
    temps = [c for c in res.roles.states]
    s.figures.append(BarFigure("Test free-run RMSE per state (Fig. 4.1)", "RMSE", temps,
                               {st: [res.sets[st].rmse[c] for c in temps] for st in ("train", "validation", "test")}))
    flows = [c for c in res.roles.outputs if is_flow(res.units[c])]
    if flows:
        s.figures.append(BarFigure("Test SMAPE per flow (Fig. 4.3)", "SMAPE [%]", flows,
                                   {st: [res.sets[st].smape[c] for c in flows] for st in ("train", "validation", "test")}))


def _selection(doc, res):
    s = doc.section(
        "λ sweep and selection",
        "Each λ's sparse model, the per-state-λ model and the refinement of the best are free-run on every validation piece "
        "and on a sample of training pieces. A model that diverges on any of them is rejected; among the rest the least validation score (mean over states of "
        "pooled RMSE over the state's training spread) wins, fewer terms on a tie.",
    )
    rows = []
    for o in res.sweep:
        ref = o.refine or {}
        rows.append([_g(o.group), _lam(o.lam), o.stage, o.n_active, o.n_diverged, o.n_diverged_train, o.score,
                     ref.get("status") if o.stage == "refined" else "", ref.get("cost_before") if o.stage == "refined" else None,
                     ref.get("cost_after") if o.stage == "refined" else None])
    s.tables.append(Table("Sweep (validation)", ["group", "threshold", "fit", "active terms", "diverged (validation)", "diverged (training sample)", "score",
                                                  "refine status", "segment cost before", "after"], rows))
    for o in res.sweep:
        if o.refine and o.refine.get("status") in ("skipped", "failed"):
            s.text.append(f"Refinement of the selected sparse model [{_g(o.group)}] {o.refine['status']}: {o.refine.get('message', '')}")
    for c in res.candidates:
        s.text.append(f"Candidate {c.kind}: {c.validation.n_diverged} validation divergences, score {c.score:.4g}, "
                      f"{sum(m.n_active for m in c.models.values())} terms.")
    groups = sorted({o.group for o in res.sweep}, key=_g)
    panels = []
    for g in groups:
        opts = [o for o in res.sweep if o.group == g]
        ser = []
        for stage in ("sparse", "per-state λ", "refined"):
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
        for o in res.sweep if o.stage == "sparse"], note=f"thresholds swept: {thr}"))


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
        cons = (o.refine or {}).get("constraints") if o.stage == "refined" else o.model.meta.get("optimizer", {}).get("constraints")
        if o.stage == "per-state λ" or not cons:
            continue
        cells = [f"{c['max_violation_before'] + st.margin:.3g} → {c['max_violation'] + st.margin:.3g}" if c else "" for c in cons]
        rows.append([_g(o.group), _lam(o.lam), o.stage, *cells, sum(c["n_cuts"] for c in cons if c),
                     ", ".join(sorted({c["status"] for c in cons if c}))])
    s.tables.append(Table("Largest ρᵢ [1/s] before → after the constraints", ["group", "threshold", "fit", *res.roles.states, "cuts", "status"], rows))


def _trajectories(doc, res):
    s = doc.section("Best and worst test trajectories", "Free run (dashed) against the raw measurement, for the test pieces with the lowest and highest mean state RMSE.")
    err = res.sets["test"]
    k = len(res.roles.states)
    mean = err.case_rmse[:, :k].mean(axis=1) if len(err.names) else np.array([])  # NaN where diverged
    ok = np.where(np.isfinite(mean))[0]
    if not len(ok):
        s.text.append("Every test piece diverged.")
        return
    picks = [("best", ok[np.argmin(mean[ok])]), ("worst", ok[np.argmax(mean[ok])])]
    for label, i in picks:
        p = res.pieces["test"][i]
        run = E.free_run(E.model_for(res.selected.models, res.attribute, p), p)
        chans = list(range(min(TRAJECTORY_CHANNELS, k)))
        panels = [Panel(f"{res.roles.states[j]} [{res.units[res.roles.states[j]]}]",
                        [Series("measured", p.t, p.x_raw[:, j]), Series("free run", p.t, run.x[:, j], "dashed")]) for j in chans]
        for j, name in enumerate(res.roles.outputs[:2]):
            panels.append(Panel(f"{name} [{res.units[name]}]", [Series("measured", p.t, p.y_raw[:, j]), Series("model", p.t, run.y[:, j], "dashed")]))
        s.figures.append(LineFigure(f"{label}: {p.name} (mean state RMSE {mean[i]:.3g})", "t [s]", panels))


def _equations(doc, res):
    s = doc.section("Equations of the selected model")
    for g, m in res.selected.models.items():
        s.text.append(f"Model {_g(g)} ({m.n_active} active state terms):")
        s.code.append("\n".join(m.equations()))
    for o in res.sweep:
        if o.stage == "refined" and o.refine:
            ref = o.refine
            s.tables.append(Table(f"Refinement of the λ {_lam(o.lam)} model [{_g(o.group)}]", ["state", "segment RMSE before", "after"],
                                  [[n, b, a] for n, b, a in zip(res.roles.states, ref["rmse_before"], ref["rmse_after"])],
                                  note=f"status {ref['status']}, {ref['iterations']} iterations, {ref['n_segments']} segments of "
                                       f"{ref['segment_samples']} samples, {ref['wall_s']:.1f} s"))


def _structure(doc, res):
    s = doc.section("Structure findings", "Fixed linear relations among the outputs (thesis eq. 3.1), used to reconstruct dependent outputs "
                    "exactly instead of identifying them; correlations (Fig. 3.3); state reduction (§3.1.4).")
    if res.relations:
        s.tables.append(Table("Linear relations", ["relation", "R²", "RMSE", "max |error|"],
                              [[r.text(), r.r2, r.rmse, r.max_abs_error] for r in res.relations]))
    else:
        s.text.append("No fixed relation among the outputs.")
    if res.input_lags:
        before, best = res.lag_history[0]["score"], min(h["score"] for h in res.lag_history)
        s.tables.append(Table("Actuator lags of the inputs", ["input", "τ [s]"], [[c, t] for c, t in res.input_lags.items()],
                              note=f"chosen from {res.recipe.input_lags.grid_s} s by coordinate descent on the validation error "
                                   f"of the least-squares fit of the output equations (the state equations without outputs): {before:.4g} "
                                   f"without lags, {best:.4g} with them. The equations read the lagged commands (the actuator "
                                   "positions); the model of the commands, SindyModel.to_model(commands=True), carries each "
                                   "actuator as a state."))
    if res.correlation is not None:
        C, names = res.correlation
        s.figures.append(HeatmapFigure("Correlation of states and outputs (training)", names, names, np.asarray(C), -1.0, 1.0))
    red = res.reduction
    if red is not None:
        s.tables.append(Table("State reduction", ["dropped state", "from", "R² (validation)", "RMSE (validation)"],
                              [[n, ", ".join(v["from"]), v["r2"], v["rmse"]] for n, v in red.reconstruction.items()],
                              note=f"kept: {', '.join(red.kept)}; threshold |r| ≥ {res.recipe.structure.reduce_threshold}. "
                                   "Reported, not applied: the identified model keeps every state."))


def _extrapolation(doc, res):
    s = doc.section("Outside the fitted conditions", "The selected model free-run on every case of datasets it was not fitted on.")
    rows = []
    for name, err in res.extrapolation.items():
        ss = set_summary(err, res.units)
        rows.append([name, ss["n_cases"], ss["n_diverged"], ss["mean_sim_rmse_temperature"], ss["max_sim_rmse_temperature"], ss["mean_sim_smape_flow"]])
    s.tables.append(Table("Extrapolation", ["dataset", "cases", "diverged", "mean T RMSE [K]", "max T RMSE [K]", "mean flow SMAPE [%]"], rows))


def _comparison(doc, res):
    s = doc.section("Model comparison (§4.2, Tables B.5–B.12)", "Each variant is this recipe with the overrides shown, fitted and selected on the same split.")
    h = headline(res)
    keys = ["model_selected", "n_active_terms", "n_diverged_validation", "mean_validation_sim_rmse_temperature",
            "n_diverged_test", "mean_test_sim_rmse_temperature", "max_test_sim_rmse_temperature", "mean_test_sim_smape_flow"]
    rows = [["this recipe", ""] + [h[k] for k in keys]]
    rows += [[row["name"], "; ".join(f"{k}={v}" for k, v in row["set"].items())] + [row[k] for k in keys] for row in res.comparison]
    s.tables.append(Table("Variants", ["variant", "overrides", "model", "terms", "val diverged", "val mean T RMSE",
                                       "test diverged", "test mean T RMSE", "test max T RMSE", "test flow SMAPE %"], rows))
