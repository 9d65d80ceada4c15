"""The report of an ``assess-ocp`` run: headline and targets, the model and its boxes, the check over
the input box, the sweep's raw IPOPT statuses, input and battery plots like the thesis's Figs.
4.10–4.11, the cold case, the replay on the plant against the oracle."""

from __future__ import annotations

import numpy as np

from tmscal.control.ocp import IPOPT_DEFAULTS
from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.ocp_assessment import Assessment, run_key

THESIS = "the thesis (§4.3): IPOPT failed for every horizon beyond 50 s"


def document(a: Assessment, m: dict) -> Document:
    r = a.recipe
    model = a.model_setup.model
    doc = Document(f"{r.name}: optimal-control assessment of {model.name}")
    _summary(doc, a, m)
    _model(doc, a, m)
    _input_box(doc, a)
    _sweep(doc, a, m)
    _plots(doc, a)
    _cold(doc, a, m)
    if a.replay:
        _replay(doc, a, m)
    _settings(doc, a, m)
    return doc


def _fmt(v, spec=".4g"):
    return "–" if v is None else format(v, spec) if isinstance(v, float) else str(v)


def _summary(doc, a: Assessment, m: dict) -> None:
    r = a.recipe
    track0 = list(a.cost.track)[0]
    solved = m["solved_fraction"] * m["n_runs"]
    lines = [
        f"Model: {a.resolved.ref.describe()} ({a.model_setup.model.nx} states, inputs {', '.join(a.model_setup.model.input_names)}). "
        f"Cases from dataset {a.dataset.name!r}: " + "; ".join(
            f"{c.name} = case {c.label} ({c.attrs.get('configuration', '')}, T_amb {c.values.get('T_amb', float('nan')):.1f} °C), "
            f"from t = {r.cases.start_s:g} s, {track0} starting at {c.values.get(track0, float('nan')):.2f} °C" for c in a.cases) + ".",
        f"Cost (3.7): ∫ ({track0} − {a.reference[track0]:g} °C)² dt"
        + (f" + effort {a.cost.effort}" if a.cost.effort else "") + (f" + input moves {a.cost.moves}" if a.cost.moves else "") + ".",
        f"{r.sweep.name.capitalize()} sweep, {a.recipe.bounds.mode} box: {int(round(solved))} of {m['n_runs']} runs Solve_Succeeded "
        f"({m['acceptable_fraction'] * m['n_runs']:.0f} acceptable, {m['skipped']} skipped), up to T = {max(r.sweep.horizons):g} s; "
        f"{THESIS}.",
    ]
    if m.get("inputs_act_fraction") is not None:
        lines.append(f"The inputs act (an input's std ≥ 5 % of its range) in {m['inputs_act_fraction']:.0%} of the solved runs with "
                     f"T ≥ {r.sweep.act_min_horizon_s:g} s; the battery ends nearer T_ref than with the inputs held at the case's "
                     f"initial values in {m['nearer_than_constant_fraction']:.0%} of them (the thesis's inputs were constant).")
        if m.get("inputs_depart_fraction") is not None and m["inputs_act_fraction"] < 1.0:
            lines.append(f"An input departs from the case's held value by ≥ 5 % of its range in {m['inputs_depart_fraction']:.0%} "
                         "of those runs: an optimum that steps the inputs to a bound (or a new level) and holds them there "
                         "has a small standard deviation (the Runs table's max move from held / range).")
    for box, rows in (a.replay or {}).items():
        parts = [f"{c} {_fmt(row.get('ratio'), '.3f')}" for c, row in rows.items()]
        lines.append(f"Replay on the plant, {box} box: the model's T = {r.replay.horizon:g} s, N = {r.replay.intervals} "
                     f"(Δt = {r.replay.horizon / r.replay.intervals:g} s) optimum costs " + ", ".join(parts)
                     + " × the oracle's (the OCP on the plant's own equations under the same box).")
    s = doc.section("Summary", *lines)
    rows = [["Solve_Succeeded for every run", f"{m['solved_fraction']:.0%}", m["solved_fraction"] == 1.0]]
    if m.get("inputs_act_fraction") is not None:
        rows.append([f"inputs act (T ≥ {r.sweep.act_min_horizon_s:g} s)", f"{m['inputs_act_fraction']:.0%}", m["inputs_act_fraction"] == 1.0])
        rows.append(["battery nearer T_ref than constant inputs", f"{m['nearer_than_constant_fraction']:.0%}",
                     m["nearer_than_constant_fraction"] == 1.0])
    for c, row in (a.replay or {}).get("trusted", {}).items():
        ratio = row.get("ratio")
        rows.append([f"replay / oracle ≤ 1.15, {c}, trusted box", _fmt(ratio, ".3f"), ratio is not None and ratio <= 1.15])
    s.tables.append(Table("Targets", ["target", "value", "met"], rows))


