"""The closed-loop recipe: a plant, a cycle, conditions, controllers, a cost and metrics, and one loop per pair.

``kind = "closed_loop"`` (command ``tmscal validate``)::

    [plant]                      # the "real system"
    name = "bev"
    perturb = 0.1                # its parameters as `datasets make bev --seed 7 --perturb 0.1` drew them
    seed = 7

    [cycle]                      # a drive cycle through the plant's own loads (or kind = "schedule")
    kind = "drive"
    name = "wltc_class3b"
    duration_s = 1800

    [references]                 # per output: a number, or a schedule [[t0, v0], [t1, v1], ...]
    T_1 = 25.0

    [conditions.hot]             # one loop per controller and condition
    ambient = 35.0               # every temperature state starts at the ambient (x0_at_ambient)

    [model]                      # the prediction model of the model-based controllers (tmscal.models.reference)
    run = "bev-sindy"
    configuration = ["chiller", "radiator"]

    [cost]                       # the stage cost every run is scored by (tmscal.control.objective)
    track = { T_1 = 1.0 }
    energy = { Pel_chil = 30.0 }

    [controllers.nmpc]           # keyed on type (tmscal.control.factory)
    type = "nmpc"

    [metrics.battery_rmse_K]     # tmscal.loop_metrics
    kind = "rmse"
    output = "T_1"

A condition may override the cycle's and the model's fields (``[conditions.cold.cycle]``,
``[conditions.cold.model]``: e.g. which configurations a predictive controller may use there)
and the references. A controller's own ``model`` table replaces ``[model]`` for it (the oracle's
``model = { plant = "bev" }``). Each (controller, condition) pair is one job for the run's
executor (``--jobs``): :func:`run_job` builds everything from the recipe in the worker.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Union

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from tmscal.closedloop import ClosedLoopResult, Cycle, run_closed_loop
from tmscal.control import factory
from tmscal.control.objective import Objective
from tmscal.control.predictive import Mode
from tmscal.errors import ConfigError
from tmscal.loop_metrics import MetricSpec, check_metrics, evaluate
from tmscal.models.protocol import Model
from tmscal.recipes import Recipe, Section, register
from tmscal.tomlfiles import explain


# --- sections ----------------------------------------------------------------------------------
class PlantSection(Section):
    """The plant that plays the real system."""

    name: str
    params: dict[str, float] = Field(default_factory=dict, description="parameters overriding the drawn ones")
    perturb: float = Field(default=0.0, ge=0, lt=1, description="as `datasets make PLANT --perturb F`")
    seed: int = Field(default=0, description="as `datasets make PLANT --seed S` (the plant's draw, not the noise)")
    options: dict[str, Any] = Field(default_factory=dict, description="the plant builder's options (structure, not numbers: "
                                    "the HETV's heat_map = {run = \"hetv-grnn\"})")
    x0: dict[str, float] = Field(default_factory=dict)
    u0: dict[str, float] = Field(default_factory=dict)


class DriveCycleSection(Section):
    """A shipped drive cycle; the plant's disturbances come from its own loads model (plants.registry.CYCLE_LOADS)."""

    kind: Literal["drive"] = "drive"
    name: str = "wltc_class3b"
    duration_s: float | None = Field(default=None, gt=0, description="the first duration_s s (default: the whole cycle)")
    shift: int = Field(default=0, ge=0, description="rotate the cycle by this many samples")
    aux_kW: float = Field(default=1.5, ge=0, description="auxiliary electrical load (HVAC, 12 V)")
    ambient: float | None = None

    @field_validator("name")
    @classmethod
    def _shipped(cls, v):
        from tmscal.plants.cycles import CYCLES

        if v not in CYCLES:
            raise ValueError(f"unknown drive cycle {v!r}; shipped cycles: {', '.join(CYCLES)}")
        return v


class ScheduleCycleSection(Section):
    """Piecewise-constant disturbance schedules ``name = [[t0, v0], [t1, v1], ...]``."""

    kind: Literal["schedule"] = "schedule"
    name: str = "schedule"
    duration_s: float = Field(gt=0)
    dt: float = Field(default=1.0, gt=0)
    disturbances: dict[str, list[tuple[float, float]] | float] = Field(default_factory=dict)


