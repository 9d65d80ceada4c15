"""``tmscal validate``: controllers closed-loop on a plant over cycles, with their metrics.

Recipe kinds here: ``pi`` (one PI with anti-windup over schedules: the demo) and
``closed_loop`` (:mod:`tmscal.loop_recipe`: several controllers of any type × several
conditions, plant and prediction models apart, one loop per pair spread over the run's executor).
"""

from __future__ import annotations

import numpy as np
from pydantic import Field

from tmscal import metrics as M
from tmscal.closedloop import ClosedLoopResult, Cycle, run_closed_loop
from tmscal.control.pi import PIController
from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model
from tmscal.plants.registry import plant_model
from tmscal.progress import Progress
from tmscal.recipes import Recipe, Section, register, runner


class PlantSpec(Section):
    name: str
    params: dict[str, float] = Field(default_factory=dict)
    x0: dict[str, float] = Field(default_factory=dict)
    u0: dict[str, float] = Field(default_factory=dict)


class ScheduleCycle(Section):
    """A cycle of piecewise-constant schedules: ``name = [[t0, v0], [t1, v1], ...]`` (value from t_i on)."""

    name: str = "schedule"
    duration: float = Field(gt=0)
    dt: float = Field(gt=0)
    references: dict[str, list[tuple[float, float]]]
    disturbances: dict[str, list[tuple[float, float]]] = Field(default_factory=dict)


class PISpec(Section):
    output: str
    input: str
    kp: float
    ti: float = Field(gt=0)
    tt: float | None = Field(default=None, gt=0)
    u_ff: float = 0.0
    direction: str = "heating"


class LoopMetricsSpec(Section):
    band: float = Field(default=1.0, gt=0, description="± band around the reference for time outside band")
    window_s: float = Field(default=300.0, gt=0, description="window of the max − min fluctuation metric")


class ClosedLoopRecipe(Recipe):
    plant: PlantSpec
    cycle: ScheduleCycle
    noise: dict[str, float] = Field(default_factory=dict, description="measurement noise σ per output")
    metrics: LoopMetricsSpec = Field(default_factory=LoopMetricsSpec)


@register("pi", "validate")
class PIRecipe(ClosedLoopRecipe):
    controller: PISpec


def schedule(points, t: np.ndarray, what: str) -> np.ndarray:
    """A piecewise-constant schedule ``[[t_i, v_i], ...]`` sampled at ``t``, shape (n_t,)."""
    pts = sorted((float(a), float(b)) for a, b in points)
    if not pts or pts[0][0] > t[0]:
        raise ConfigError(f"schedule {what!r} must start at or before t = {t[0]:g} s")
    times = np.array([a for a, _ in pts])
    values = np.array([b for _, b in pts])
    return values[np.searchsorted(times, t, side="right") - 1]


def build_cycle(spec: ScheduleCycle, plant: Model) -> Cycle:
    t = np.arange(0.0, spec.duration + 0.5 * spec.dt, spec.dt)
    missing = [n for n in plant.disturbance_names if n not in spec.disturbances]
    if missing:
        raise ConfigError(f"cycle {spec.name!r}: no schedule for the plant's disturbances {missing}")
    unknown = [n for n in spec.disturbances if n not in plant.disturbance_names]
    if unknown:
        raise ConfigError(f"cycle {spec.name!r}: {unknown} are not disturbances of plant {plant.name!r} ({plant.disturbance_names})")
    bad_refs = [n for n in spec.references if n not in plant.output_names]
    if bad_refs:
        raise ConfigError(f"cycle {spec.name!r}: references {bad_refs} are not outputs of plant {plant.name!r} ({plant.output_names})")
    d = np.column_stack([schedule(spec.disturbances[n], t, n) for n in plant.disturbance_names]) if plant.nd else np.zeros((len(t), 0))
    r = np.column_stack([schedule(v, t, n) for n, v in spec.references.items()])
    return Cycle(spec.name, t, d, r, list(spec.references))


def _vector(values: dict[str, float], names: list[str], default, what: str) -> np.ndarray:
    unknown = set(values) - set(names)
    if unknown:
        raise ConfigError(f"{what}: {sorted(unknown)} are not among {names}")
    return np.array([values.get(n, default[i]) for i, n in enumerate(names)], dtype=float)