def _model(doc, a: Assessment, m: dict) -> None:
    res = a.resolved
    s = doc.section(
        "Model and bounds",
        f"Source: {res.source}; provenance: " + ", ".join(f"{k} = {v}" for k, v in res.provenance.items()
                                                          if k in ("run_dir", "recipe", "run_started", "artifact", "configuration", "candidate")) + ".",
        f"Trusted box: the plant's limits ∩ the {a.trusted_note}, each interval widened by {a.recipe.bounds.margin:.0%} of its width "
        "per side. An optimiser exploits model error wherever the model was not fitted, so the sweep runs in the "
        f"{a.recipe.bounds.mode} box; the replay shows both.",
        f"Plant for the replay and the oracle: {a.plant.name}, {a.plant_params_from}.",
        *(["What the training range narrowed: " + "; ".join(a.model_setup.narrowed) + "."] if a.model_setup.narrowed else []),
        *(["Notes: " + "; ".join(res.notes)] if res.notes else []),
    )
    tb, pb = a.model_setup.boxes["trusted"], a.model_setup.boxes["plant"]
    names = [n for n in [*a.model_setup.model.input_names, *a.model_setup.model.state_names, *a.model_setup.model.output_names]
             if n in tb or n in pb]
    seen, rows = set(), []
    for n in names:
        if n in seen:
            continue
        seen.add(n)
        t, p = tb.get(n, (None, None)), pb.get(n, (None, None))
        rows.append([n, _fmt(p[0]), _fmt(p[1]), _fmt(t[0]), _fmt(t[1])])
    s.tables.append(Table("Boxes", ["channel", "plant lower", "plant upper", "trusted lower", "trusted upper"], rows,
                          note="inputs and states are bounds on w; flows are path constraints at every interval's end"))
    reasons = sorted({o.substeps_reason for o in a.outcomes.values() if o.substeps_reason})
    s.text.append("RK4 sub-steps: " + " | ".join(reasons) + ". The thesis's 'N ≥ 2T' was an explicit integrator unstable "
                  "on the fast states at Δt = T/N, not a property of the problem.")


def _input_box(doc, a: Assessment) -> None:
    s = doc.section(
        "The model over the input box",
        "Before any optimiser: the model free-run over the longest horizon from each case's start with its inputs held "
        "at every corner of the box, beside the plant under the same inputs.")
    rows = []
    for (c, b), ch in a.checks.items():
        w = ch.worst_gap
        rows.append([c, b, len(ch.corners), ch.n_diverged, _fmt(w.max_gap_to_plant if w else None),
                     w.gap_channel if w else "–", _fmt(w.gap_t if w else None),
                     ", ".join(f"{k}={v:g}" for k, v in w.inputs.items()) if w else "–"])
    s.tables.append(Table("Corners", ["case", "box", "corners", "diverged", "worst |model − plant| [K]", "where", "at t [s]",
                                      "at inputs"], rows))
    bad = [line for ch in a.checks.values() for line in ch.outside]
    if bad:
        s.text.append("Where the model diverges or leaves its plausible range: " + "; ".join(bad[:12]) + (" …" if len(bad) > 12 else ""))