CycleSection = Union[DriveCycleSection, ScheduleCycleSection]


class ConditionSection(Section):
    """One condition of the run."""

    ambient: float | None = Field(default=None, description="the ambient (a drive cycle's), degC")
    x0: dict[str, float] = Field(default_factory=dict)
    x0_at_ambient: bool = Field(default=True, description="temperature states (degC) start at the ambient")
    u0: dict[str, float] = Field(default_factory=dict)
    references: dict[str, float | list[tuple[float, float]]] = Field(default_factory=dict)
    cycle: dict = Field(default_factory=dict, description="overrides of [cycle] fields")
    model: dict = Field(default_factory=dict, description="overrides of [model] fields for controllers that use it")


class PlotSpec(Section):
    """A figure of the report, drawn for each condition: ``panels`` of plant signals (outputs, inputs or
    disturbances by name), one series per controller and signal; ``limits`` draws a constant line."""

    title: str
    panels: list[list[str]] = Field(min_length=1)
    controllers: list[str] | None = Field(default=None, description="whose runs (default: every controller's)")
    limits: dict[str, float] = Field(default_factory=dict)


def check_plots(plots: list, plant: Model, controllers) -> None:
    """:class:`ConfigError` for a plot naming a signal the plant lacks or an unknown controller."""
    names = {*plant.output_names, *plant.input_names, *plant.disturbance_names}
    for p in plots:
        bad = [n for panel in p.panels for n in panel if n not in names] + [n for n in p.limits if n not in names]
        if bad:
            raise ConfigError(f"plot {p.title!r} names {bad}: not outputs, inputs or disturbances of plant {plant.name!r}")
        bad = [c for c in p.controllers or [] if c not in controllers]
        if bad:
            raise ConfigError(f"plot {p.title!r} names controllers {bad}; the recipe has {list(controllers)}")


class CostSection(Section):
    track: dict[str, float] = Field(default_factory=dict)
    energy: dict[str, float] = Field(default_factory=dict)


@register("closed_loop", "validate")
class ClosedLoopRecipe(Recipe):
    plant: PlantSection
    cycle: CycleSection = Field(discriminator="kind")
    references: dict[str, float | list[tuple[float, float]]] = Field(default_factory=dict)
    conditions: dict[str, ConditionSection] = Field(default_factory=lambda: {"nominal": ConditionSection()})
    model: factory.ModelSpec | None = None
    cost: CostSection = Field(default_factory=CostSection)
    controllers: dict[str, dict]
    noise: dict[str, float] = Field(default_factory=dict, description="measurement noise σ per output")
    metrics: dict[str, MetricSpec] = Field(default_factory=dict)
    compare: list[str] = Field(default_factory=list, description="controllers every other is compared with "
                               "(cost_ratio_<c>, <metric>_minus_<c>, <metric>_ratio_<c> under comparison.<condition>.<controller>)")
    plots: list[PlotSpec] = Field(default_factory=list, description="figures of the report beside the standard ones")

    @field_validator("controllers")
    @classmethod
    def _controllers(cls, v):
        if not v:
            raise ValueError("name at least one controller: [controllers.NAME] with type = ...")
        for name, table in v.items():
            try:
                factory.parse_spec(name, table)
            except ValidationError as exc:  # name the table: the error's keys are relative to it
                raise ValueError(f"[controllers.{name}]: {explain(exc, factory.SPECS[table['type']])}") from None
        return v

    @model_validator(mode="after")
    def _names(self):
        for name in [*self.controllers, *self.conditions]:
            if not name.replace("_", "").replace("-", "").isalnum():
                raise ValueError(f"controller and condition names are letters, digits, '_' and '-', got {name!r}")
        bad = [c for c in self.compare if c not in self.controllers]
        if bad:
            raise ValueError(f"compare names {bad}, which are not controllers ({list(self.controllers)})")
        for name, cond in self.conditions.items():
            data = {**self.cycle.model_dump(), **cond.cycle}
            section = DriveCycleSection if data.get("kind", "drive") == "drive" else ScheduleCycleSection
            try:
                section.model_validate(data)
            except ValidationError as exc:
                raise ValueError(f"[conditions.{name}.cycle]: {explain(exc, section)}") from None
        return self

    def controller_spec(self, name: str) -> factory.ControllerSpec:
        return factory.parse_spec(name, self.controllers[name])


