"""The report of a ``greybox`` identify run: headline, parameters, each step's fit and findings, validation."""

from __future__ import annotations

import numpy as np

from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.identify.greybox.pipeline import GreyboxResult
from tmscal.plants import dyno as D

TRACE_EVERY_S = 5


def _fmt(v, digits=4):
    return None if v is None or (isinstance(v, float) and not np.isfinite(v)) else float(f"{v:.{digits}g}")


def _best(m: dict, channel: str) -> str:
    """The least of the simple baselines (hold, mean, static fit on the inputs) of ``channel``, in words."""
    b = m["baselines"].get(channel) or {}
    if not b:
        return "(none: no validation cases)"
    name = min(b, key=b.get)
    return f"{b[name]:.3g} K ({name})"


def _headline(res: GreyboxResult, m: dict, entry) -> list[str]:
    c, o = m["validation_rmse_coolant_K"], m["validation_rmse_oil_K"]
    bc, bo = m["baseline_rmse_coolant_K"], m["baseline_rmse_oil_K"]
    lines = [f"Two-step grey-box identification of the dyno TMS (Vermillion, Sun, Butts) on dataset {res.dataset.name!r}: "
             f"{m['n_identifiable']} of {m['n_parameters']} parameters determined by the data, "
             f"{len(res.steady_points)} steady points, {len(res.validation)} validation cases."]
    if c is not None:
        lines.append(f"Validation (the whole identified plant in free run on the validation campaign): engine-outlet RMSE "
                     f"{c:.3g} K coolant, {o:.3g} K oil; holding the first measured temperature gives {bc:.3g} K and "
                     f"{bo:.3g} K, the best simple baseline {_best(m, 'T_eng_out_c')} and {_best(m, 'T_eng_out_o')}.")
    else:
        lines.append("Validation: the identified plant did not run through every validation case (see warnings).")
    if m["max_rel_error_identifiable"] is not None:
        lines.append(f"Against the plant's true parameters (known for simulated data): the worst identifiable parameter is "
                     f"{100 * m['max_rel_error_identifiable']:.3g} % off.")
    if res.refine:
        lines.append(f"Joint refinement on simulation error: {'kept' if res.refine.get('kept') else 'not kept'} "
                     f"({res.refine.get('training_rmse_before_K', float('nan')):.3g} -> "
                     f"{res.refine.get('training_rmse_after_K', float('nan')):.3g} K on its own records).")
    if entry is not None:
        lines.append(f"Registered as engine {entry.engine!r}, model version {entry.version} ({entry.file}).")
    return lines


def _parameter_table(res: GreyboxResult, m: dict) -> Table:
    rows = []
    units = D.param_units()
    for k, p in m["parameters"].items():
        rows.append([k, _fmt(p["value"]), _fmt(p["ci95"], 3), units.get(k, ""), _fmt(p["true"]),
                     None if p["rel_error"] is None else _fmt(100 * p["rel_error"], 3), "yes" if p["identifiable"] else "no"])
    return Table("parameters (95 % half-widths from the Jacobian and the residual variance)",
                 ["parameter", "value", "± 95 %", "unit", "true", "error (%)", "identifiable"], rows,
                 note="Not identifiable: the data cannot tell the parameter apart (a direction the Jacobian does not "
                      "see, a fit that ran into its bound, or a one-flow heater); its value then is the recipe's start "
                      "or what the refinement made of it. The fluids' specific heats are properties, never fitted.")


def _steady_table(res: GreyboxResult) -> Table:
    labels = {i: c.get("label", str(i)) for i, c in enumerate(res.dataset.cases)}
    rows = [[labels[p.case], p.t_start, p.t_end, _fmt(p.mean["N"]), _fmt(p.mean["L"]), _fmt(p.mean["T_eng_out_c"]),
             _fmt(p.mean["T_eng_out_o"]), _fmt(p.mean["gamma_c"], 3), _fmt(p.mean["gamma_o"], 3),
             _fmt(max(abs(v) for v in p.max_slope.values()), 2)] for p in res.steady_points]
    return Table("steady points kept (means over each window)",
                 ["case", "from (s)", "to (s)", "N", "L", "T_out c", "T_out o", "γ c", "γ o", "max |slope| (per s)"], rows)


