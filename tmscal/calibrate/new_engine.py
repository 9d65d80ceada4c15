"""``tmscal calibrate RECIPE --engine new --dataset LOGS --baseline OLD``: §VI's recalibration run.

1. the old calibration and its design model (``--baseline``);
2. the new engine's heat-rejection coefficients by RLS from its closed-loop logs
   (:func:`tmscal.calibrate.recalibrate.identify_heat_rejection`);
3. the new calibration: the same engine-independent feedforward maps, fed the new engine's heat
   (their ``heat`` feature is rebuilt from the new coefficients), and the feedback redesigned on
   the model with the new coefficients; written as the run's ``artifacts/calibration.json``
   beside (never over) the old one;
4. before / after on the new engine (the plant with the logs' true coefficients, when the
   dataset's provenance has them): the old calibration, the new one, and the old calibration on
   the old engine (the nominal figure the recalibration should return to), over the proof's test
   matrix; and Fig. 14's setpoint step.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmscal.calibrate.calibration import Calibration, LoopCalibrationData, find_calibration
from tmscal.calibrate.design import design_loop_feedback
from tmscal.calibrate.proof import LoopRun, ProofCase, build_cycle, run_matrix, start_state
from tmscal.calibrate.recalibrate import EngineBlock, HeatRejectionFit, identify_heat_rejection
from tmscal.calibrate.recipe import CalibrateRecipe
from tmscal.calibrate.setup import loop_setups
from tmscal.calibrate.trim import state_guess
from tmscal.data import store as data_store
from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model
from tmscal.plants.registry import plant_model


@dataclass
class RecalibrationRun:
    recipe: CalibrateRecipe
    old: Calibration
    new: Calibration
    old_model: Model
    new_model: Model
    fit: HeatRejectionFit
    a_true: dict | None
    dataset: dict
    runs: dict = field(default_factory=dict)  # "before" | "after" | "nominal" -> list of LoopRun
    fig14: dict = field(default_factory=dict)
    wall_s: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)


def _cases(recipe: CalibrateRecipe, ds, model: Model) -> list[dict]:
    rc = recipe.recalibration
    missing_inlets = [lp.name for lp in recipe.loops if lp.name not in rc.inlets]
    if missing_inlets:
        raise ConfigError(f"recalibration.inlets: no logged inlet temperature for loops {missing_inlets}")
    need = [rc.inlets[lp.name] for lp in recipe.loops] + [lp.output for lp in recipe.loops] + model.disturbance_names
    cols = list(ds.table.columns)
    missing = [c for c in need if c not in cols]
    if missing:
        raise ConfigError(f"dataset {ds.name!r}: channels {missing} are missing (it has {cols})")
    cases = []
    for c in ds.case_ids():
        a = ds.case_array(c, ["t"] + need)
        k = len(recipe.loops)
        cases.append({"t": a[:, 0], "T_in": a[:, 1 : 1 + k], "T_out": a[:, 1 + k : 1 + 2 * k], "d": a[:, 1 + 2 * k :]})
    return cases


def _with_params(model: Model, values: dict) -> Model:
    names = [s.name for s in model.params]
    p = model.p.copy()
    for k, v in values.items():
        p[names.index(k)] = float(v)
    return Model(model.name, model.states, model.inputs, model.disturbances, model.outputs, model.params, p, model.f,
                 model.h, dict(model.meta))


def _coefficients(recipe: CalibrateRecipe) -> list[str]:
    out = []
    for lp in recipe.loops:
        if set(lp.heat) != {"a0", "a1", "a2", "a3"}:
            raise ConfigError(f"loop {lp.name!r}: recalibration needs its heat = {{a0, a1, a2, a3}} parameter names")
        out += [lp.heat["a1"], lp.heat["a2"], lp.heat["a3"]]
    return out


def recalibrate_run(recipe: CalibrateRecipe, ctx) -> RecalibrationRun:
    rc = recipe.recalibration
    if recipe.svm.features != "heat_flow":
        raise ConfigError("recalibration needs the engine-independent feedforward: svm.features = 'heat_flow'")
    logs = rc.dataset or recipe.dataset
    baseline = rc.baseline or rc.run
    if not logs or not baseline:
        raise ConfigError("--engine new needs --dataset LOGS (the new engine's closed-loop logs) and --baseline OLD")
    wall = {}
    t0 = time.perf_counter()
    old = Calibration.load(find_calibration(baseline, ctx.out_root, ctx.store))
    old_model = old.design_model(out_root=ctx.out_root, store=ctx.store)
    ds = data_store.load(logs, ctx.store)
    a = recipe.analysis
    if not a.engine_states or not a.inlet_states:
        raise ConfigError("recalibration needs [analysis] engine_states and inlet_states (the engine block of the model)")
    coef = _coefficients(recipe)
    block = EngineBlock.of(old_model, a.engine_states, [lp.output for lp in recipe.loops],
                           [a.inlet_states[lp.name] for lp in recipe.loops], coef)
    fit = identify_heat_rejection(block, _cases(recipe, ds, old_model), old_model.disturbance_names.index(recipe.signals.speed),
                                  rc.burn_in_s, rc.settle_after_speed_s, rc.sensor_lags, rc.forgetting, rc.refine_block)
    wall["rls_s"] = time.perf_counter() - t0
    new_values = {**{k: v[1] for k, v in fit.refined.items()}, **dict(zip(coef, fit.identified.tolist()))}
    new_model = _with_params(old_model, new_values)
    # the new calibration: same maps, heat features from the new coefficients, feedback redesigned
    t0 = time.perf_counter()
    setups = loop_setups(new_model, recipe)
    loops = []
    for st, lc in zip(setups, old.loops):
        design, pi, point, bpoint = design_loop_feedback(st, recipe, lc.feedforward)
        span = st.spec.valve_limits[1] - st.spec.valve_limits[0]
        loops.append(LoopCalibrationData(
            lc.name, lc.output, lc.valve, lc.heater, lc.reference, lc.valve_limits, lc.heater_limits, st.features,
            lc.feedforward, design.fits[0].controller, pi.kp / span, pi.ki / span,
            design.fits[1].controller if len(design.fits) > 1 else None, lc.flow_output, lc.min_heater_flow,
            {"new": point, "baseline": bpoint}))
    name = rc.name or f"{ds.name}"
    new = Calibration(loops, {**old.model, "params": {**old.model.get("params", {}), **new_values}}, engine=name,
                      notes=[f"recalibrated from {old.engine or rc.baseline} with dataset {ds.name} (RLS, {fit.duration_s:g} s of logs)"])
    wall["redesign_s"] = time.perf_counter() - t0
    pp = ds.provenance.get("plant_params") or {}
    a_true = {k: float(pp[k]["value"]) for k in coef if k in pp} or None
    run = RecalibrationRun(recipe, old, new, old_model, new_model, fit, a_true, {"name": ds.name, "sha256": ds.content_sha256()},
                           wall_s=wall)
    if a_true is None or len(a_true) != len(coef):
        run.notes.append("the dataset's provenance has no true coefficients: no before / after on the new engine")
        return run
    t0 = time.perf_counter()
    _before_after(run, ds, ctx)
    wall["proof_s"] = time.perf_counter() - t0
    return run


def _plants(run: RecalibrationRun, ds):
    r = run.recipe
    pp = {k: float(v["value"]) for k, v in (ds.provenance.get("plant_params") or {}).items()}
    new_plant = plant_model(r.plant.name, pp)
    old_params = {k: v for k, v in pp.items()}
    old_params.update({k: float(v) for k, v in zip(run.fit.coefficients, run.fit.old)})
    # the nominal engine: the same rig with the old engine's coefficients (scaled back by the dataset's factor)
    factor = ds.provenance.get("engine_change")
    if factor:
        old_params.update({k: pp[k] / float(factor) for k in run.fit.coefficients})
    return new_plant, plant_model(r.plant.name, old_params)


def _cases_for(recipe, plant, cal: Calibration) -> list[ProofCase]:
    out = []
    for cond in recipe.proof.conditions:
        cyc = build_cycle(recipe, plant, cond)
        heaters = [float(lp.feedforward.heater(lp.features(cyc.d[0], cyc.r[0, lp.reference]))[0]) for lp in cal.loops]
        x0, u0, status = start_state(plant, recipe, cyc, heaters)
        out.append(ProofCase(cond.id, cond, cyc, x0, u0, status))
    return out


def _before_after(run: RecalibrationRun, ds, ctx) -> None:
    r = run.recipe
    new_plant, old_plant = _plants(run, ds)
    g = state_guess(run.old_model, r.loops[0].setpoint)
    old_ctrl, _ = run.old.controllers(g)
    new_ctrl, _ = run.new.controllers(g)
    old_ctrl.name, new_ctrl.name = "before", "after"
    cases_new = _cases_for(r, new_plant, run.old)
    runs = run_matrix(r, new_plant, run.old_model, [old_ctrl], cases_new, ctx.executor, ctx.progress, "new engine, old calibration")
    runs += run_matrix(r, new_plant, run.new_model, [new_ctrl], cases_new, ctx.executor, ctx.progress, "new engine, new calibration")
    nominal, _ = run.old.controllers(g)
    nominal.name = "nominal"
    runs += run_matrix(r, old_plant, run.old_model, [nominal], _cases_for(r, old_plant, run.old), ctx.executor, ctx.progress,
                       "old engine, old calibration")
    for rr in runs:
        run.runs.setdefault(rr.controller, []).append(rr)
    # Fig. 14: a setpoint step with the higher heat rejection, old against new calibration
    f = r.recalibration.figure
    conds = {c.id: c for c in r.proof.conditions}
    cond = conds.get(f.condition) if f.condition else (r.proof.conditions[0] if r.proof.conditions else None)
    if cond is None:
        raise ConfigError(f"recalibration.figure.condition {f.condition!r} is not a proof condition ({list(conds)})")
    loop = next((lp for lp in r.loops if lp.name == (f.loop or r.loops[0].name)), None)
    if loop is None:
        raise ConfigError(f"recalibration.figure.loop {f.loop!r} is not a loop")
    fig_recipe = r.model_copy(deep=True)
    fig_recipe.proof.duration, fig_recipe.proof.settle_s, fig_recipe.proof.steps = f.duration, 300.0, []
    fig_recipe.proof.setpoints = {loop.name: [(0.0, f.setpoints[0]), (f.step_at, f.setpoints[1])]}
    cyc = build_cycle(fig_recipe, new_plant, cond)
    cases = []
    for cal in (run.old, run.new):
        heaters = [float(lp.feedforward.heater(lp.features(cyc.d[0], cyc.r[0, lp.reference]))[0]) for lp in cal.loops]
        x0, u0, status = start_state(new_plant, fig_recipe, cyc, heaters)
        cases.append(ProofCase(cond.id, cond, cyc, x0, u0, status))
    fig_old = run_matrix(fig_recipe, new_plant, run.old_model, [old_ctrl], cases[:1])
    fig_new = run_matrix(fig_recipe, new_plant, run.new_model, [new_ctrl], cases[1:])
    run.fig14 = {"loop": loop.name, "condition": cond.id, "runs": fig_old + fig_new, "cycle": cyc}


def _mean_rmse(runs: list[LoopRun]) -> float:
    v = [m["rmse"] for rr in runs for m in rr.metrics.values()]
    return float(np.mean(v)) if v else math.nan


def metrics(run: RecalibrationRun) -> dict:
    f = run.fit
    out = {
        "a_identified": dict(zip(f.coefficients, f.identified.tolist())),
        "a_old": dict(zip(f.coefficients, f.old.tolist())),
        "a_std_error": dict(zip(f.coefficients, f.std_error.tolist())),
        "sensor_lag_s": f.sensor_lag,
        "log_duration_s": f.duration_s,
        "n_samples": f.n_samples,
        "rls_residual_rms_K": f.rls.residual_rms,
        "fit_residual_rms_K": f.lag_residuals[f.sensor_lag],  # the batch fit's, against the logs' noise
        "block_refined": {k: {"identified": a, "refined": b} for k, (a, b) in f.refined.items()},
    }
    # gated by [recalibration.acceptance]; None where the logs carry no truth (real logs): not shown, so not met
    out["a_max_rel_error"] = out["rmse_after_over_nominal"] = None
    if run.a_true:
        out["a_true"] = run.a_true
        out["a_rel_error"] = {k: v / run.a_true[k] - 1.0 for k, v in out["a_identified"].items()}
        out["a_max_rel_error"] = max(abs(v) for v in out["a_rel_error"].values())
        out["heat_rejection_max_rel_error"] = _heat_error(run)
    if run.runs:
        for k in ("before", "after", "nominal"):
            out[f"rmse_{k}"] = _mean_rmse(run.runs.get(k, []))
        out["rmse_after_over_nominal"] = out["rmse_after"] / out["rmse_nominal"] if out["rmse_nominal"] else None
        conds = {}
        for k, rs in run.runs.items():
            for rr in rs:
                for lp, m in rr.metrics.items():
                    conds.setdefault(f"{lp}-{rr.case}", {})[f"rmse_{k}"] = m["rmse"]
                    conds[f"{lp}-{rr.case}"][f"pct_outside_{k}"] = m["pct_outside"]
        out["conditions"] = conds
    out["wall_s"] = run.wall_s
    return out


def warn_acceptance(run: RecalibrationRun, m: dict, ctx) -> None:
    """What the recalibration did not achieve, as warnings: coefficients the logs do not
    determine (standard error beyond ``max_rel_std_error``) or below zero degrade the run (the
    new calibration rests on figures in doubt); with the truth known, coefficients beyond
    ``max_rel_error`` and an RMSE after recalibration beyond ``max_rmse_over_nominal`` times the
    nominal engine's are said without degrading: they are target figures, judged by
    ``[recalibration.acceptance]`` (exit 1)."""
    rc = run.recipe.recalibration
    rel_se = {k: abs(se / v) if v else math.inf for k, v, se in zip(run.fit.coefficients, run.fit.identified, run.fit.std_error)}
    loose = {k: v for k, v in rel_se.items() if v > rc.max_rel_std_error}
    if loose:
        ctx.warn("recalibration_undetermined", "the logs do not determine " + ", ".join(
            f"{k} (standard error {100 * v:.0f} % of its value)" for k, v in loose.items())
            + f" (accepted: {100 * rc.max_rel_std_error:g} %): longer or richer logs (speeds, loads) are needed", degrades=True)
    negative = [k for k, v in zip(run.fit.coefficients, run.fit.identified) if v < 0]
    if negative:
        ctx.warn("recalibration_negative", f"identified heat-rejection coefficients below zero: {', '.join(negative)}",
                 degrades=True)
    if m.get("a_max_rel_error") is not None and m["a_max_rel_error"] > rc.max_rel_error:
        worst = max(m["a_rel_error"], key=lambda k: abs(m["a_rel_error"][k]))
        ctx.warn("recalibration_inaccurate", f"identified coefficients off the true ones by up to "
                 f"{100 * m['a_max_rel_error']:.0f} % ({worst}; accepted {100 * rc.max_rel_error:g} %)", degrades=False)
    ratio = m.get("rmse_after_over_nominal")
    if ratio is not None and ratio > rc.max_rmse_over_nominal:
        ctx.warn("recalibration_rmse", f"closed-loop RMSE after recalibration {m['rmse_after']:.2f} K is {ratio:.2f} times "
                 f"the nominal engine's {m['rmse_nominal']:.2f} K (accepted {rc.max_rmse_over_nominal:g})", degrades=False)


def _heat_error(run: RecalibrationRun) -> dict:
    """Per loop, the largest relative error of the identified heat rejection over the recipe's speed and load ranges."""
    r = run.recipe
    N, L = np.meshgrid(np.linspace(*r.conditions.ranges["speed"], 27), np.linspace(*r.conditions.ranges["load"], 21))
    p_old = {s.name: float(v) for s, v in zip(run.old_model.params, run.old_model.p)}
    out = {}
    for lp in r.loops:
        a0 = p_old[lp.heat["a0"]]
        q = lambda a1, a2, a3: a0 + a1 * N + a2 * L + a3 * N * L  # noqa: E731
        ident = dict(zip(run.fit.coefficients, run.fit.identified))
        qi = q(*(ident[lp.heat[k]] for k in ("a1", "a2", "a3")))
        qt = q(*(run.a_true[lp.heat[k]] for k in ("a1", "a2", "a3")))
        out[lp.name] = float(np.max(np.abs(qi - qt) / np.abs(qt)))
    return out