def _sweep(doc, a: Assessment, m: dict) -> None:
    r = a.recipe
    s = doc.section(
        f"Sweep ({r.sweep.name})",
        f"T ∈ {{{', '.join(f'{t:g}' for t in r.sweep.horizons)}}} s, N ∈ {{{', '.join(f'{f:g}·T' for f in r.sweep.interval_factors)}}} "
        f"(N ≤ {r.sweep.max_intervals}), {r.bounds.mode} box. Status is IPOPT's raw return_status. Wall time for all solves "
        f"{m['solves_wall_s']:.0f} s of a {r.sweep.budget_s:g} s budget ({m['skipped']} skipped); compiling first took "
        f"{m['compile_s']:.0f} s.")
    rows = []
    for key, v in m["runs"].items():
        T, N, c = key.split("_")
        rows.append([float(T), int(N), c, v["status"], v["iterations"], v["solve_s"], v.get("chain_s"), v["objective"],
                     v["input_std_frac"],
                     v.get("input_move_frac"), v["T_bat_end"], v["T_bat_end_constant_inputs"], v.get("guess") or "–"])
    s.tables.append(Table("Runs", ["T [s]", "N", "case", "status", "iterations", "solve [s]", "from nothing [s]",
                                   "objective [K²·s]",
                                   "max input std / range", "max move from held / range", "T_bat end [°C]",
                                   "T_bat end, constant inputs [°C]",
                                   "initial point"], rows,
                          note=f"Hessian: {r.solver.hessian}; from nothing: this solve plus every solve its initial point "
                               "came from (its chain's coarser meshes and presolves); initial point: a simulation with the case's inputs held, "
                               "or the named run's optimum interpolated onto this mesh (continuation, from a presolve: see Presolves)"))
    s.tables.append(Table("Statuses", ["status", "runs"], sorted(m["status_counts"].items())))
    if m.get("presolves"):
        s.tables.append(Table(
            "Presolves", ["presolve", "start", "T [s]", "N", "status", "iterations", "solve [s]", "objective [K²·s]"],
            [[k, v["start"], v["horizon_s"], v["intervals"], v["status"], v["iterations"], v["solve_s"], v["objective"]]
             for k, v in m["presolves"].items()],
            note=f"each chain's first run starts from the best of its coarse presolves (Δt ≈ {r.solver.presolve_dt_s:g} s, "
                 f"starts: {', '.join(r.solver.starts)}): the OCP has several local optima (measured: the hot T = 1800 s "
                 "problem's V2 switch at 330 s from the case's inputs, 470 s from the box midpoint, objectives 0.3 % apart)"))


def _traj_figure(a: Assessment, o, case: str, T: float, title: str) -> LineFigure:
    model = a.model_setup.model
    track0 = list(a.cost.track)[0]
    yi = model.output_names.index(track0)
    const = a.constant[case]
    k = min(int(round(T)) + 1, len(const["t"]))
    panels = [Panel(f"{track0} [°C]", [
        Series(f"{track0}, OCP (model)", o.t, o.y[:, yi]),
        Series(f"{track0}, inputs held (model)", const["t"][:k], const["y"][:k, yi]),
        Series("T_ref", np.array([0.0, T]), np.full(2, a.reference[track0]), "step"),
    ])]
    valves = [i for i, s in enumerate(model.inputs) if s.unit == "1"]
    others = [i for i in range(model.nu) if i not in valves]
    tt = o.t[:-1]
    if valves:
        panels.append(Panel("valves [1]", [Series(model.input_names[i], tt, o.u[:, i], "step") for i in valves]))
    if others:
        panels.append(Panel("other inputs", [Series(f"{model.input_names[i]} [{model.inputs[i].unit}]", tt, o.u[:, i], "step")
                                             for i in others]))
    return LineFigure(title, "t [s]", panels)


def _plots(doc, a: Assessment) -> None:
    s = doc.section("Inputs and battery temperature",
                    "As the thesis's Figs. 4.10–4.11 (inputs under the cold climate), for the runs the recipe names, both cases.")
    for T, N in a.recipe.sweep.plots:
        for c in a.cases:
            o = a.outcomes.get(run_key(float(T), int(N), c.name))
            if o is None or not o.success:
                continue
            s.figures.append(_traj_figure(a, o, c.name, float(T), f"T = {T:g} s, N = {N}, {c.name} case: {o.status}"))


def _cold(doc, a: Assessment, m: dict) -> None:
    cold = [c for c in a.cases if c.name == "cold"]
    if not cold:
        return
    track0 = list(a.cost.track)[0]
    ref = a.reference[track0]
    rows, best = [], None
    for key, v in m["runs"].items():
        if key.endswith("_cold") and v["T_bat_end"] is not None and v["T_bat_end_constant_inputs"] is not None:
            gain = v["T_bat_end"] - v["T_bat_end_constant_inputs"]
            rows.append([key.split("_")[0], key.split("_")[1], v["T_bat_end"], v["T_bat_end_constant_inputs"], gain])
            best = gain if best is None else max(best, gain)
    c = cold[0]
    lines = [
        f"At {c.values.get('T_amb', float('nan')):.0f} °C the BEV plant has no heater: the battery warms only by its own Joule "
        f"heat and by drive heat through the coupling exchanger. T_ref = {ref:g} °C is out of reach within the horizon, so "
        "the tracking cost is dominated by an offset no input removes; the OCP's worth there is how much warmer it gets "
        "the battery than fixed inputs do."]
    if best is not None:
        lines.append(f"Over the sweep the OCP ends the battery up to {best:.2f} K warmer than the case's initial inputs held.")
    rp = (a.replay or {}).get(a.recipe.bounds.mode, {}).get("cold")
    if rp and rp.get("T_bat_end_replay") is not None:
        lines.append(f"On the plant (T = {a.recipe.replay.horizon:g} s): {track0} ends at {rp['T_bat_end_replay']:.2f} °C with the "
                     f"model's optimum, {_fmt(rp.get('T_bat_end_oracle'), '.2f')} °C with the oracle's, "
                     f"{_fmt(rp.get('T_bat_end_constant_inputs_plant'), '.2f')} °C with the inputs held.")
    s = doc.section("The cold case", *lines)
    if rows:
        s.tables.append(Table("Warming", ["T [s]", "N", "T_bat end, OCP [°C]", "T_bat end, constant [°C]", "gain [K]"], rows))