# --- setup -------------------------------------------------------------------------------------
def schedule(points, t: np.ndarray, what: str) -> np.ndarray:
    """A number, or a piecewise-constant schedule ``[[t_i, v_i], ...]`` sampled at ``t``, shape (n_t,)."""
    if isinstance(points, (int, float)):
        return np.full(len(t), float(points))
    pts = sorted((float(a), float(b)) for a, b in points)
    if not pts or pts[0][0] > t[0]:
        raise ConfigError(f"schedule {what!r} must start at or before t = {t[0]:g} s")
    times = np.array([a for a, _ in pts])
    values = np.array([b for _, b in pts])
    return values[np.searchsorted(times, t, side="right") - 1]


@dataclass
class PlantSetup:
    model: Model
    draw: object
    params: dict


def build_plant(spec: PlantSection) -> PlantSetup:
    from tmscal.plants.registry import PlantDraw, plant_draw, plant_model

    draw = plant_draw(spec.name, spec.seed, spec.perturb)
    params = {**draw.params, **spec.params}
    return PlantSetup(plant_model(spec.name, params or None, spec.options or None), PlantDraw(params, draw.extras), params)


def build_cycle(recipe: ClosedLoopRecipe, condition: str, plant: PlantSetup) -> Cycle:
    """The cycle of ``condition``: disturbances in the plant's order and the references."""
    cond = recipe.conditions[condition]
    data = {**recipe.cycle.model_dump(), **cond.cycle}
    spec = (DriveCycleSection if data.get("kind", "drive") == "drive" else ScheduleCycleSection).model_validate(data)
    m = plant.model
    if isinstance(spec, DriveCycleSection):
        from tmscal.plants.registry import cycle_loads

        ambient = cond.ambient if cond.ambient is not None else spec.ambient
        if ambient is None:
            raise ConfigError(f"condition {condition!r}: a drive cycle needs the ambient (conditions.{condition}.ambient)")
        d = cycle_loads(recipe.plant.name)(plant.draw, float(ambient), cycle=spec.name, duration_s=spec.duration_s,
                                           shift=spec.shift, aux_kW=spec.aux_kW)
        t = np.arange(d.shape[0]) * 1.0
    else:
        t = np.arange(0.0, spec.duration_s + 0.5 * spec.dt, spec.dt)
        missing = [n for n in m.disturbance_names if n not in spec.disturbances]
        unknown = [n for n in spec.disturbances if n not in m.disturbance_names]
        if missing or unknown:
            raise ConfigError(f"condition {condition!r}: the schedule cycle must give exactly the plant's disturbances "
                              f"{m.disturbance_names} (missing {missing}, unknown {unknown})")
        d = np.column_stack([schedule(spec.disturbances[n], t, n) for n in m.disturbance_names]) if m.nd else np.zeros((len(t), 0))
    refs = {**recipe.references, **cond.references}
    bad = [n for n in refs if n not in m.output_names]
    if bad:
        raise ConfigError(f"references {bad} are not outputs of plant {m.name!r} ({m.output_names})")
    r = np.column_stack([schedule(v, t, n) for n, v in refs.items()]) if refs else np.zeros((len(t), 0))
    return Cycle(f"{spec.name}:{condition}", t, d, r, list(refs))