def document(run: RecalibrationRun, m: dict) -> Document:
    r = run.recipe
    f = run.fit
    doc = Document(f"{r.name}: recalibration for a new engine from {run.dataset['name']} (§VI)")
    text = [f"Old calibration: {r.recalibration.baseline or r.recalibration.run}; logs: {run.dataset['name']} ({f.duration_s:g} s, {f.n_samples} samples "
            f"per outlet after the burn-in and the settling after speed changes). The feedforward maps are the old ones "
            "(functions of heat rejection and flow); their heat feature now uses the identified coefficients, and the feedback "
            "is redesigned on the model with them.",
            f"Thermocouple lag assumed by the regression: {f.sensor_lag:g} s (least batch residual among "
            f"{', '.join(f'{k:g}' for k in f.lag_residuals)} s); the block's residual on the logs "
            f"{f.lag_residuals[f.sensor_lag]:.3f} K (batch), {f.rls.residual_rms:.3f} K (RLS a-priori, last half), against "
            "the thermocouples' noise" + (f"; block parameters re-estimated on the logs: {', '.join(f.refined)}." if f.refined
                                           else ".")]
    if "rmse_after" in m:
        text.append(f"Closed loop on the new engine: mean RMSE {m['rmse_before']:.3f} K with the old calibration, "
                    f"{m['rmse_after']:.3f} K after recalibration; the old engine under its own calibration: "
                    f"{m['rmse_nominal']:.3f} K (after / nominal = {m['rmse_after_over_nominal']:.3f}).")
    text += run.notes
    s = doc.section("Headline", *text)
    rows = []
    for k, old, v, se in zip(f.coefficients, f.old, f.identified, f.std_error):
        t = run.a_true.get(k) if run.a_true else None
        rows.append([k, old, v, se, t, (v / t - 1) * 100 if t else None])
    s.tables.append(Table("Heat-rejection coefficients (13)", ["coefficient", "old", "identified", "std. error", "true",
                                                              "error [%]"], rows,
                          note="RLS (44)-(45) on the engine block of the identified model; a0 kept at the old engine's value. "
                               "The speed and load terms carry a few per cent of the heat: at 0.2 K of thermocouple noise a "
                               "few minutes of logs fix the product term and the heat itself far better than them."))
    if f.refined:
        s.tables.append(Table("Engine block re-estimated on the logs", ["parameter", "identified", "refined"],
                              [[k, a, b] for k, (a, b) in f.refined.items()],
                              note="output error of the block over the logs (variable projection: the coefficients and the "
                                   "initial block temperatures by least squares inside), before the RLS"))
    if "heat_rejection_max_rel_error" in m:
        s.tables.append(Table("Identified heat rejection over the speed and load ranges", ["loop", "max relative error"],
                              [[k, v] for k, v in m["heat_rejection_max_rel_error"].items()]))
    if "conditions" in m:
        s.tables.append(Table("Closed loop on the new engine", ["id", "RMSE before", "RMSE after", "RMSE nominal engine",
                                                                 "% out before", "% out after"],
                              [[k, c.get("rmse_before"), c.get("rmse_after"), c.get("rmse_nominal"), c.get("pct_outside_before"),
                                c.get("pct_outside_after")] for k, c in m["conditions"].items()]))
    if run.fig14:
        fg = run.fig14
        j = [lp.name for lp in r.loops].index(fg["loop"])
        lp = r.loops[j]
        panels = [Panel(f"{lp.output} [°C]", [Series("setpoint", fg["cycle"].t, fg["cycle"].r[:, j], "step")]
                        + [Series(f"{'nominal' if rr.controller == 'before' else 'optimal'} settings", rr.result.t, rr.y_true[:, j])
                           for rr in fg["runs"]])]
        iv, ih = run.new_model.input_names.index(lp.valve), run.new_model.input_names.index(lp.heater)
        panels.append(Panel("actuators", [Series(f"{lp.valve} ({rr.controller})", rr.result.t, rr.result.u[:, iv], "step") for rr in fg["runs"]]
                            + [Series(f"{lp.heater}/max ({rr.controller})", rr.result.t, rr.result.u[:, ih] / lp.heater_limits[1], "step")
                               for rr in fg["runs"]]))
        s.figures.append(LineFigure(f"Nominal (old) against re-optimised settings, {lp.name} loop, {fg['condition']}: "
                                    f"{r.recalibration.figure.setpoints[0]:g} → {r.recalibration.figure.setpoints[1]:g} °C (Fig. 14)",
                                    "t [s]", panels))
    s2 = doc.section("Timing")
    s2.tables.append(Table("Wall time [s]", ["stage", "s"], [[k, v] for k, v in run.wall_s.items()]))
    return doc