def _replay(doc, a: Assessment, m: dict) -> None:
    r = a.recipe.replay
    track0 = list(a.cost.track)[0]
    s = doc.section(
        "Replay on the plant",
        f"Is the model good enough to plan with? Its T = {r.horizon:g} s, N = {r.intervals} (Δt = {r.horizon / r.intervals:g} s, "
        "[replay] intervals) optimum, replayed open loop on the plant, against the oracle: the same OCP on the plant's own "
        "equations under the same box and mesh. Ratio = the replay's cost / "
        "the oracle's (1 is as good as knowing the plant); inputs held at the case's initial values for scale.")
    rows = []
    for box, rr in a.replay.items():
        for c, row in rr.items():
            rows.append([box, c, row["model_status"], row["oracle_status"], row.get("replay_cost"), row.get("oracle_cost"),
                         row.get("ratio"), row.get("constant_ratio"), row.get("T_bat_end_model"), row.get("T_bat_end_replay"),
                         row.get("T_bat_end_oracle"), row.get("T_bat_end_constant_inputs_plant"), row.get("max_gap_K"),
                         f"{row.get('gap_channel', '–')} at {_fmt(row.get('gap_t'))} s"])
    s.tables.append(Table("Replay", ["box", "case", "model OCP", "oracle OCP", "replay cost", "oracle cost", "ratio",
                                     "constant / oracle", "T_bat end model", "replay", "oracle", "constant",
                                     "max |model − plant| [K]", "where"], rows))
    model = a.model_setup.model
    for box, rr in a.replay.items():
        for c, row in rr.items():
            arr = row.get("_arrays")
            mo = a.outcomes.get(row["model_key"])
            oo = a.outcomes.get(row["oracle_key"])
            if arr is None or mo is None:
                continue
            pi = arr["plant_names"].index(track0)
            series = [Series(f"{track0}, model's prediction", mo.t, mo.y[:, model.output_names.index(track0)]),
                      Series(f"{track0}, replayed on the plant", arr["t"], arr["plant_y"][:, pi])]
            if oo is not None and oo.success:
                series.append(Series(f"{track0}, oracle", oo.t, oo.y[:, a.plant.output_names.index(track0)]))
            panels = [Panel(f"{track0} [°C]", series)]
            for i, n in enumerate(model.input_names):
                ss = [Series(f"{n}, model's optimum", mo.t[:-1], mo.u[:, i], "step")]
                if oo is not None and oo.success and n in a.plant.input_names:
                    ss.append(Series(f"{n}, oracle", oo.t[:-1], oo.u[:, a.plant.input_names.index(n)], "step"))
                panels.append(Panel(f"{n} [{model.inputs[i].unit}]", ss))
            s.figures.append(LineFigure(f"Replay, {box} box, {c} case: ratio {_fmt(row.get('ratio'), '.3f')}", "t [s]", panels))


def _settings(doc, a: Assessment, m: dict) -> None:
    opts = {**IPOPT_DEFAULTS, **a.recipe.solver.ipopt}
    s = doc.section(
        "Solver settings",
        "IPOPT with an exact Hessian of the Lagrangian, assembled with the constraint Jacobian and the objective gradient "
        "from per-interval CasADi functions; states, inputs and constrained outputs scaled to [0, 1] over their bounds; the "
        "initial guess a simulation with the case's initial inputs held, or a coarser or presolved optimum (continuation); each "
        "run's max_wall_time the budget left.",
        f"Compilation: {a.compile_note}.")
    s.tables.append(Table("IPOPT options", ["option", "value"], [[k, str(v)] for k, v in opts.items()]))
