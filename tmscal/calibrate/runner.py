"""``tmscal calibrate`` with ``kind = "fitness-svm"``: the whole of §III-§VI for a plant's loops.

1. dynamic analysis on the design model (coupling (27), actuator authority, Fig. 6);
2. per loop, one at a time: fitness grids, the SVM feedforward and its validation, the lookup
   tables of Table III, the LQG -> PI + lag feedback and the baseline's PI by the same rule;
3. the closed-loop proof of both controllers on the plant (rig effects on) over the test matrix;
4. the §VI sensitivity (±share of the engine's heat-transfer coefficients and masses);
5. the calibration artifact (``artifacts/calibration.json``), the report and the metrics.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from tmscal.calibrate import report
from tmscal.calibrate.analysis import Authority, Coupling, actuator_authority, engine_coupling
from tmscal.calibrate.calibration import Calibration, LoopCalibrationData
from tmscal.calibrate.design import LoopCalibration, calibrate_loop, design_loop_feedback
from tmscal.calibrate.fitness import ConditionFitness, evaluate_condition
from tmscal.calibrate.proof import LoopRun, ProofCase, build_cycle, run_matrix, scaled_params, start_state
from tmscal.calibrate.recipe import CalibrateRecipe
from tmscal.calibrate.setup import LoopSetup, loop_setups, role_values
from tmscal.calibrate.trim import state_guess
from tmscal.errors import ConfigError, SolverError
from tmscal.models.protocol import Model
from tmscal.plants.registry import plant_model
from tmscal.recipes import RunContext, runner

FIG6_SETTINGS = (("AS1: heater 0, γ = 0.5", 0.0, 0.5), ("AS2: heater max, γ = 0.5", None, 0.5), ("AS3: heater 0, γ = 0.9", 0.0, 0.9))
FIG8_CONDITIONS = ((1500.0, 40.0), (2500.0, 80.0), (3500.0, 120.0), (4500.0, 160.0))


@dataclass
class SensitivityCase:
    group: str
    factor: float
    rmse: dict[str, float]
    rmse_nominal: dict[str, float]
    feedforward_same: dict[str, float]
    gain_change: dict[str, dict[str, float]]


@dataclass
class CalibrationRun:
    recipe: CalibrateRecipe
    model: Model
    model_info: dict
    plant: Model
    setups: list[LoopSetup]
    coupling: Coupling | None
    authority: list[Authority]
    fig8: dict[str, list[ConditionFitness]]
    loops: list[LoopCalibration]
    calibration: Calibration
    cases: list[ProofCase]
    runs: list[LoopRun]
    sensitivity: list[SensitivityCase] = field(default_factory=list)
    wall_s: dict = field(default_factory=dict)


def _coupling(model: Model, setups: list[LoopSetup], recipe: CalibrateRecipe) -> tuple[Coupling | None, list[Authority]]:
    """§III at the feedback design condition, every loop at its nominal setpoint with the heaters off."""
    st = setups[0]
    cond = role_values(recipe.feedback.condition, "feedback.condition")
    d = st.disturbances(cond)
    trim = st.problem.trim()
    targets = [st.spec.setpoint] + [h.setpoint for h in st.problem.loop.held]
    res = trim.solve(st.problem.u_default.copy(), d, targets, state_guess(model, st.spec.setpoint))
    w = np.logspace(-4, 0, 60)
    coupling = None
    a = recipe.analysis
    if a.engine_states and len(recipe.loops) > 1 and res.status != "failed":
        inlet = [a.inlet_states.get(lp.name, []) for lp in recipe.loops]
        if not all(inlet):
            raise ConfigError(f"analysis.inlet_states needs every loop ({[lp.name for lp in recipe.loops]}) when engine_states is given")
        coupling = engine_coupling(model, res.x, res.u, d, a.engine_states, [lp.output for lp in recipe.loops], inlet,
                                   [lp.name for lp in recipe.loops], w)
    authority = []
    for s in setups:
        lp = s.spec
        settings = [(label, lp.heater_limits[1] if q is None else q, g) for label, q, g in FIG6_SETTINGS]
        targets = [lp.setpoint] + [h.setpoint for h in s.problem.loop.held]
        try:
            authority.append(actuator_authority(model, s.problem.trim(), lp.name, lp.output, lp.valve, lp.heater,
                                                [lp.valve_limits[1] - lp.valve_limits[0], lp.heater_limits[1] - lp.heater_limits[0]],
                                                s.disturbances(cond), targets, settings, w, res.x))
        except SolverError:
            continue
    return coupling, authority


def _fig8(setups: list[LoopSetup], recipe: CalibrateRecipe) -> dict[str, list[ConditionFitness]]:
    """Fig. 8: candidates and optimum at a few speed-load conditions, cooling water as the paper (20 °C, 0.4 kg/s)."""
    out = {}
    for st in setups:
        trim = st.problem.trim()
        out[st.name] = [evaluate_condition(st.problem, [n, l, 20.0, 0.4], st.spec.setpoint, trim) for n, l in FIG8_CONDITIONS]
    return out


def _calibration(recipe: CalibrateRecipe, loops: list[LoopCalibration], model_info: dict) -> Calibration:
    data = []
    for j, cal in enumerate(loops):
        lp = cal.setup.spec
        span = lp.valve_limits[1] - lp.valve_limits[0]
        fits = cal.feedback.fits
        data.append(LoopCalibrationData(
            name=lp.name, output=lp.output, valve=lp.valve, heater=lp.heater, reference=j,
            valve_limits=tuple(lp.valve_limits), heater_limits=tuple(lp.heater_limits), features=cal.setup.features,
            feedforward=cal.feedforward, valve_pilag=fits[0].controller,
            heater_pilag=fits[1].controller if len(fits) > 1 else None,
            baseline_kp=cal.baseline_pi.kp / span, baseline_ki=cal.baseline_pi.ki / span,
            flow_output=lp.flow, min_heater_flow=lp.min_heater_flow,
            design={"new": cal.design_point, "baseline": cal.baseline_point},
        ))
    return Calibration(data, model_info)


def _cases(recipe: CalibrateRecipe, plant: Model, calibration: Calibration) -> list[ProofCase]:
    cases = []
    for cond in recipe.proof.conditions:
        cyc = build_cycle(recipe, plant, cond)
        heaters = []
        for lp in calibration.loops:
            heaters.append(float(lp.feedforward.heater(lp.features(cyc.d[0], cyc.r[0, lp.reference]))[0]))
        x0, u0, status = start_state(plant, recipe, cyc, heaters)
        cases.append(ProofCase(cond.id, cond, cyc, x0, u0, status))
    return cases


def _sensitivity(recipe, model, plant, setups, calibration, cases, runs, ctx) -> list[SensitivityCase]:
    """§VI: the same calibration on plants with scaled parameter groups; and what a redesign on the
    correspondingly scaled model would change (feedforward classes at the test conditions, gains)."""
    p = recipe.proof
    if p.sensitivity <= 0 or not cases:
        return []
    ids = p.sensitivity_conditions or [c.id for c in cases]
    unknown = [i for i in ids if i not in [c.id for c in cases]]
    if unknown:
        raise ConfigError(f"proof.sensitivity_conditions: {unknown} are not proof conditions ({[c.id for c in cases]})")
    chosen = [c for c in cases if c.id in ids]
    nominal = {(r.case, lp): r.metrics[lp]["rmse"] for r in runs if r.controller == "new" for lp in r.metrics}
    new, _ = calibration.controllers(state_guess(model, recipe.loops[0].setpoint))
    out = []
    for group, patterns in p.sensitivity_groups.items():
        for factor in (1.0 - p.sensitivity, 1.0 + p.sensitivity):
            pp = {**{s.name: float(v) for s, v in zip(plant.params, plant.p)}, **scaled_params(plant, patterns, factor)}
            perturbed = plant_model(recipe.plant.name, pp)
            rs = run_matrix(recipe, perturbed, model, [new], chosen, ctx.executor, ctx.progress,
                            f"sensitivity {group} ×{factor:g}")
            rmse = {f"{lp}-{r.case}": r.metrics[lp]["rmse"] for r in rs for lp in r.metrics}
            rmse_nom = {f"{lp}-{r.case}": nominal.get((r.case, lp)) for r in rs for lp in r.metrics}
            # a redesign on the scaled model: do the optimal classes at the test conditions and the gains move?
            mp = {**{s.name: float(v) for s, v in zip(model.params, model.p)}, **scaled_params(model, patterns, factor)}
            m2 = Model(model.name, model.states, model.inputs, model.disturbances, model.outputs, model.params,
                       np.array([mp[s.name] for s in model.params]), model.f, model.h, dict(model.meta))
            same, gains = {}, {}
            for st, lc in zip(loop_setups(m2, recipe), calibration.loops):
                trim = st.problem.trim()
                agree = []
                for c in chosen:
                    cond = [getattr(c.condition, r) for r in ("speed", "load", "water_temperature", "water_flow")]
                    a = evaluate_condition(st.problem, cond, st.spec.setpoint, trim).optimal_class
                    b = int(lc.feedforward.classes(st.features(st.disturbances(cond), st.spec.setpoint))[0])
                    agree.append(a == b)
                same[st.name] = float(np.mean(agree))
                try:
                    design, _, _, _ = design_loop_feedback(st, recipe, lc.feedforward)
                    c2, c1 = design.fits[0].controller, lc.valve_pilag
                    gains[st.name] = {k: float(getattr(c2, k) / getattr(c1, k) - 1.0) for k in ("kp", "ki", "a", "b")}
                except SolverError:
                    gains[st.name] = {}
            out.append(SensitivityCase(group, factor, rmse, rmse_nom, same, gains))
    return out


def run(recipe: CalibrateRecipe, ctx: RunContext) -> CalibrationRun:
    """The calibration of ``recipe`` (see module); the library entry point of the runner."""
    from tmscal.models.reference import resolve_model

    t_all = time.perf_counter()
    wall = {}
    ref = design_ref(recipe, ctx.store)
    resolved = resolve_model(ref, out_root=ctx.out_root, store=ctx.store)
    model = resolved.model
    model_info = {"source": ref.describe() + (f" (engine {recipe.engine})" if recipe.engine else ""), "name": model.name,
                  **_provenance(resolved), "ref": ref.model_dump(exclude_none=True)}
    plant = plant_model(recipe.plant.name, _plant_params(recipe))
    setups = loop_setups(model, recipe)
    t0 = time.perf_counter()
    coupling, authority = _coupling(model, setups, recipe)
    fig8 = _fig8(setups, recipe)
    wall["analysis_s"] = time.perf_counter() - t0
    table_loops = recipe.tables.loops or [recipe.loops[0].name]
    loops = []
    for st in setups:
        t0 = time.perf_counter()
        loops.append(calibrate_loop(st, recipe, ctx.executor, ctx.progress, tables=st.name in table_loops))
        wall[f"{st.name}_s"] = time.perf_counter() - t0
    calibration = _calibration(recipe, loops, model_info)
    t0 = time.perf_counter()
    cases = _cases(recipe, plant, calibration)
    new, base = calibration.controllers(state_guess(model, recipe.loops[0].setpoint))
    runs = run_matrix(recipe, plant, model, [new, base], cases, ctx.executor, ctx.progress, "closed-loop proof") if cases else []
    wall["proof_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sens = _sensitivity(recipe, model, plant, setups, calibration, cases, runs, ctx)
    wall["sensitivity_s"] = time.perf_counter() - t0
    wall["total_s"] = time.perf_counter() - t_all
    return CalibrationRun(recipe, model, model_info, plant, setups, coupling, authority, fig8, loops, calibration, cases,
                          runs, sens, wall)


def design_ref(recipe: CalibrateRecipe, store=None):
    """The design model's reference: ``[model]``, or the newest model of ``engine``."""
    from tmscal import engines
    from tmscal.models.reference import ModelRef

    if recipe.engine and recipe.engine != "new":
        return ModelRef(artifact=str(engines.latest(recipe.engine, "model", store).file), commands=False)
    return recipe.model