def initial_state(recipe: ClosedLoopRecipe, condition: str, plant: Model, d0: np.ndarray):
    """``(x0, u0)`` of the plant for ``condition``: given values, temperature states at the ambient,
    the rest (actuator positions) at their equilibrium with ``u0``."""
    from tmscal.models.linearise import equilibrium

    cond = recipe.conditions[condition]
    u_lo, u_hi = plant.bounds("inputs")
    u_given = {**recipe.plant.u0, **cond.u0}
    bad = [n for n in u_given if n not in plant.input_names]
    if bad:
        raise ConfigError(f"u0 names {bad}, not inputs of plant {plant.name!r} ({plant.input_names})")
    u0 = np.array([u_given.get(n, lo if np.isfinite(lo) else 0.0) for n, lo in zip(plant.input_names, u_lo)])
    x_given = {**recipe.plant.x0, **cond.x0}
    bad = [n for n in x_given if n not in plant.state_names]
    if bad:
        raise ConfigError(f"x0 names {bad}, not states of plant {plant.name!r} ({plant.state_names})")
    lo, hi = plant.bounds("states")
    x0 = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    known = set(x_given)
    ambient = cond.ambient if cond.ambient is not None else getattr(recipe.cycle, "ambient", None)
    if cond.x0_at_ambient and ambient is not None:
        for i, s in enumerate(plant.states):
            if s.unit == "degC" and s.name not in x_given:
                x0[i] = float(ambient)
                known.add(s.name)
    for n, v in x_given.items():
        x0[plant.state_names.index(n)] = v
    free = [i for i, n in enumerate(plant.state_names) if n not in known]
    return equilibrium(plant, x0, free, u0, d0), u0


@dataclass
class ModelSetup:
    """The modes of a model-based controller and where they came from."""

    modes: list
    provenance: list = field(default_factory=list)
    notes: list = field(default_factory=list)


def model_spec_for(recipe: ClosedLoopRecipe, spec: factory.ControllerSpec, condition: str) -> factory.ModelSpec | None:
    """The model a controller uses in ``condition``: its own, else ``[model]`` with the condition's overrides."""
    if spec.model is not None:
        return spec.model
    if recipe.model is None:
        return None
    overrides = recipe.conditions[condition].model
    return factory.ModelSpec.model_validate({**recipe.model.model_dump(), **overrides}) if overrides else recipe.model


def build_modes(ms: factory.ModelSpec, plant: Model, *, out_root="reports", store=None, cycle: Cycle | None = None,
                x0=None) -> ModelSetup:
    """Resolve ``ms`` to one :class:`~tmscal.control.predictive.Mode` per configuration (``step_test``:
    one mode identified on ``plant`` from ``x0`` at ``cycle``'s operating point)."""
    from tmscal.models.derived import with_outputs
    from tmscal.models.reference import resolve_model

    if ms.step_test is not None:
        from tmscal.identify.step_tests import step_test_mode

        mode, provenance, notes = step_test_mode(ms, plant, cycle, x0)
        return ModelSetup([mode], [provenance], notes)

    setup = ModelSetup([])
    u_lo_p, u_hi_p = plant.bounds("inputs")
    for ref in ms.refs():
        conf = ref.configuration
        res = resolve_model(ref, out_root=out_root, store=store)
        m = with_outputs(res.model, {k: (v.expr, v.unit) for k, v in ms.derived.items()})
        missing = [n for n in m.input_names if n not in plant.input_names]
        if missing:
            raise ConfigError(f"model {m.name!r} has inputs {missing} the plant {plant.name!r} does not ({plant.input_names})")
        idx = [plant.input_names.index(n) for n in m.input_names]
        u_lo, u_hi = u_lo_p[idx].copy(), u_hi_p[idx].copy()
        x_lo, x_hi = np.full(m.nx, -np.inf), np.full(m.nx, np.inf)
        note = "the plant's input box"
        if ms.bounds == "trusted" and res.trusted is not None:
            box, sbox = res.trusted.box.widened(ms.margin), res.trusted.box.widened(ms.state_margin)
            for i, n in enumerate(m.input_names):
                b = box.get(n)
                if b is not None:
                    u_lo[i], u_hi[i] = max(u_lo[i], b[0]), min(u_hi[i], b[1])
            for i, n in enumerate(m.state_names):
                b = sbox.get(n)
                if b is not None:
                    x_lo[i], x_hi[i] = b
            note = (f"inputs: the plant's box ∩ the training data's (configuration {conf or 'all'}) widened by "
                    f"{ms.margin:.0%} of its width; states: the training box widened by {ms.state_margin:.0%}")
        elif ms.bounds == "trusted" and res.source != "plant":
            setup.notes.append(f"model {m.name!r}: no trusted range known ({'; '.join(res.notes)}); its declared bounds are used")
        for n, (a, b) in ms.u_bounds.items():
            if n not in m.input_names:
                raise ConfigError(f"model.u_bounds names {n!r}, not an input of {m.name!r} ({m.input_names})")
            i = m.input_names.index(n)
            u_lo[i], u_hi[i] = max(u_lo[i], a), min(u_hi[i], b)
            note += f"; {n} in [{a:g}, {b:g}] (u_bounds)"
        # an input the training data held fixed (V3 = 0 outside heat pumping) keeps a sliver of 0.1 % of
        # the plant's range, so solvers see a box, not an equality
        sliver = 1e-3 * (u_hi_p[idx] - u_lo_p[idx])
        collapsed = u_hi - u_lo < sliver
        u_hi[collapsed] = np.minimum(u_lo[collapsed] + sliver[collapsed], u_hi_p[idx][collapsed])
        u_lo[collapsed] = u_hi[collapsed] - sliver[collapsed]
        setup.modes.append(Mode(conf or m.name, m, u_lo, u_hi, x_lo, x_hi, note))
        setup.provenance.append({"configuration": conf, **res.provenance})
        setup.notes += res.notes
    return setup


