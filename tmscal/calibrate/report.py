"""The calibration's ``summary.json`` metrics and its report document."""

from __future__ import annotations

import math

import numpy as np

from tmscal.calibrate.feedback import response
from tmscal.calibrate.fitness import CLASS_NAMES
from tmscal.document import BarFigure, Document, LineFigure, Panel, Series, Table

TRACE_CONDITIONS = 3


def _n(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def condition_metrics(run) -> dict:
    """``conditions.<loop>-<condition>.{rmse,pct_outside,heater_kWh}_{new,baseline}``."""
    out = {}
    for rr in run.runs:
        for loop, m in rr.metrics.items():
            entry = out.setdefault(f"{loop}-{rr.case}", {})
            for k in ("rmse", "pct_outside", "heater_kWh"):
                entry[f"{k}_{rr.controller}"] = _n(m[k])
    return out


def metrics(run) -> dict:
    loops = {}
    for cal in run.loops:
        fb, v = cal.feedback, cal.validation
        sv = cal.feedforward.stored_values()
        ours = {"lqg": fb.margins_lqg.to_dict(), "pilag": fb.margins_pilag.to_dict()}
        loops[cal.name] = {
            "svm_accuracy": _n(v.accuracy),
            "svm_accuracy_nominal_setpoint": _n(cal.svm_nominal.accuracy) if cal.svm_nominal else None,
            "svm_fitness_tolerance": v.tolerance,
            "svm_accuracy_within_tolerance": _n(v.accuracy_within_tolerance),
            "label_ambiguous_validation": _n(v.label_ambiguous),
            "svm_stored_values": sv["total"],
            "svm_stored_values_by_part": sv,
            "svm_n_support": cal.feedforward.classifier.n_support_,
            "svm_C": cal.feedforward.classifier.C, "svm_sigma": cal.feedforward.classifier.sigma_,
            "svm_features": cal.setup.features.names,
            "thresholds": {"f_lb": cal.feedforward.law.f_lb, "f_ub": cal.feedforward.law.f_ub},
            "class_shares_train": cal.train.class_shares(),
            "class_shares_validation": v.shares_optimal,
            "confusion_validation": v.confusion,
            "fitness_loss_mean": _n(v.fitness_loss_mean), "fitness_loss_p95": _n(v.fitness_loss_p95),
            "n_infeasible_train": cal.train.n_infeasible, "n_infeasible_validation": cal.validate.n_infeasible,
            "n_trim_failed": cal.train.n_trim_failed + cal.validate.n_trim_failed,
            "tables": {str(t.n): {"accuracy": _n(t.accuracy), "accuracy_within_tolerance": _n(t.accuracy_within_tolerance),
                                  "stored_values": t.stored_values} for t in cal.tables},
            "pilag": {**fb.fits[0].controller.to_dict(), "fit_max_db_error": fb.fits[0].max_db_error,
                      "fit_max_deg_error": fb.fits[0].max_deg_error, "band_rad_s": list(fb.fits[0].band)},
            "margins": {"ours": ours, "python_control": fb.margins_control},
            "baseline_pi": {"kp": cal.baseline_pi.kp, "ki": cal.baseline_pi.ki},
            "design_point": cal.design_point,
            "wall_s": cal.wall_s,
        }
    conds = condition_metrics(run)
    ratios = [c["rmse_baseline"] / c["rmse_new"] for c in conds.values()
              if c.get("rmse_new") and c.get("rmse_baseline") is not None]
    first = run.loops[0]
    table_cal = next((c for c in run.loops if c.tables), first)
    out = {
        "svm_accuracy": min((loops[c.name]["svm_accuracy"] for c in run.loops), default=None),
        "svm_stored_values": max((loops[c.name]["svm_stored_values"] for c in run.loops), default=None),
        "svm_accuracy_within_tolerance": min((loops[c.name]["svm_accuracy_within_tolerance"] for c in run.loops
                                              if loops[c.name]["svm_accuracy_within_tolerance"] is not None), default=None),
        "tables": {**{str(t.n): {"accuracy": _n(t.accuracy), "stored_values": t.stored_values} for t in table_cal.tables},
                   **({"svm": {"accuracy": _n(table_cal.svm_nominal.accuracy),
                               "stored_values": table_cal.feedforward.stored_values()["total"]}} if table_cal.svm_nominal else {})},
        "conditions": conds,
        "median_rmse_ratio": _n(np.median(ratios)) if ratios else None,
        "n_conditions": len(conds),
        "n_new_better_rmse": sum(1 for c in conds.values() if c.get("rmse_new") is not None and c.get("rmse_baseline") is not None
                                 and c["rmse_new"] < c["rmse_baseline"]),
        "n_new_not_worse_outside": sum(1 for c in conds.values() if c.get("pct_outside_new") is not None
                                       and c.get("pct_outside_baseline") is not None
                                       and c["pct_outside_new"] <= c["pct_outside_baseline"]),
        "loops": loops,
        "wall_s": run.wall_s,
    }
    out["n_new_not_better_rmse"] = out["n_conditions"] - out["n_new_better_rmse"]
    out["n_new_worse_outside"] = out["n_conditions"] - out["n_new_not_worse_outside"]
    if run.coupling is not None:
        out["coupling"] = {"min_diagonal_ratio": dict(zip(run.coupling.loops, run.coupling.min_diagonal_ratio))}
    out["authority"] = {a.loop: {"valve_over_heater_at_1_rad_s": dict(zip([s[0] for s in a.settings], a.ratio_at_high))}
                        for a in run.authority}
    if run.sensitivity:
        sens = {}
        for s in run.sensitivity:
            changes = [100 * (s.rmse[k] / s.rmse_nominal[k] - 1) for k in s.rmse if s.rmse_nominal.get(k)]
            gains = [abs(v) * 100 for g in s.gain_change.values() for k, v in g.items() if k in ("kp", "ki")]
            sens.setdefault(s.group, {})[f"{s.factor:g}"] = {
                "max_rmse_change_pct": _n(max(changes, key=abs)) if changes else None,
                "feedforward_class_agreement": s.feedforward_same,
                "max_gain_change_pct": _n(max(gains)) if gains else None,
            }
        out["sensitivity"] = sens
    return out


# -- document ---------------------------------------------------------------------------------
def document(run, m: dict) -> Document:
    r = run.recipe
    doc = Document(f"{r.name}: fitness feedforward (SVM) + PI-lag calibration, {', '.join(lp.name for lp in r.loops)} loops")
    _headline(doc, run, m)
    _analysis(doc, run, m)
    for cal in run.loops:
        _loop(doc, run, cal, m["loops"][cal.name])
    _proof(doc, run, m)
    if run.sensitivity:
        _sensitivity(doc, run, m)
    s = doc.section("Timing", "Wall time of each stage.")
    s.tables.append(Table("Wall time [s]", ["stage", "s"], [[k, v] for k, v in run.wall_s.items()]))
    return doc


def _headline(doc, run, m):
    r = run.recipe
    text = [f"Design model: {run.model_info.get('source')}; closed-loop proof on plant {r.plant.name!r} "
            f"(perturb {r.plant.perturb:g}, thermocouple noise {r.plant.noise:g} K)."]
    rows = []
    for cal in run.loops:
        lm = m["loops"][cal.name]
        rows.append([cal.name, lm["svm_accuracy"], lm["svm_accuracy_within_tolerance"], lm["label_ambiguous_validation"],
                     lm["svm_stored_values"], lm["fitness_loss_mean"],
                     lm["pilag"]["fit_max_db_error"], lm["pilag"]["fit_max_deg_error"],
                     lm["margins"]["ours"]["pilag"]["phase_deg"], lm["margins"]["ours"]["pilag"]["gain_db"]])
    if m.get("median_rmse_ratio") is not None:
        text.append(f"Closed loop: the new controller has the lower RMSE on {m['n_new_better_rmse']} of {m['n_conditions']} "
                    f"loop-conditions and is no worse in time outside ±{r.proof.band:g} K on {m['n_new_not_worse_outside']}; "
                    f"median RMSE ratio baseline / new = {m['median_rmse_ratio']:.2f}.")
    s = doc.section("Headline", *text)
    tol = run.recipe.svm.fitness_tolerance
    s.tables.append(Table("Per loop", ["loop", "SVM accuracy", f"within {tol:.0%} of best F", "ambiguous labels",
                                       "stored values", "mean fitness lost", "PI+lag fit max dB",
                                       "max deg", "phase margin [deg]", "gain margin [dB]"], rows,
                          note="Accuracy: share of validation conditions whose computed setting is in the optimal class "
                               "(S0 heater off, S1 on, S2 between); within tolerance: also counting a class whose best "
                               f"candidate has F within {tol:.0%} of the optimum; ambiguous labels: share of validation "
                               "conditions where another class is that close (no map can be expected to get those right). "
                               "Fitness lost: 1 − F(computed)/F(optimal), mean over feasible validation conditions."))
    if m["tables"]:
        s.tables.append(Table("Table III: SVM against lookup tables at the nominal setpoint",
                              ["method", "stored values", "accuracy"],
                              [[("SVM" if k == "svm" else f"{k}^4-cell table"), v["stored_values"], v["accuracy"]]
                               for k, v in m["tables"].items()]))


def _bode(title, w, groups: dict) -> LineFigure:
    lw = np.log10(w)
    return LineFigure(title, "frequency [log10 rad/s]", [Panel("magnitude [dB]", [
        Series(label, lw, 20 * np.log10(np.maximum(mag, 1e-300)), style) for label, (mag, style) in groups.items()])])


def _analysis(doc, run, m):
    s = doc.section("Dynamic analysis (§III)",
                    "Coupling (27): the engine block with the loops' inlet temperatures as inputs, linearised at the "
                    "feedback design condition. Actuator authority (Fig. 6): valve and heater to the outlet temperature, "
                    "each per full-span move, at three actuator settings.")
    c = run.coupling
    if c is not None:
        groups = {}
        for i, a in enumerate(c.loops):
            for j, b in enumerate(c.loops):
                groups[f"G{i + 1}{j + 1}: {b} inlet → {a} outlet"] = (c.magnitude[i, j], "line" if i == j else "dashed")
        s.figures.append(_bode("Loop coupling (27)", c.w, groups))
        s.tables.append(Table("Diagonal over off-diagonal", ["loop (row)", "min over ω of |G_ii| / max |G_ij|", "DC gains"],
                              [[a, c.min_diagonal_ratio[i], ", ".join(f"{v:.3f}" for v in c.dc_gain[i])] for i, a in enumerate(c.loops)],
                              note="The paper finds the diagonal at least 5 times the off-diagonal entries."))
    else:
        s.text.append("Coupling not computed: [analysis] engine_states and inlet_states are not given, or there is one loop.")
    for a in run.authority:
        groups = {}
        for k, (label, _, _) in enumerate(a.settings):
            groups[f"valve, {label}"] = (a.valve[k], "line")
            groups[f"heater, {label}"] = (a.heater[k], "dashed")
        s.figures.append(_bode(f"Actuator authority, {a.loop} loop (Fig. 6)", a.w, groups))
    if run.authority:
        s.tables.append(Table("Valve over heater magnitude at 1 rad/s", ["loop"] + [st[0] for st in run.authority[0].settings],
                              [[a.loop] + a.ratio_at_high for a in run.authority]))


def _loop(doc, run, cal, lm):
    lp = cal.setup.spec
    s = doc.section(
        f"{lp.name} loop: feedforward",
        f"Candidates: {lp.heater} on {run.recipe.fitness.levels} levels over {lp.heater_limits[0]:g}–{lp.heater_limits[1]:g}, "
        f"{lp.valve} trimmed to the setpoint, dropped outside {lp.valve_limits[0]:g}–{lp.valve_limits[1]:g}; fitness "
        f"F = F_r·F_d^η with τ = {run.recipe.fitness.tau:g} s, η = {run.recipe.fitness.eta:g}, horizon "
        f"{run.recipe.fitness.horizon_taus:g} τ. The other loops are held at their setpoints. {cal.train.n_infeasible} of "
        f"{len(cal.train.results)} training conditions have no feasible setting: their class is the saturated one "
        "(S1 when the setpoint is above what the loop reaches, else S0).",
        f"SVM on {', '.join(cal.setup.features.names)}: C = {lm['svm_C']:g}, σ = {lm['svm_sigma']:g} (of the recipe's grid, "
        f"best cross-validated accuracy within {run.recipe.svm.max_stored_values} stored values), {lm['svm_n_support']} "
        f"support vectors, thresholds f_lb = {lm['thresholds']['f_lb']:.3g}, f_ub = {lm['thresholds']['f_ub']:.3g} "
        "(from out-of-fold outputs).",
    )
    panels = []
    series = []
    for r in run.fig8.get(lp.name, []):
        ok = r.feasible
        lab = f"N {r.condition[0]:g}, L {r.condition[1]:g}"
        if ok.any():
            series.append(Series(f"{lab}: feasible", r.slow[ok], r.fast[ok], "line"))
        if r.best >= 0:
            series.append(Series(f"{lab}: optimal", np.array([r.slow[r.best]]), np.array([r.fast[r.best]]), "scatter"))
    if series:
        panels.append(Panel(f"{lp.valve} (bypass ratio)", series))
        s.figures.append(LineFigure(f"Feasible and optimal settings at {lp.setpoint:g} °C, cooling water 20 °C, 0.4 kg/s (Fig. 8)",
                                    f"{lp.heater} [kW]", panels))
    s.tables.append(Table("Class shares", ["set"] + list(CLASS_NAMES.values()),
                          [["training (optimal)"] + list(cal.train.class_shares().values()),
                           ["validation (optimal)"] + list(cal.validation.shares_optimal.values()),
                           ["validation (SVM)"] + list(cal.validation.shares_predicted.values())]))
    s.tables.append(Table("Validation confusion (rows optimal, columns SVM)", ["optimal"] + list(CLASS_NAMES.values()),
                          [[CLASS_NAMES[i]] + row for i, row in enumerate(cal.validation.confusion)]))
    s.tables.append(Table("SVM selection (cross-validated)", ["C", "σ", "CV accuracy", "stored values", "support vectors"],
                          [[c.C, c.sigma, c.cv_accuracy, c.stored_values, c.n_support] for c in cal.candidates]))
    if cal.tables:
        s.tables.append(Table(f"Lookup tables at {lp.setpoint:g} (Table III)", ["cells", "stored values", "accuracy"],
                              [[f"{t.n}^4", t.stored_values, t.accuracy] for t in cal.tables]
                              + [["SVM", cal.feedforward.stored_values()["total"], cal.svm_nominal.accuracy if cal.svm_nominal else None]]))
    # feedback
    fb = cal.feedback
    fit = fb.fits[0]
    w = np.logspace(np.log10(fit.band[0]) - 1.5, np.log10(fit.band[1]) + 1.5, 200)
    Cf = response(fb.compensator, w)
    Cp = fit.controller.response(w)
    lw = np.log10(w)
    fig = LineFigure(f"{lp.name}: LQG compensator and its PI + lag (fit band shaded)", "frequency [log10 rad/s]", [
        Panel("magnitude [dB]", [Series("LQG", lw, 20 * np.log10(np.abs(Cf))), Series("PI + lag", lw, 20 * np.log10(np.abs(Cp)), "dashed")],
              band=None),
        Panel("phase [deg]", [Series("LQG", lw, np.degrees(np.unwrap(np.angle(Cf)))), Series("PI + lag", lw, np.degrees(np.unwrap(np.angle(Cp))), "dashed")]),
    ])
    c = fit.controller
    f2 = doc.section(
        f"{lp.name} loop: feedback",
        f"LQG with integral action on the model linearised at the design condition (heater {cal.design_point['heater']:.3g}, "
        f"{lp.valve} {cal.design_point['valve']:.3g}); weights: output {run.recipe.feedback.output_weight:g}, integral "
        f"{run.recipe.feedback.integral_weight:g}, input {run.recipe.feedback.input_weight:g} (per full span), noise: process "
        f"{run.recipe.feedback.process_noise:g}, measurement {run.recipe.feedback.measurement_noise:g} K². PI + lag (40): "
        f"K_p = {c.kp:.4g} /K, K_i = {c.ki:.4g} /(K s), a = {c.a:.3g} s, b = {c.b:.3g} s, fitted over "
        f"{fit.band[0]:.3g}–{fit.band[1]:.3g} rad/s (max error {fit.max_db_error:.2f} dB, {fit.max_deg_error:.2f}°).",
        f"Baseline (41), the same rule at its own operating point (heater {cal.baseline_point['heater']:.3g}, "
        f"{lp.valve} {cal.baseline_point['valve']:.3g}): PI K_p = {cal.baseline_pi.kp:.4g} /K, K_i = {cal.baseline_pi.ki:.4g} "
        "/(K s) on the valve; in (41) one output u in [-1, 1] drives the valve below 0 and the heater above, each over its span.",
    )
    f2.figures.append(fig)
    rows = []
    for which, ours in (("LQG", fb.margins_lqg), ("PI + lag", fb.margins_pilag)):
        pc = fb.margins_control["lqg" if which == "LQG" else "pilag"]
        rows.append([which, ours.phase, pc["phase_deg"], ours.gain_db, None if pc["gain"] is None else 20 * np.log10(pc["gain"]),
                     ours.w_gain_crossover, pc["w_gain_crossover"]])
    f2.tables.append(Table("Margins: ours and python-control's on the same loop",
                           ["loop", "PM ours [deg]", "PM control", "GM ours [dB]", "GM control [dB]", "ω_c ours", "ω_c control"], rows,
                           note="Gain margin inf: the phase never falls through -180° (python-control may report a phase "
                                "crossover at a numerically huge frequency instead)."))


def _proof(doc, run, m):
    r = run.recipe
    conds = m["conditions"]
    s = doc.section(
        "Closed-loop proof",
        f"Plant {r.plant.name!r} with its rig effects, {len(run.cases)} conditions, {r.proof.duration:g} s after "
        f"{r.proof.settle_s:g} s of settling (not counted), setpoints per loop as the recipe gives them, disturbance steps "
        f"{[(st.t, st.change) for st in r.proof.steps]}. Both controllers start from the same state and see the same noise.",
    )
    ids = list(conds)
    s.figures.append(BarFigure("RMSE to setpoint (Fig. 12)", "RMSE [K]", ids,
                               {"new": [conds[i].get("rmse_new") or 0 for i in ids], "baseline": [conds[i].get("rmse_baseline") or 0 for i in ids]}))
    s.figures.append(BarFigure(f"Time outside ±{r.proof.band:g} K (Fig. 12)", "% of time", ids,
                               {"new": [conds[i].get("pct_outside_new") or 0 for i in ids],
                                "baseline": [conds[i].get("pct_outside_baseline") or 0 for i in ids]}))
    s.tables.append(Table("Per loop and condition", ["id", "RMSE new", "RMSE baseline", "ratio", "% out new", "% out baseline",
                                                     "heater kWh new", "heater kWh baseline"],
                          [[i, c.get("rmse_new"), c.get("rmse_baseline"),
                            (c["rmse_baseline"] / c["rmse_new"]) if c.get("rmse_new") and c.get("rmse_baseline") else None,
                            c.get("pct_outside_new"), c.get("pct_outside_baseline"), c.get("heater_kWh_new"),
                            c.get("heater_kWh_baseline")] for i, c in conds.items()],
                          note="Heater energy is the price of the new strategy (Remark V.1)."))
    by_case = {}
    for rr in run.runs:
        by_case.setdefault(rr.case, {})[rr.controller] = rr
    for case in run.cases[:TRACE_CONDITIONS]:
        rs = by_case.get(case.id, {})
        panels = []
        for j, lp in enumerate(r.loops):
            series = [Series(f"{lp.name} setpoint", case.cycle.t, case.cycle.r[:, j], "step")]
            series += [Series(f"{lp.name} {name}", rr.result.t, rr.y_true[:, j]) for name, rr in rs.items()]
            panels.append(Panel(f"{lp.output} [°C]", series))
        for lp in r.loops:
            iv, ih = run.plant.input_names.index(lp.valve), run.plant.input_names.index(lp.heater)
            panels.append(Panel(f"{lp.name} actuators", [Series(f"{lp.valve} {n}", rr.result.t, rr.result.u[:, iv], "step")
                                                         for n, rr in rs.items()]
                                + [Series(f"{lp.heater}/max {n}", rr.result.t, rr.result.u[:, ih] / lp.heater_limits[1], "step")
                                   for n, rr in rs.items()]))
        s.figures.append(LineFigure(f"Condition {case.id} (Figs. 9, 13)", "t [s]", panels))


def _sensitivity(doc, run, m):
    r = run.recipe
    s = doc.section(
        "Sensitivity (§VI)",
        f"The same calibration on plants with a parameter group scaled by 1 ± {r.proof.sensitivity:g}, and what a redesign on "
        "the correspondingly scaled model would change: agreement of the stored feedforward's class with the re-optimised "
        "one at the test conditions, and the relative change of the PI gains.",
    )
    rows = []
    for sc in run.sensitivity:
        changes = [100 * (sc.rmse[k] / sc.rmse_nominal[k] - 1) for k in sc.rmse if sc.rmse_nominal.get(k)]
        gains = {lp: {k: 100 * v for k, v in g.items()} for lp, g in sc.gain_change.items()}
        rows.append([sc.group, sc.factor, max(changes, key=abs) if changes else None,
                     ", ".join(f"{k} {v:.2f}" for k, v in sc.feedforward_same.items()),
                     "; ".join(f"{lp}: " + ", ".join(f"{k} {v:+.1f} %" for k, v in g.items()) for lp, g in gains.items())])
    s.tables.append(Table("Sensitivity", ["group", "factor", "worst RMSE change [%]", "feedforward class agreement", "gain change"], rows))