def register_calibration(name: str, calibration: Calibration, meta: dict, store=None):
    """Add ``calibration`` as a new ``calibration`` version of engine ``name`` (never over the last)."""
    from tmscal import engines

    return engines.add(name, "calibration", lambda stem: calibration.save(stem.with_suffix(".json")), meta, store)


def _plant_params(recipe: CalibrateRecipe) -> dict:
    """The plant's parameters: its nominal ones, perturbed by ``[plant] perturb`` (seeded), overridden by ``params``."""
    params = dict(recipe.plant.params)
    if recipe.plant.perturb > 0:
        base = plant_model(recipe.plant.name)
        rng = np.random.default_rng(recipe.plant.seed)
        factors = rng.uniform(1 - recipe.plant.perturb, 1 + recipe.plant.perturb, size=len(base.params))
        fixed = {"C_c", "C_o", "C_w", "T_room"}
        pert = {s.name: float(v * (1.0 if s.name in fixed else f)) for s, v, f in zip(base.params, base.p, factors)}
        params = {**pert, **params}
    return params


def _provenance(resolved) -> dict:
    prov = getattr(resolved, "provenance", None)
    if prov is None:
        return {}
    return prov if isinstance(prov, dict) else getattr(prov, "to_dict", lambda: {})()


def _warn(run: CalibrationRun, ctx: RunContext) -> None:
    r = run.recipe
    for cal in run.loops:
        n = cal.name
        for grid, what in ((cal.train, "training"), (cal.validate, "validation")):
            if grid.n_trim_failed:
                ctx.warn(f"{n}_trim_failed", f"{n}: {grid.n_trim_failed} candidate settings of the {what} grid had no "
                         "steady state (counted as dropped)", degrades=False)
            if grid.n_sim_failed:
                ctx.warn(f"{n}_response_failed", f"{n}: {grid.n_sim_failed} candidate responses of the {what} grid "
                         "diverged (dropped)", degrades=True)
        if not cal.budget_held:
            ctx.warn(f"{n}_svm_budget", f"{n}: no (C, σ) pair keeps the SVM within {r.svm.max_stored_values} stored values; "
                     f"the smallest was taken ({cal.feedforward.stored_values()['total']})", degrades=True)
        for fit, inp in zip(cal.feedback.fits, cal.feedback.inputs):
            if fit.status != "ok":
                ctx.warn(f"{n}_pilag_fit", f"{n}: the PI + lag fit for {inp} did not converge ({fit.message})", degrades=True)
            if fit.controller.b < fit.controller.a:
                ctx.warn(f"{n}_pilag_lead", f"{n}: the fitted filter for {inp} is a lead (b = {fit.controller.b:.3g} s < "
                         f"a = {fit.controller.a:.3g} s): it raises the high-frequency gain", degrades=False)
    for case in run.cases:
        if case.start_status != "ok":
            ctx.warn("proof_start", f"proof condition {case.id}: the plant cannot hold the first setpoints at the "
                     f"feedforward setting ({case.start_status}); the loops start at their valve limits", degrades=False)
    for rr in run.runs:
        if rr.result.status != "ok":
            ctx.warn("proof_diverged", f"{rr.controller} on {rr.case}: {rr.result.message}", degrades=True)
        if rr.result.tally.n_failed:
            ctx.warn("proof_fallback", f"{rr.controller} on {rr.case}: {rr.result.tally.n_failed} controller steps fell back",
                     degrades=True)
    for c in run.runs:
        n_failed = c.result.tally.counts.get("trim_failed", 0)
        if n_failed:
            ctx.warn("proof_trim_failed", f"{c.controller} on {c.case}: the feedforward trim failed {n_failed} times "
                     "(the last feedforward was kept)", degrades=True)