# --- one job -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopJob:
    """One closed loop: picklable, so it can go to another process."""

    recipe: dict
    recipe_name: str
    controller: str
    condition: str
    out_root: str = "reports"
    store: str | None = None


@dataclass
class LoopOutcome:
    """What one loop gives back: its metrics, arrays for the report and what to warn about."""

    controller: str
    condition: str
    metrics: dict
    t: np.ndarray
    y_true: dict
    u: dict
    r: dict
    d: dict
    info: dict
    warnings: list
    model: dict


def run_job(job: LoopJob) -> LoopOutcome:
    """Build and run one (controller, condition) loop of a closed-loop recipe."""
    recipe = ClosedLoopRecipe.model_validate(job.recipe)
    plant = build_plant(recipe.plant)
    m = plant.model
    cycle = build_cycle(recipe, job.condition, plant)
    x0, u0 = initial_state(recipe, job.condition, m, cycle.d[0])
    spec = recipe.controller_spec(job.controller)
    objective = Objective(dict(recipe.cost.track), dict(recipe.cost.energy))
    missing = [n for n in objective.outputs if n not in m.output_names]
    if missing:
        raise ConfigError(f"cost names {missing}, not outputs of plant {m.name!r} ({m.output_names})")
    check_metrics(recipe.metrics, m.output_names, m.input_names, cycle.reference_names, recipe.name or "recipe")
    modes, model_info, warnings = None, {}, []
    if factory.needs_model(spec):
        ms = model_spec_for(recipe, spec, job.condition)
        if ms is None:
            raise ConfigError(f"controller {job.controller!r} ({spec.type}) needs a prediction model: [model] or controllers.{job.controller}.model")
        setup = build_modes(ms, m, out_root=job.out_root, store=job.store, cycle=cycle, x0=x0)
        modes = setup.modes
        model_info = {"spec": ms.model_dump(mode="json"), "provenance": setup.provenance, "notes": setup.notes}
    ctrl = factory.build_controller(job.controller, spec, objective, modes)
    noise = np.array([recipe.noise.get(n, 0.0) for n in m.output_names])
    bad = [n for n in recipe.noise if n not in m.output_names]
    if bad:
        raise ConfigError(f"noise names {bad}, not outputs of plant {m.name!r}")
    seed = int(np.random.default_rng([recipe.seed, _stable(job.condition)]).integers(2**31))
    res = run_closed_loop(m, ctrl, cycle, x0, u0, noise_std=noise, seed=seed)
    return outcome(job, recipe, m, cycle, res, objective, model_info, warnings)