def register(run: RecalibrationRun, m: dict, ctx) -> dict | None:
    """Register the new engine under ``[recalibration] name`` (default: the dataset's): its model
    (the old model's artifact kind with the new coefficients) and its calibration. Only a design
    model stored as an artifact can be registered; a plant's equations leave the run's artifact."""
    import json

    from tmscal import engines
    from tmscal.models.artifacts import save_model

    if not run.recipe.recalibration.store_engine:
        return None
    ref = run.old.model.get("ref", {})
    path = ref.get("artifact") or run.old.model.get("artifact")
    if not path:
        run.notes.append("the old design model is not an artifact (a plant's equations): the new engine is not registered")
        return None
    doc = json.loads(Path(path).read_text(encoding="utf-8"))
    kind, build = doc["payload"]["kind"], doc["payload"].get("build", {})
    name = run.new.engine
    source = {"command": "calibrate", "recalibration": True, "recipe": run.recipe.name, "dataset": run.dataset,
              "baseline": run.recipe.recalibration.baseline or run.recipe.recalibration.run}
    model_entry = engines.add(name, "model", lambda stem: save_model(stem.with_suffix(".json"), run.new_model, kind, build),
                              {"source": source, "heat_rejection": m["a_identified"]}, ctx.store)
    run.new.model = {**run.new.model, "ref": {**ref, "artifact": str(model_entry.file)}, "params": {}}
    cal_entry = engines.add(name, "calibration", lambda stem: run.new.save(stem.with_suffix(".json")),
                            {"source": source, "figures": {k: m.get(k) for k in ("rmse_after", "rmse_nominal")}}, ctx.store)
    return {"name": name, "model_version": model_entry.version, "calibration_version": cal_entry.version,
            "file": str(cal_entry.file)}