@runner("fitness-svm")
def run_fitness_svm(recipe: CalibrateRecipe, ctx: RunContext):
    if recipe.engine == "new":
        from tmscal.calibrate import new_engine

        rec = new_engine.recalibrate_run(recipe, ctx)
        for note in rec.notes:
            ctx.warn("recalibration_no_truth", note, degrades=False)
        if ctx.artifacts is not None:
            rec.new.save(ctx.artifacts / "calibration.json")
        m = new_engine.metrics(rec)
        new_engine.warn_acceptance(rec, m, ctx)
        m["engine"] = new_engine.register(rec, m, ctx)
        return m, new_engine.document(rec, m), rec.dataset
    res = run(recipe, ctx)
    _warn(res, ctx)
    if ctx.artifacts is not None:
        res.calibration.save(ctx.artifacts / "calibration.json")
    metrics = report.metrics(res)
    if recipe.engine:
        res.calibration.engine = recipe.engine
        entry = register_calibration(recipe.engine, res.calibration, {
            "source": {"command": "calibrate", "kind": recipe.kind, "recipe": recipe.name},
            "figures": {"svm_accuracy": metrics["svm_accuracy"], "svm_stored_values": metrics["svm_stored_values"],
                        "median_rmse_ratio": metrics["median_rmse_ratio"]}}, ctx.store)
        metrics["engine"] = {"name": entry.engine, "version": entry.version, "file": str(entry.file)}
    return metrics, report.document(res, metrics), None