def loop_metrics(res: ClosedLoopResult, plant: Model, cycle: Cycle, spec: LoopMetricsSpec) -> dict:
    """Tracking and actuation metrics of one closed-loop run."""
    out = {"status": res.status, "n_samples": len(res.t), "wall_s": res.wall_s,
           "controller_mean_ms": 1e3 * float(np.mean(res.controller_s)) if len(res.t) else None,
           "n_solver_failures": res.tally.n_failed, "n_fallback": int(res.fallback.sum()),
           "n_acceptable": res.tally.n_acceptable}
    for j, name in enumerate(cycle.reference_names):
        i = plant.output_names.index(name)
        y_true = np.array([plant.output(x, u, d)[i] for x, u, d in zip(res.x, res.u, res.d)])
        ref = res.r[:, j]
        out[name] = {
            "rmse": float(M.rmse(ref, y_true)),
            "max_abs_error": float(np.max(np.abs(y_true - ref))),
            "time_outside_band_s": float(M.time_outside_band(res.t, y_true, ref - spec.band, ref + spec.band)),
            "max_minus_min_in_window": float(M.max_minus_min_in_window(res.t, y_true, spec.window_s)),
        }
    for i, name in enumerate(plant.input_names):
        out[name] = {"sum_abs_du": float(M.total_variation(res.u[:, i])),
                     "actuator_energy": float(M.actuator_energy(res.t, res.u[:, i]))}
    return out


def loop_figure(res: ClosedLoopResult, plant: Model, cycle: Cycle, title: str, band: float) -> LineFigure:
    panels = []
    for j, name in enumerate(cycle.reference_names):
        i = plant.output_names.index(name)
        unit = plant.outputs[i].unit
        panels.append(Panel(f"{name} [{unit}]", [
            Series(f"{name} measured", res.t, res.y[:, i]),
            Series(f"{name} reference", res.t, res.r[:, j], "step"),
        ]))
    panels.append(Panel("inputs", [Series(f"{s.name} [{s.unit}]", res.t, res.u[:, i], "step") for i, s in enumerate(plant.inputs)]))
    if plant.nd:
        panels.append(Panel("disturbances", [Series(f"{s.name} [{s.unit}]", res.t, res.d[:, i], "step") for i, s in enumerate(plant.disturbances)]))
    return LineFigure(title, "t [s]", panels)


def validate_pi(recipe: PIRecipe, progress: Progress | None = None) -> tuple[dict, Document, ClosedLoopResult]:
    """Run a PI recipe: metrics under ``controllers.pi``, the report document and the raw loop."""
    plant = plant_model(recipe.plant.name, recipe.plant.params)
    cycle = build_cycle(recipe.cycle, plant)
    lo, hi = plant.bounds("states")
    x0 = _vector(recipe.plant.x0, plant.state_names, np.where(np.isfinite(lo), (lo + hi) / 2, 0.0), "plant.x0")
    u_lo, _ = plant.bounds("inputs")
    u0 = _vector(recipe.plant.u0, plant.input_names, np.where(np.isfinite(u_lo), u_lo, 0.0), "plant.u0")
    noise = _vector(recipe.noise, plant.output_names, np.zeros(plant.ny), "noise")
    c = recipe.controller
    ctrl = PIController(c.output, c.input, c.kp, c.ti, c.tt, c.u_ff, c.direction)
    res = run_closed_loop(plant, ctrl, cycle, x0, u0, noise_std=noise, seed=recipe.seed, progress=progress)
    metrics = {"controllers": {ctrl.name: loop_metrics(res, plant, cycle, recipe.metrics)}}

    doc = Document(f"{recipe.name}: PI on {plant.name} over {cycle.name}")
    s = doc.section(
        "Closed loop",
        f"PI with back-calculation anti-windup: kp = {c.kp:g}, ti = {c.ti:g} s, tt = {c.tt or c.ti:g} s, "
        f"controlling {c.output} with {c.input} ({c.direction}). Plant {plant.name}, sample step {cycle.dt:g} s, "
        f"loop status {res.status}. {res.message}",
    )
    s.figures.append(loop_figure(res, plant, cycle, "Closed-loop response", recipe.metrics.band))
    m = metrics["controllers"][ctrl.name]
    s.tables.append(Table("Tracking", ["output", "RMSE", "max |error|", f"time outside ±{recipe.metrics.band:g} [s]",
                                       f"max − min in {recipe.metrics.window_s:g} s"],
                          [[n, m[n]["rmse"], m[n]["max_abs_error"], m[n]["time_outside_band_s"], m[n]["max_minus_min_in_window"]]
                           for n in cycle.reference_names]))
    s.tables.append(Table("Actuation", ["input", "Σ|Δu|", "∫u² dt"],
                          [[n, m[n]["sum_abs_du"], m[n]["actuator_energy"]] for n in plant.input_names]))
    s.tables.append(Table("Controller steps", ["status", "count"], [[k, v] for k, v in sorted(res.tally.counts.items())],
                          note=f"{res.tally.n_failed} failed steps, fallback acted {int(res.fallback.sum())} times"))
    return metrics, doc, res


