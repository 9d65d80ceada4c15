"""The report of a closed-loop run: a headline per condition, the trajectories, each controller's setup, every metric."""

from __future__ import annotations

import numpy as np

from tmscal.document import BarFigure, Document, LineFigure, Panel, Series, Table


def _fmt(v, digits=4):
    if v is None:
        return None
    if isinstance(v, float):
        return float(f"{v:.{digits}g}")
    return v


def document(recipe, outcomes: dict, metrics: dict, plant_name: str) -> Document:
    """The report of a closed-loop recipe.

    Parameters
    ----------
    recipe : ClosedLoopRecipe
    outcomes : dict of (controller, condition) to LoopOutcome
    metrics : dict
        The run's summary metrics (``controllers.<name>.<condition>.*``, ``comparison``).
    """
    ctrls = list(recipe.controllers)
    conds = list(recipe.conditions)
    named = list(recipe.metrics)
    doc = Document(f"{recipe.name}: {', '.join(ctrls)} on {plant_name} over {recipe.cycle.name}")
    track = list(recipe.cost.track)
    energy = list(recipe.cost.energy)
    cost_text = " + ".join([f"{w:g}·({n} − r)²" for n, w in recipe.cost.track.items()] +
                           [f"{w:g}·{n}" for n, w in recipe.cost.energy.items()]) or "none"
    head = doc.section(
        "Headline",
        f"Each controller ran on the plant {plant_name!r} (the real system: perturb {recipe.plant.perturb:g}, seed "
        f"{recipe.plant.seed}) over each condition; model-based controllers predicted with their own model. "
        f"The cost is Σ ℓ·dt with ℓ = {cost_text}, on the plant's true outputs.",
    )
    compare = metrics.get("comparison", {})
    for cond in conds:
        rows = []
        for c in ctrls:
            m = metrics["controllers"][c][cond]
            rows.append([c, _fmt(m["cost"]), *[_fmt(compare.get(cond, {}).get(c, {}).get(f"cost_ratio_{o}")) for o in _against(recipe)],
                         *[_fmt(m.get(k)) for k in named], _status(m), _fmt(m["solve_ms_median"]), _fmt(m["solve_ms_p99"]),
                         m["n_fallback"]])
        head.tables.append(Table(f"Condition {cond}", ["controller", "cost", *[f"cost / {o}" for o in _against(recipe)], *named,
                                                        "steps by status", "step ms median", "step ms p99", "fallbacks"], rows))
    if len(ctrls) > 1:
        head.figures.append(BarFigure("Cost by controller and condition", "cost", ctrls,
                                      {cond: [metrics["controllers"][c][cond]["cost"] or 0.0 for c in ctrls] for cond in conds}))

    for cond in conds:
        s = doc.section(f"Trajectories: {cond}")
        panels = []
        first = outcomes[(ctrls[0], cond)]
        for name in track or list(first.r):
            series = [Series(c, outcomes[(c, cond)].t, outcomes[(c, cond)].y_true[name]) for c in ctrls if name in outcomes[(c, cond)].y_true]
            if name in first.r:
                series.append(Series(f"{name} reference", first.t, first.r[name], "dashed"))
            panels.append(Panel(name, series))
        for name in energy:
            panels.append(Panel(f"{name} [kW]", [Series(c, outcomes[(c, cond)].t, outcomes[(c, cond)].y_true[name]) for c in ctrls]))
        s.figures.append(LineFigure(f"Tracked outputs and priced powers, {cond}", "t [s]", panels))
        for c in ctrls:
            o = outcomes[(c, cond)]
            s.figures.append(LineFigure(f"Inputs of {c}, {cond}", "t [s]",
                                        [Panel(n, [Series(n, o.t, o.u[n], "step")]) for n in o.u]))
    for p in getattr(recipe, "plots", []):
        s = doc.section(p.title)
        for cond in conds:
            s.figures.append(LineFigure(f"{p.title}, {cond}", "t [s]", [_panel(p, panel, outcomes, ctrls, cond) for panel in p.panels]))
    for c in ctrls:
        spec = recipe.controllers[c]
        s = doc.section(f"Controller {c} ({spec['type']})", spec.get("description", ""))
        o = outcomes[(c, conds[0])]
        info = o.info
        rows = [[k, str(v)] for k, v in sorted(info.items()) if k not in ("modes", "mode_solves", "mode_steps", "ipopt", "objective")]
        s.tables.append(Table("Setup", ["setting", "value"], rows))
        if info.get("ipopt"):
            s.tables.append(Table("IPOPT options", ["option", "value"], [[k, str(v)] for k, v in sorted(info["ipopt"].items())]))
        for cond in conds:
            oc = outcomes[(c, cond)]
            for mode in oc.info.get("modes", []):
                s.tables.append(Table(f"Mode {mode['name']} ({cond}): bounds", ["signal", "lower", "upper"],
                                      [[n, _fmt(a), _fmt(b)] for n, (a, b) in {**mode["inputs"], **mode["states"]}.items()],
                                      note=mode.get("note", "")))
            if oc.model.get("notes"):
                s.text.append(f"{cond}: " + "; ".join(oc.model["notes"]))
            for prov in oc.model.get("provenance", []):
                if prov.get("source") == "step_test":
                    s.tables.extend(_step_test_tables(prov, cond))
            m = metrics["controllers"][c][cond]
            s.tables.append(Table(f"Steps by status, {cond}", ["status", "count"], [[k, v] for k, v in sorted(m["status_counts"].items())],
                                  note=f"{m['n_failed']} failed (first: {m['failures'][:5]}); fallback acted {m['n_fallback']} times; "
                                       f"mode steps {m.get('mode_steps', {})}"))
    full = doc.section("All metrics")
    for cond in conds:
        keys = [k for k in metrics["controllers"][ctrls[0]][cond] if not isinstance(metrics["controllers"][ctrls[0]][cond][k], (dict, list))]
        full.tables.append(Table(f"{cond}", ["metric", *ctrls], [[k, *[_fmt(metrics["controllers"][c][cond].get(k)) for c in ctrls]] for k in keys]))
    return doc