def _stable(text: str) -> int:
    """A hash of ``text`` that does not change between processes (Python's str hash does)."""
    return int.from_bytes(text.encode()[:8].ljust(8, b"\0"), "little") % (2**31)


def outcome(job: LoopJob, recipe: ClosedLoopRecipe, plant: Model, cycle: Cycle, res: ClosedLoopResult,
            objective: Objective, model_info: dict, warnings: list) -> LoopOutcome:
    """The metrics of one loop (on the plant's true outputs) and the arrays the report plots."""
    Y = np.array([plant.output(x, u, d) for x, u, d in zip(res.x, res.u, res.d)]) if len(res.t) else np.zeros((0, plant.ny))
    y = dict(zip(plant.output_names, Y.T))
    u = dict(zip(plant.input_names, res.u.T))
    r = dict(zip(cycle.reference_names, res.r.T))
    d = dict(zip(plant.disturbance_names, res.d.T))
    dt = cycle.dt
    ms = res.controller_s * 1e3
    tally = res.tally
    n = len(res.t)
    parts = objective.parts(y, r, dt) if objective.outputs and n else {"tracking": None, "energy": None}
    lo, hi = plant.bounds("inputs")
    metrics = {
        "loop_status": res.status,
        "n_steps": n,
        "cost": (parts["tracking"] + parts["energy"]) if parts["tracking"] is not None else None,
        "cost_tracking": parts["tracking"],
        "cost_energy": parts["energy"],
        **{name: evaluate(spec, res.t, y, u, r, {k: (a, b) for k, a, b in zip(plant.input_names, lo, hi)}) if n else None
           for name, spec in recipe.metrics.items()},
        "status_counts": dict(tally.counts),
        "n_failed": tally.n_failed,
        "n_acceptable": tally.n_acceptable,
        "acceptable_fraction": tally.n_acceptable / n if n else None,
        "failures": [{"t": t, "status": s} for t, s in tally.failures[:100]],
        "n_fallback": int(res.fallback.sum()),
        "solve_ms_median": float(np.median(ms)) if n else None,
        "solve_ms_p99": float(np.percentile(ms, 99)) if n else None,
        "solve_ms_max": float(np.max(ms)) if n else None,
        "setup_s": res.setup_s,
        "wall_s": res.wall_s,
        "preview": bool(res.controller_info.get("preview", False)),
    }
    info = dict(res.controller_info)
    for key in ("qp_ms_median", "qp_ms_p99"):
        if info.get(key) is not None:
            metrics[key] = info[key]
    if info.get("mode_steps"):
        metrics["mode_steps"] = info["mode_steps"]
    if res.status != "ok":
        warnings.append(("loop_diverged", f"{job.controller} on {job.condition}: {res.message}", True))
    if tally.n_failed:
        first = ", ".join(f"{s} at t = {t:g} s" for t, s in tally.failures[:3])
        warnings.append(("solver_failures", f"{job.controller} on {job.condition}: {tally.n_failed} of {n} steps failed "
                         f"({first}{', ...' if tally.n_failed > 3 else ''}); the previous plan, shifted, acted there", True))
    if info.get("tail_failed"):
        warnings.append(("tail_not_relinearised", f"{job.controller} on {job.condition}: the tail's Φ was not finite at the "
                         f"plan's end in {info['tail_failed']} solves; the last finite one priced the tail there", False))
    failed_modes = {mname: {s: c for s, c in counts.items() if s not in _SUCCESS} for mname, counts in info.get("mode_solves", {}).items()}
    failed_modes = {k: v for k, v in failed_modes.items() if v}
    if failed_modes:
        warnings.append(("mode_solve_failures", f"{job.controller} on {job.condition}: mode solves that failed while "
                         f"another mode's acted: {failed_modes}", True))
    return LoopOutcome(job.controller, job.condition, metrics, res.t, y, u, r, d, info, warnings, model_info)


_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level", "solved", "solved_soft", "ok", "RTI_Iterations_Reached"}