@runner("pi")
def run_pi(recipe: PIRecipe, ctx):
    metrics, doc, _ = validate_pi(recipe, ctx.progress)
    return metrics, doc, None


# --- closed_loop: controllers × conditions ------------------------------------------------------
@runner("closed_loop")
def run_closed_loop_recipe(recipe, ctx):
    """Every (controller, condition) loop of a ``closed_loop`` recipe through the run's executor.

    Metrics under ``controllers.<name>.<condition>.*`` and ``comparison.<condition>.<name>.*``;
    a loop that diverged, a failed step (its fallback acted) or a failed mode solve is a degrading
    warning.
    """
    from tmscal.loop_recipe import LoopJob, build_plant, check_plots, run_job
    from tmscal.loop_report import document

    plant = build_plant(recipe.plant).model
    check_plots(recipe.plots, plant, recipe.controllers)
    data = recipe.model_dump(mode="json")
    jobs = [LoopJob(data, recipe.name, c, cond, str(ctx.out_root), None if ctx.store is None else str(ctx.store))
            for c in recipe.controllers for cond in recipe.conditions]
    executor = ctx.executor
    if executor is None:
        from tmscal.parallel import Executor

        executor = Executor()
    results = executor.map(run_job, jobs, ctx.progress, description="closed loops",
                           labels=[f"controller {j.controller!r} on condition {j.condition!r}" for j in jobs])
    outcomes = {(o.controller, o.condition): o for o in results}
    metrics = {"controllers": {c: {cond: outcomes[(c, cond)].metrics for cond in recipe.conditions} for c in recipe.controllers}}
    metrics["comparison"] = comparison(recipe, metrics["controllers"])
    for o in results:
        for code, message, degrades in o.warnings:
            ctx.warn(code, message, degrades=degrades)
    if ctx.artifacts is not None:
        arrays = {}
        for (c, cond), o in outcomes.items():
            arrays[f"{c}__{cond}__t"] = o.t
            for group, values in (("y", o.y_true), ("u", o.u), ("r", o.r), ("d", o.d)):
                for n, v in values.items():
                    arrays[f"{c}__{cond}__{group}__{n}"] = np.asarray(v, dtype=float)
        np.savez_compressed(ctx.artifacts / "loops.npz", **arrays)
    return metrics, document(recipe, outcomes, metrics, plant.name), None


def comparison(recipe, by_controller: dict) -> dict:
    """Per condition and controller: ``cost_ratio_<c>`` (cost / c's cost), ``<metric>_minus_<c>`` and
    ``<metric>_ratio_<c>`` (None where c's is 0) for every named metric, against each controller
    ``c`` of ``recipe.compare``."""
    out = {}
    for cond in recipe.conditions:
        out[cond] = {}
        for name in recipe.controllers:
            m = by_controller[name][cond]
            row = {}
            for other in recipe.compare:
                if other == name:
                    continue
                o = by_controller[other][cond]
                row[f"cost_ratio_{other}"] = m["cost"] / o["cost"] if m["cost"] is not None and o["cost"] else None
                for k in recipe.metrics:
                    a, b = m.get(k), o.get(k)
                    row[f"{k}_minus_{other}"] = a - b if a is not None and b is not None else None
                    row[f"{k}_ratio_{other}"] = a / b if a is not None and b else None
            out[cond][name] = row
    return out