def _step_test_tables(prov: dict, cond: str) -> list:
    """The model identified from step tests: its fit per channel, time constants and preview gains."""
    fit = prov["fit"]
    taus = ", ".join(f"{v:.0f}" for v in fit["time_constants_s"])
    point = ", ".join(f"{k} {v:g}" for k, v in {**prov["operating_point"]["u"], **prov["operating_point"]["d"]}.items())
    out = [Table(f"Prediction model from step tests ({cond}): free-run fit over the tests",
                 ["state", "RMSE", "RMSE holding the start"],
                 [[k, _fmt(v), _fmt(fit["rmse_hold"][k])] for k, v in fit["rmse"].items()],
                 note=f"{fit['method']}, status {fit['status']}; time constants {taus} s; steps in "
                      f"{', '.join(f'{n} ±{a:g}' for n, a in zip(prov['excited'], prov['amplitudes']))} at {point}")]
    gains = prov.get("disturbance_preview") or {}
    if gains:
        out.append(Table(f"Preview of the measured disturbances ({cond})", ["disturbance", "moves with", "gain"],
                         [[k, src, _fmt(g)] for k, row in gains.items() for src, g in row.items()]))
    return out


def _panel(plot, names, outcomes, ctrls, cond) -> Panel:
    """One panel of a recipe's plot: each chosen controller's run of each signal, and the limits."""
    who = plot.controllers or ctrls
    series = []
    for c in who:
        o = outcomes[(c, cond)]
        for n in names:
            v = o.y_true.get(n, o.u.get(n, o.d.get(n)))
            label = " ".join(x for x in (c if len(who) > 1 else "", n if len(names) > 1 or len(who) == 1 else "") if x)
            series.append(Series(label, o.t, np.asarray(v, dtype=float), "step" if n in o.u else "line"))
    t = outcomes[(who[0], cond)].t
    for n in names:
        if n in plot.limits:
            series.append(Series(f"{n} limit {plot.limits[n]:g}", t[[0, -1]], np.full(2, plot.limits[n]), "dashed"))
    return Panel(", ".join(names), series)


def _against(recipe) -> list[str]:
    return [c for c in getattr(recipe, "compare", None) or [] if c in recipe.controllers]


def _status(m: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in sorted(m["status_counts"].items()))