def _validation_figure(res: GreyboxResult, v) -> LineFigure:
    k = slice(None, None, TRACE_EVERY_S)
    t = v.t[k]
    panels = [Panel(f"{name} (degC)", [Series("measured", t, v.measured[name][k]), Series("model", t, v.simulated[name][k], "dashed")])
              for name in ("T_eng_out_c", "T_eng_out_o")]
    fr = res.dataset.table[res.dataset.table["case"] == next(i for i, c in enumerate(res.dataset.cases)
                                                            if c.get("label", str(i)) == v.name)]
    n = len(v.t)
    panels.append(Panel("bypass ratio γ (1)", [Series(g, t, fr[g].to_numpy()[:n][k], "step") for g in ("gamma_c", "gamma_o")]))
    panels.append(Panel("heater (kW), speed (krpm), load (100 N·m)",
                        [Series("Q_ht_c", t, fr["Q_ht_c"].to_numpy()[:n][k], "step"),
                         Series("N", t, fr["N"].to_numpy()[:n][k] / 1000, "step"),
                         Series("L", t, fr["L"].to_numpy()[:n][k] / 100, "step")]))
    return LineFigure(f"{v.name}: RMSE {v.rmse['T_eng_out_c']:.3g} K coolant, {v.rmse['T_eng_out_o']:.3g} K oil "
                      f"({v.status})", "t (s)", panels)


def document(res: GreyboxResult, m: dict, entry=None) -> Document:
    """The report :class:`~tmscal.document.Document` of a grey-box run."""
    doc = Document(f"identify greybox: {res.recipe.name}")
    doc.section("Headline", *_headline(res, m, entry))
    doc.section("Parameters").tables.append(_parameter_table(res, m))
    det = res.step("steady-state detection").detail
    lim = det["slope_limits"].values()
    s = doc.section("Steady-state detection",
                    f"Window {res.recipe.steady_state.window_s:g} s, every temperature's slope below its limit "
                    f"({det['rule']}: {min(lim):.3g} to {max(lim):.3g} K/s) and the bypass ratios' below "
                    f"{res.recipe.steady_state.slope_gamma_s:g} /s, speed, load and heaters constant; one point per "
                    f"run of steady samples, its last window: {len(res.steady_points)} steady points.")
    s.tables.append(_steady_table(res))
    for step in res.steps:
        if step.name in ("steady-state detection", "validation"):
            continue
        sec = doc.section(f"Step: {step.name}", f"status {step.status}, {step.wall_s:.2f} s.", *step.findings)
        if step.fit is not None:
            f = step.fit
            sec.tables.append(Table(f"{step.name}: fit", ["parameter", "value", "± 95 %"],
                                    [[n, _fmt(v), _fmt(c, 3)] for n, v, c in zip(f.names, f.value, f.ci95)],
                                    note=f"{f.status}; {f.residual.size} residuals, σ² = {f.sigma2:.3g}; "
                                         + "; ".join(f.identifiability.findings())))
        if step.name.startswith("heater") and "per_flow" in step.detail:
            rows = [[_fmt(W, 3), *[_fmt(pf["parameters"][c]["value"]) for c in ("d1", "d0", "b0", "c1")]]
                    for W, pf in zip(step.detail["flows"], step.detail["per_flow"])]
            sec.tables.append(Table("transfer function (20) at each heater flow", ["W_ht (kg/s)", "d1", "d0", "b0", "c1"], rows))
    val = doc.section("Validation: the whole identified plant on the validation campaign",
                      "Free runs from each case's first sample (measured states as measured, engine blocks and heater "
                      "coils quasi-steady), driven by the logged commands and disturbances.")
    val.figures.extend(_validation_figure(res, v) for v in res.validation if len(v.t) > 1)
    val.tables.append(Table("validation RMSE per case (K)", ["case", "status", *D.TEMPERATURES],
                            [[v.name, v.status, *[_fmt(v.rmse[k], 3) for k in D.TEMPERATURES]] for v in res.validation]))
    doc.section("Timing").tables.append(Table("wall time per step (s)", ["step", "s"], [[k, _fmt(v, 3)] for k, v in res.stage_s.items()]))
    return doc
