"""``tmscal assess-ocp``: the thesis's optimal-control assessment (§3.2, §4.3), solved where it failed.

Recipe kind ``ocp``. The model of ``[model]`` (an identified model by run, an artifact, or a plant)
goes into the direct-multiple-shooting OCP of :mod:`tmscal.control.ocp`, from the start of a hot
and a cold dataset case with that case's disturbances over the horizon, for a sweep of horizons
``T`` and interval counts ``N`` under a wall-time budget. Then the ``T = 1800 s`` optimum is
replayed open loop on the plant that made the data and compared with the oracle (the same OCP on
the plant's own equations under the same bounds), under the trusted box and the plant's full box.

Metrics (``summary.json``): ``runs.<T>_<N>_<case>.{status, iterations, solve_s, objective,
input_std_frac, T_bat_end, T_bat_end_constant_inputs}``, ``solved_fraction`` (``Solve_Succeeded``
only), ``acceptable_fraction``, ``skipped``, and ``replay.<box>.<case>.*`` (with the replayed mesh's
``horizon_s``, ``intervals``, ``dt_s``: ``[replay] intervals``).
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import ConfigDict, Field, field_validator

from tmscal.control.ocp import OCP, Bounds, Cost, OCPResult, choose_ocp_substeps, evaluate_cost, operating_points
from tmscal.control.ocp_bounds import actuator_states, bounds_of, check_input_box, full_box, ocp_box
from tmscal.data import store as S
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model
from tmscal.models.reference import ModelRef, ResolvedModel, resolve_model
from tmscal.models.simulate import simulate
from tmscal.recipes import Recipe, Section, register, runner

THESIS_LIMITS = {"T_1": (-15.0, 50.0), "T_*": (-math.inf, 70.0), "m_*": (0.0, 30.0)}
"""§3.2: battery −15…50 °C, other temperatures ≤ 70 °C, every flow 0–30 l/min."""


# --- the recipe ----------------------------------------------------------------------------
class CostSpec(Section):
    track: dict[str, float] = Field(default_factory=lambda: {"T_1": 1.0}, description="output -> weight of (y - ref)^2")
    reference: dict[str, float] = Field(default_factory=lambda: {"T_1": 25.0}, description="T_ref per tracked output")
    effort: dict[str, float] = Field(default_factory=dict, description="input -> weight of (u/range)^exponent per s")
    effort_exponent: float = Field(default=3.0, gt=0)
    moves: dict[str, float] = Field(default_factory=dict, description="input -> weight of (Δu/range)^2 per interval")


class PlantSpec(Section):
    name: str = "bev"
    params: dict[str, float] | None = Field(default=None, description="default: the dataset's true plant (its provenance)")


class CasesSpec(Section):
    select: dict[str, dict[str, Any]] = Field(
        default_factory=lambda: {"hot": {"climate": "hot"}, "cold": {"climate": "cold"}},
        description="case name -> case attributes to match (the first matching case), or {case = index}")
    configuration: str | None = Field(default=None, description="only cases of this configuration (default: the model's)")
    start_s: float = Field(default=0.0, ge=0)


class BoundsSpec(Section):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=True)  # limits may be -inf / inf: unbounded

    mode: Literal["trusted", "plant"] = Field(default="trusted", description="the box of the sweep")
    margin: float = Field(default=0.05, ge=0, description="training range widened by this share of its width per side")
    configuration: str | None = Field(default=None, description="whose training range (default: the model's configuration)")
    limits: dict[str, tuple[float, float]] = Field(default_factory=lambda: dict(THESIS_LIMITS))


class SweepSpec(Section):
    name: str = Field(default="default", description="how the report names the sweep (e.g. 'shortened')")
    horizons: list[float] = Field(default_factory=lambda: [30.0, 50.0, 120.0, 300.0, 600.0, 1800.0])
    interval_factors: list[float] = Field(default_factory=lambda: [0.5, 1.0, 2.0], description="N = factor * T / s")
    max_intervals: int = Field(default=1800, ge=1)
    cases: list[str] | None = Field(default=None, description="default: every case of [cases]")
    budget_s: float = Field(default=900.0, gt=0, description="wall time for all solves; runs beyond it are skipped")
    plots: list[tuple[float, int]] = Field(default_factory=lambda: [(30.0, 60), (300.0, 300), (1800.0, 1800)])
    act_min_horizon_s: float = Field(default=120.0, description="'inputs act' is asked of runs with T >= this")

    @field_validator("horizons", "interval_factors")
    @classmethod
    def _positive(cls, v):
        if not v or any(not x > 0 for x in v):
            raise ValueError("must be a non-empty list of positive numbers")
        return v


class ReplaySpec(Section):
    enabled: bool = True
    horizon: float = Field(default=1800.0, gt=0)
    intervals: int = Field(default=1800, description="the replayed mesh: N of the model's optimum and of the oracle's "
                                                     "solves (a sweep run of that T and N is reused, not solved again)")
    full_box: bool = Field(default=True, description="also under the plant's full box")

    @field_validator("intervals", mode="before")
    @classmethod
    def _whole(cls, v):
        # before pydantic's int coercion, which takes true as 1, "900" and 900.0 as 900
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{v!r} is not a number of intervals: give an integer >= 1 (the replayed mesh, "
                             "Δt = horizon / intervals: e.g. 900 for 2 s intervals over 1800 s)")
        return v


class SolverSpec(Section):
    ipopt: dict[str, Any] = Field(default_factory=dict, description="IPOPT options over tmscal.control.ocp.IPOPT_DEFAULTS")
    hessian: Literal["exact", "gauss-newton", "limited-memory"] = Field(
        default="exact", description="the Hessian of the Lagrangian IPOPT gets (tmscal.control.ocp.HESSIANS)")
    continuation: bool = Field(
        default=True, description="solve each horizon's N in ascending order, each from the previous N's optimum "
                                  "interpolated (else every run from a simulation)")
    presolve_dt_s: float = Field(
        default=10.0, ge=0, description="each chain first solves its horizon on a coarse mesh of intervals this long "
                                        "(when that has >= 10 intervals and fewer than the chain's first run), from "
                                        "each of `starts`; the best optimum starts the chain. 0: no presolve")
    starts: list[Literal["case", "midpoint"]] = Field(
        default_factory=lambda: ["case", "midpoint"], min_length=1,
        description="the presolve's initial points, tried in order: a simulation with the case's inputs held, or with "
                    "every input at the middle of its box; a start after one that did not solve is not tried")
    presolve_max_iter: int = Field(
        default=200, ge=1, description="IPOPT iterations a presolve may take; one that does not solve is counted and "
                                       "warned, and its chain starts from the other start's optimum or a simulation")
    compile: bool = Field(default=True, description="compile the per-interval functions to C (cached)")
    scale: bool = True


@register("ocp", "assess-ocp")
class OCPRecipe(Recipe):
    model: ModelRef
    plant: PlantSpec = Field(default_factory=PlantSpec)
    cases: CasesSpec = Field(default_factory=CasesSpec)
    cost: CostSpec = Field(default_factory=CostSpec)
    bounds: BoundsSpec = Field(default_factory=BoundsSpec)
    sweep: SweepSpec = Field(default_factory=SweepSpec)
    replay: ReplaySpec = Field(default_factory=ReplaySpec)
    solver: SolverSpec = Field(default_factory=SolverSpec)


# --- cases ---------------------------------------------------------------------------------
@dataclass
class Case:
    """A dataset case's start: initial values by channel, and the disturbances from there on."""

    name: str
    index: int
    label: str
    attrs: dict
    values: dict  # channel -> value at the start
    u0: dict  # input -> command at the start
    t: np.ndarray  # (n,) from 0
    d: dict  # disturbance -> (n,)

    def x0(self, model: Model) -> np.ndarray:
        """The model's initial state: dataset channels by name, each actuator state at its first command."""
        act = actuator_states(model)
        x = []
        for k, n in enumerate(model.state_names):
            if k in act:
                x.append(self.u0[model.input_names[act[k]]])
            elif n in self.values:
                x.append(self.values[n])
            else:
                raise ConfigError(f"case {self.name!r}: model {model.name!r} has state {n!r}, which the dataset lacks "
                                  "and which is no actuator state")
        return np.array(x, dtype=float)

    def inputs(self, model: Model) -> np.ndarray:
        return np.array([self.u0[n] for n in model.input_names], dtype=float)

    def disturbances(self, model: Model, dt: float, n: int) -> np.ndarray:
        """``(n, n_d)`` disturbances held over intervals of ``dt``: the sample at each interval's start."""
        missing = [k for k in model.disturbance_names if k not in self.d]
        if missing:
            raise ConfigError(f"case {self.name!r}: the dataset has no disturbance {missing} model {model.name!r} needs")
        step = float(self.t[1] - self.t[0])
        idx = np.floor(np.arange(n) * dt / step + 1e-9).astype(int)
        if idx[-1] >= len(self.t):
            raise ConfigError(f"case {self.name!r}: {len(self.t) * step:g} s of data from the start, the horizon needs {n * dt:g} s")
        return np.column_stack([self.d[k][idx] for k in model.disturbance_names]) if model.nd else np.zeros((n, 0))


def pick_cases(ds, spec: CasesSpec, configuration: str | None) -> list[Case]:
    """The cases of ``spec.select`` in ``ds``, each from ``spec.start_s``."""
    out = []
    conf = spec.configuration or configuration
    for name, want in spec.select.items():
        want = dict(want)
        if "case" in want:
            idx = int(want.pop("case"))
            if not 0 <= idx < ds.n_cases:
                raise ConfigError(f"cases.select.{name}: case {idx} is not in dataset {ds.name!r} (0..{ds.n_cases - 1})")
            cands = [idx]
        else:
            if conf is not None and any("configuration" in a for a in ds.cases):
                want.setdefault("configuration", conf)
            cands = [i for i, a in enumerate(ds.cases) if all(str(a.get(k)) == str(v) for k, v in want.items())]
        if not cands:
            raise ConfigError(f"cases.select.{name}: no case of dataset {ds.name!r} has {want}")
        i = cands[0]
        sl = ds.case_slices()[i]
        block = ds.table.iloc[sl]
        t = block["t"].to_numpy(float)
        k0 = int(np.searchsorted(t, t[0] + spec.start_s - 1e-9))
        block, t = block.iloc[k0:], t[k0:] - t[k0]
        values = {c: float(block[c].iloc[0]) for c in ds.channel_names}
        u0 = {c: values[c] for c in ds.names_by_role("input")}
        d = {c: block[c].to_numpy(float) for c in ds.names_by_role("disturbance")}
        out.append(Case(name, i, str(ds.cases[i].get("label", f"case{i}")), dict(ds.cases[i]), values, u0, t, d))
    return out


# --- solve jobs (module level: they run in worker processes) ----------------------------------
@dataclass
class SolveJob:
    """One OCP solve of the sweep or the replay."""

    key: str
    role: str  # "sweep" | "model" | "oracle"
    case: str
    box: str  # "trusted" | "plant"
    model: Model
    T: float
    N: int
    x0: np.ndarray
    d: np.ndarray
    r: np.ndarray
    u_prev: np.ndarray
    bounds: Bounds
    cost: Cost
    substep_points: list
    options: dict
    compile: bool
    scale: bool
    hessian: str = "exact"
    source: str | tuple | None = None  # the key of the job (earlier in its chain) whose optimum is the initial
    # point; a tuple of keys: the solved one of them with the lowest objective (a multi-start presolve)
    deadline: float = math.inf
    start: str = "case"  # without a source: a simulation with the case's inputs held, or the box's "midpoint"


@dataclass
class SolveOutcome:
    key: str
    status: str
    skipped: bool = False
    iterations: int = 0
    solve_s: float = 0.0
    build_s: float = 0.0
    objective: float | None = None
    cost_terms: dict = field(default_factory=dict)
    substeps: int | None = None
    substeps_reason: str = ""
    relaxed: list = field(default_factory=list)
    message: str = ""
    t: np.ndarray | None = None
    x: np.ndarray | None = None
    u: np.ndarray | None = None
    y: np.ndarray | None = None
    describe: dict = field(default_factory=dict)
    hessian: str = ""
    guess: str = ""  # the initial point: "simulation" or the key of the run it was interpolated from

    @property
    def success(self) -> bool:
        return self.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def run_job(job: SolveJob, source: tuple[SolveJob, OCPResult] | None = None) -> tuple[SolveOutcome, OCPResult | None]:
    """Build and solve one OCP; a job that starts after its deadline is skipped, and IPOPT gets the
    time left (its ``max_wall_time``).

    The initial point: with a solved ``source`` (its job and result) of the same model, its optimum
    interpolated onto this mesh and horizon: primal and dual (:meth:`OCP.warm_start_from`) when
    the source has this job's box (the same scaling), else primal only (:meth:`OCP.guess_from`);
    without one, a simulation with the case's inputs held."""
    left = job.deadline - time.time()
    if left <= 0:
        return SolveOutcome(job.key, "skipped", skipped=True, message="the wall-time budget was spent before it started"), None
    ocp = OCP(job.model, horizon=job.T, intervals=job.N, cost=job.cost, bounds=job.bounds, substep_points=job.substep_points,
              scale=job.scale, hessian=job.hessian, options={**job.options, "max_wall_time": max(1.0, left)}, jit=job.compile)
    args = (job.x0, job.d, job.r, job.u_prev)
    if source is None:
        mid = job.start == "midpoint"
        res = ocp.solve(*args, guess_inputs=0.5 * (job.bounds.u_lo + job.bounds.u_hi) if mid else job.u_prev)
        guess = "simulation, inputs at the box midpoint" if mid else "simulation"
    elif source[0].box == job.box:
        res, guess = ocp.solve(*args, warm_start=ocp.warm_start_from(source[1], job.d)), f"{source[0].key} (primal-dual)"
    else:
        res = ocp.solve(*args, guess=ocp.guess_from(source[1].t, source[1].x, source[1].u, job.d))
        guess = f"{source[0].key} (primal)"
    out = SolveOutcome(
        job.key, res.status, iterations=res.iterations, solve_s=res.wall_s, build_s=ocp.build_s,
        objective=res.objective if np.isfinite(res.objective) else None, cost_terms=res.cost_terms, substeps=ocp.M,
        substeps_reason=ocp.substep_choice.reason, relaxed=res.relaxed, message=res.message,
        t=res.t, x=res.x, u=res.u, y=res.y, describe=ocp.describe(), hessian=ocp.hessian, guess=guess)
    return out, res


PRESOLVE_NOT_TRIED = "not_tried"


def run_chain(chain: list[SolveJob]) -> list[SolveOutcome]:
    """Solve a chain's jobs in order, each from its ``source`` job's optimum if that solved
    (continuation over meshes and horizons, :func:`run_job`; of several sources, the solved one with
    the lowest objective), else from a simulation.

    A presolve whose start comes after one that did not solve is not tried (status
    :data:`PRESOLVE_NOT_TRIED`): measured on two bev-sindy models (nominal and ``--perturb 0.1``,
    40 presolves over 20 chains), whenever the first start failed the second failed too, at 2.7-15 s
    each."""
    out, solved = [], {}
    presolve_failed = None
    for job in chain:
        if job.role == "presolve" and presolve_failed is not None:
            out.append(SolveOutcome(job.key, PRESOLVE_NOT_TRIED, message=f"not tried: the earlier start's presolve "
                                    f"{presolve_failed} did not solve"))
            continue
        keys = job.source if isinstance(job.source, tuple) else (job.source,)
        cands = [solved[k] for k in keys if k in solved]
        src = min(cands, key=lambda c: c[1].objective) if cands else None
        o, res = run_job(job, (src[0], src[1]) if src else None)
        out.append(o)
        if o.status == "Solve_Succeeded":
            solved[job.key] = (job, res)
        elif job.role == "presolve" and not o.skipped:
            presolve_failed = f"{job.key} ({o.status})"
    return out


# --- the assessment --------------------------------------------------------------------------
@dataclass
class Setup:
    """What the solves share, for one model (the identified one, or the plant as oracle)."""

    model: Model
    boxes: dict  # "trusted" / "plant" -> name -> (lo, hi)
    bounds: dict  # "trusted" / "plant" -> Bounds
    narrowed: list  # report lines: what the trusted range changed


def _setup(model: Model, limits: dict, plant: Model, trusted_box, margin: float) -> Setup:
    full = full_box(model, limits, plant)
    trusted, narrowed = ocp_box(model, full, trusted_box, margin)
    return Setup(model, {"trusted": trusted, "plant": full},
                 {"trusted": bounds_of(model, trusted), "plant": bounds_of(model, full)}, narrowed)


@dataclass
class Assessment:
    recipe: OCPRecipe
    resolved: ResolvedModel
    dataset: Any
    plant: Model
    plant_params_from: str
    cases: list
    model_setup: Setup
    plant_setup: Setup
    cost: Cost
    reference: dict
    outcomes: dict  # key -> SolveOutcome
    jobs: list  # SolveJob (arrays dropped)
    checks: dict  # (case, box) -> InputBoxCheck
    constant: dict  # case -> {"t", "x", "y"} constant-input model simulation over the longest horizon
    replay: dict = field(default_factory=dict)
    compile_s: float = 0.0
    compile_note: str = ""
    trusted_note: str = ""
    budget_spent_s: float = 0.0


def _plant(recipe: OCPRecipe, ds) -> tuple[Model, str]:
    from tmscal.plants.registry import plant_model

    if recipe.plant.params is not None:
        return plant_model(recipe.plant.name, recipe.plant.params), "the recipe's [plant] params"
    prov = ds.provenance.get("plant_params")
    if prov and recipe.plant.name == "bev":
        return plant_model("bev", {k: float(v["value"]) for k, v in prov.items()}), \
            f"the true parameters of the plant that made dataset {ds.name!r} (its provenance)"
    return plant_model(recipe.plant.name, None), f"the nominal {recipe.plant.name!r} plant"


def _sweep_keys(spec: SweepSpec, cases: list[str]) -> list[tuple[float, int, str]]:
    out = []
    for T in spec.horizons:
        Ns = sorted({max(1, int(round(f * T))) for f in spec.interval_factors if round(f * T) <= spec.max_intervals})
        for N in Ns:
            for c in cases:
                out.append((float(T), N, c))
    return out


def run_key(T: float, N: int, case: str) -> str:
    return f"{T:g}_{N}_{case}"


def assess(recipe: OCPRecipe, ctx) -> Assessment:
    """Resolve the model, set up the cases and boxes, run the sweep and the replay solves."""
    resolved = resolve_model(recipe.model, out_root=ctx.out_root, store=ctx.store)
    model = resolved.model
    ds_name = recipe.dataset or resolved.dataset
    if ds_name is None:
        raise ConfigError(f"{recipe.path}: no dataset to take the cases from: set `dataset` (the model's run names none)")
    ds = S.load(ds_name, ctx.store)
    plant, params_from = _plant(recipe, ds)
    configuration = recipe.bounds.configuration or resolved.configuration
    cases = pick_cases(ds, recipe.cases, recipe.cases.configuration or resolved.configuration)
    names = recipe.sweep.cases or [c.name for c in cases]
    unknown = [n for n in names if n not in [c.name for c in cases]]
    if unknown:
        raise ConfigError(f"sweep.cases {unknown} are not in cases.select ({', '.join(c.name for c in cases)})")

    trusted_box, trusted_note = None, ""
    tr = resolved.trusted
    if tr is not None:
        if configuration is not None and configuration != tr.configuration:
            if configuration not in tr.by_configuration:
                raise ConfigError(f"bounds.configuration {configuration!r}: the model's training data has "
                                  f"{', '.join(tr.by_configuration)}")
            trusted_box = tr.by_configuration[configuration]
            trusted_note = f"training range of configuration {configuration!r} ({tr.how})"
        else:
            trusted_box = tr.box
            trusted_note = (f"training range of {'configuration ' + repr(tr.configuration) if tr.configuration else 'every training case'}: "
                            f"{len(tr.cases)} cases, {tr.how}")
    else:
        why = "; ".join(resolved.notes) or "no training data is known"
        trusted_note = f"no trusted range ({why}): the trusted box is the plant's limits"
        if recipe.bounds.mode == "trusted" and resolved.source != "plant":
            ctx.warn("no_trusted_range", f"the model's training range is unknown ({why}); its OCPs are bounded by the "
                     "plant's limits only, where an optimiser may exploit model error")
    limits = dict(recipe.bounds.limits)
    ms = _setup(model, limits, plant, trusted_box, recipe.bounds.margin)
    ps = _setup(plant, limits, plant, trusted_box, recipe.bounds.margin)

    missing = [n for n in recipe.cost.track if n not in recipe.cost.reference]
    if missing:
        raise ConfigError(f"cost.reference has no value for tracked outputs {missing}")
    for m in (model, plant):
        bad = [n for n in recipe.cost.track if n not in m.output_names]
        if bad:
            raise ConfigError(f"cost.track: {bad} are not outputs of {m.name!r} ({', '.join(m.output_names)})")
    scale = {n: hi - lo for n, (lo, hi) in ms.boxes["plant"].items() if n in model.input_names}
    cost = Cost(track=dict(recipe.cost.track), effort=dict(recipe.cost.effort), effort_exponent=recipe.cost.effort_exponent,
                moves=dict(recipe.cost.moves), scale=scale)
    reference = {n: recipe.cost.reference[n] for n in recipe.cost.track}
    r_vec = np.array(list(reference.values()))

    # the model over the input box, and with its inputs held (the baseline the OCP must beat)
    T_long = max([*recipe.sweep.horizons, recipe.replay.horizon if recipe.replay.enabled else 0.0])
    checks, constant = {}, {}
    for case in cases:
        t = np.arange(int(round(T_long)) + 1, dtype=float)
        d = case.disturbances(model, 1.0, len(t))
        x0 = case.x0(model)
        for box in ("trusted", "plant"):
            b = ms.bounds[box]
            checks[(case.name, box)] = check_input_box(model, x0, t, d, b.u_lo, b.u_hi, plant=plant,
                                                       plant_x0=case.x0(plant))
        u0 = case.inputs(model)
        sim = simulate(model, t, x0, np.repeat(u0[None, :], len(t), 0), d)
        constant[case.name] = {"t": sim.t, "x": sim.x, "y": sim.y, "status": sim.status}

    # compile once here (cached), so the workers only load
    compile_s, compile_note = _warm_compile(recipe, ms, ps, cost, cases, model, plant)

    jobs = _jobs(recipe, ms, ps, cost, cases, names, r_vec)
    chains = _chains(jobs, recipe.solver.continuation)
    if recipe.solver.continuation and recipe.solver.presolve_dt_s > 0:
        chains = _with_presolves(chains, recipe, _job_maker(recipe, cost, cases, r_vec),
                                 {"sweep": ms, "model": ms, "oracle": ps})
        jobs = jobs + [j for c in chains for j in c if j.role == "presolve"]
    t0 = time.time()
    deadline = t0 + recipe.sweep.budget_s
    for j in jobs:
        j.deadline = deadline
    done = ctx.executor.map(run_chain, chains, ctx.progress, "OCP solve chains") if ctx.executor is not None \
        else [run_chain(c) for c in chains]
    outcomes = [o for chain in done for o in chain]
    spent = time.time() - t0
    for j in jobs:  # keep the results, not the arrays, of the jobs
        j.d = j.r = None
    out = Assessment(recipe, resolved, ds, plant, params_from, cases, ms, ps, cost, reference,
                     {o.key: o for o in outcomes}, jobs, checks, constant, compile_s=compile_s, compile_note=compile_note,
                     trusted_note=trusted_note, budget_spent_s=spent)
    if recipe.replay.enabled:
        out.replay = _replays(out)
    return out


def _job_maker(recipe, cost: Cost, cases: list[Case], r_vec):
    """``job(key, role, case_name, box, setup, T, N) -> SolveJob``."""
    by_name = {c.name: c for c in cases}
    opts = dict(recipe.solver.ipopt)

    def job(key, role, case_name, box, setup: Setup, T, N):
        m, case = setup.model, by_name[case_name]
        x0, u0 = case.x0(m), case.inputs(m)
        d = case.disturbances(m, T / N, N)
        b = setup.bounds[box]
        return SolveJob(key, role, case.name, box, m, T, N, x0, d, np.repeat(r_vec[None, :], N, 0), u0, b, cost,
                        operating_points(m, x0, d[0], b), opts, recipe.solver.compile, recipe.solver.scale,
                        recipe.solver.hessian)

    return job


def _jobs(recipe, ms: Setup, ps: Setup, cost: Cost, cases: list[Case], names: list[str], r_vec) -> list[SolveJob]:
    job = _job_maker(recipe, cost, cases, r_vec)
    jobs = []

    mode = recipe.bounds.mode
    for T, N, c in _sweep_keys(recipe.sweep, names):
        jobs.append(job(run_key(T, N, c), "sweep", c, mode, ms, T, N))
    if recipe.replay.enabled:
        T, N = recipe.replay.horizon, recipe.replay.intervals
        boxes = ["trusted", "plant"] if recipe.replay.full_box else [mode]
        have = {j.key for j in jobs}
        for c in names:
            for box in boxes:
                if box != mode or run_key(T, N, c) not in have:
                    jobs.append(job(f"model:{box}:{c}", "model", c, box, ms, T, N))
                jobs.append(job(f"oracle:{box}:{c}", "oracle", c, box, ps, T, N))
    return jobs


def _chains(jobs: list[SolveJob], continuation: bool) -> list[list[SolveJob]]:
    """The jobs as chains for :func:`run_chain`, each job's ``source`` set, the costliest first.

    With ``continuation``: one chain per case and sweep horizon, ``N`` ascending, the first from a
    simulation and each next from the one before, refined (primal-dual, :meth:`OCP.warm_start_from`);
    the replay's oracle solves of a case one chain (the other box's from the first's optimum,
    primal); each other job a chain of its own. (Measured: a shorter horizon's optimum extended to
    a longer one is a worse start than a simulation, so horizons are not chained.)

    Order: the costliest chain first (the longest horizon's sweep chain of the first case), then the
    others from the cheapest up (by horizon; at equal horizon the sweep's chains, then the oracle's,
    then the model's other box; then by ``Σ N``). So with ``--jobs 2`` one worker starts on the longest solves at once
    while the other clears the short horizons and then takes the next long chain: neither the
    expensive runs (an ascending order left them to the budget's end) nor the cheap ones (a
    descending order, measured: 30 of 34 runs skipped at load 6) are starved. Without
    ``continuation`` every job is a chain of its own, from a simulation, in the same order."""
    groups: dict = {}
    for j in jobs:
        if not continuation:
            key = (j.key,)
        elif j.role == "sweep":
            key = ("sweep", j.case, j.T)
        elif j.role == "oracle":
            key = ("oracle", j.case, j.T)
        else:
            key = (j.key,)
        groups.setdefault(key, []).append(j)
    chains = []
    for key, g in groups.items():
        if key[0] == "oracle":
            g = sorted(g, key=lambda j: j.box != "trusted")
        else:
            g = sorted(g, key=lambda j: j.N)
        for a, b in itertools.pairwise(g):
            b.source = a.key
        chains.append(g)
    rank = {"sweep": 0, "oracle": 1, "model": 2}
    chains.sort(key=lambda c: (max(j.T for j in c), rank[c[0].role], sum(j.N for j in c)))
    costliest = max(range(len(chains)), key=lambda i: (max(j.T for j in chains[i]), chains[i][0].role == "sweep",
                                                       sum(j.N for j in chains[i]), -i)) if chains else 0
    return chains[costliest:costliest + 1] + chains[:costliest] + chains[costliest + 1:]


def presolve_intervals(T: float, dt: float) -> int | None:
    """The presolve's ``N`` for a horizon ``T`` at intervals of about ``dt`` (None: under 10 intervals)."""
    Nc = int(round(T / dt)) if dt > 0 else 0
    return Nc if Nc >= 10 else None


def _with_presolves(chains: list[list[SolveJob]], recipe, make, setups: dict) -> list[list[SolveJob]]:
    """Each chain with a multi-start presolve in front (:attr:`SolverSpec.presolve_dt_s`): its first
    job's OCP on a coarse mesh, once per start of :attr:`SolverSpec.starts`, and the first job
    started from the best of them (primal-dual). Measured (the bev-sindy model, T = 1800 s, hot):
    the from-simulation optimum switches V2 at 330 s (46915), the box midpoint's at 470 s (46772);
    a fine mesh continued from the first walks its switch one interval at a time (289 iterations at
    N = 900), from the second it needs 22. Cold, neither start solves at 10 s in 460-650 iterations
    (hence ``presolve_max_iter``), and the chain starts from a simulation as before."""
    dt = recipe.solver.presolve_dt_s
    out = []
    for chain in chains:
        head = chain[0]
        Nc = presolve_intervals(head.T, dt)
        # not the oracle's chains: the plant's presolve is unmeasured and needs its own compiled sub-steps
        if Nc is None or Nc >= head.N or head.source is not None or head.role == "oracle":
            out.append(chain)
            continue
        pre = []
        for start in recipe.solver.starts:
            p = make(f"presolve:{head.key}:{Nc}:{start}", "presolve", head.case, head.box, setups[head.role], head.T, Nc)
            p.start = start
            p.options = {**p.options, "max_iter": recipe.solver.presolve_max_iter}
            pre.append(p)
        head.source = tuple(p.key for p in pre)
        out.append(pre + chain)
    return out


def _warm_compile(recipe, ms: Setup, ps: Setup, cost: Cost, cases, model, plant) -> tuple[float, str]:
    """Build one small OCP per model and sub-step count with compilation on, so the compiled
    per-interval functions are in the cache before the solves start."""
    if not recipe.solver.compile:
        return 0.0, "the per-interval functions run in CasADi's virtual machine (solver.compile = false)"
    t0 = time.time()
    pre = set()  # the presolves' meshes (the model's only, _with_presolves)
    keys = list(_sweep_keys(recipe.sweep, [cases[0].name]))
    dts, horizons = {T / N for T, N, _ in keys}, [T for T, _, _ in keys]  # the meshes and horizons of every solve
    if recipe.replay.enabled:
        dts.add(recipe.replay.horizon / recipe.replay.intervals)
        horizons.append(recipe.replay.horizon)
    if recipe.solver.continuation:
        pre = {T / Nc for T in horizons if (Nc := presolve_intervals(T, recipe.solver.presolve_dt_s))}
    notes, seen = [], set()
    for setup in (ms, ps):
        m = setup.model
        x0 = cases[0].x0(m)
        for box in ("trusted", "plant"):
            b = setup.bounds[box]
            for dt in sorted(dts | pre if setup is ms else dts):
                d = cases[0].disturbances(m, dt, 1)
                ocp = OCP(m, horizon=dt, intervals=1, cost=cost, bounds=b, substep_points=operating_points(m, x0, d[0], b),
                          scale=recipe.solver.scale, hessian=recipe.solver.hessian, jit=True)
                rep = ocp.compile_report
                key = (m.name, ocp.M, tuple(ocp.yc_idx))
                if key not in seen:
                    seen.add(key)
                    notes.append(f"{m.name} (M = {ocp.M}): {rep.reason}")
    return time.time() - t0, "; ".join(notes)


# --- the replay on the plant -------------------------------------------------------------------
def _replays(a: Assessment) -> dict:
    """Per box and case: the model's optimum replayed open loop on the plant, against the oracle."""
    rec = a.recipe.replay
    T, N = rec.horizon, rec.intervals
    boxes = ["trusted", "plant"] if rec.full_box else [a.recipe.bounds.mode]
    out = {}
    for box in boxes:
        out[box] = {}
        for case in a.cases:
            key = run_key(T, N, case.name) if box == a.recipe.bounds.mode and run_key(T, N, case.name) in a.outcomes \
                else f"model:{box}:{case.name}"
            mo, oo = a.outcomes.get(key), a.outcomes.get(f"oracle:{box}:{case.name}")
            if mo is None or oo is None:
                continue
            out[box][case.name] = _replay_one(a, case, mo, oo, T, N)
    return out


def _replay_one(a: Assessment, case: Case, mo: SolveOutcome, oo: SolveOutcome, T: float, N: int) -> dict:
    plant, model, cost = a.plant, a.model_setup.model, a.cost
    dt = T / N
    t = np.arange(N + 1) * dt
    d = case.disturbances(plant, dt, N + 1)
    u_prev = case.inputs(plant)
    r = np.repeat(np.array(list(a.reference.values()))[None, :], N, 0)
    idx = [plant.output_names.index(n) for n in cost.track]

    row = {"model_status": mo.status, "oracle_status": oo.status, "model_key": mo.key, "oracle_key": oo.key,
           "horizon_s": T, "intervals": N, "dt_s": dt,
           **{f"{who}_{k}": v for who, o in (("model", mo), ("oracle", oo))
              for k, v in (("iterations", o.iterations if not o.skipped else None),
                           ("solve_s", o.solve_s if not o.skipped else None), ("guess", o.guess or None))}}
    full = a.plant_setup.bounds["plant"]
    s = cost.input_scale(plant, full.u_lo, full.u_hi)

    # RK4 sub-steps stable over the whole input box, not only at the start (inputs change), and at
    # least the plant's own per second (its meta "substeps"): the eigenvalues allow one step of 2 s,
    # but a pump commanded off then takes RK4's last stage to a negative speed (2286 rpm, lag 1.5 s:
    # -84 rpm), where the plant's flows are NaN (measured: T_7 at t = 2 s under the full box's optimum)
    x0p = case.x0(plant)
    m_sub = choose_ocp_substeps(plant, dt, operating_points(plant, x0p, d[0], full)).substeps
    row["plant_substeps"] = m_sub

    def on_plant(U):
        sim = simulate(plant, t, x0p, np.vstack([U, U[-1:]]), d, method="rk4", substeps=m_sub)
        if sim.status != "ok":
            return sim, None
        return sim, evaluate_cost(cost, plant, dt, sim.y[1:, idx], U, r, u_prev, s)

    const_sim, const_cost = on_plant(np.repeat(u_prev[None, :], N, 0))
    row["constant_inputs_cost"] = const_cost["total"] if const_cost else None
    row["T_bat_end_constant_inputs_plant"] = float(const_sim.y[-1, idx[0]]) if const_cost else None
    row["oracle_cost"] = oo.objective if oo.success else None
    row["T_bat_end_oracle"] = float(oo.y[-1, idx[0]]) if oo.success else None
    if not mo.success:
        row.update(replay_cost=None, ratio=None, note=f"the model's OCP did not solve ({mo.status})")
        return row
    sim, c = on_plant(mo.u)
    if c is None:
        row.update(replay_cost=None, ratio=None, note=f"the plant left its bounds under the model's optimum: {sim.message}")
        return row
    row["replay_cost"] = c["total"]
    row["T_bat_end_replay"] = float(sim.y[-1, idx[0]])
    row["T_bat_end_model"] = float(mo.y[-1, model.output_names.index(list(cost.track)[0])])
    row["ratio"] = c["total"] / oo.objective if oo.success and oo.objective else None
    row["constant_ratio"] = const_cost["total"] / oo.objective if const_cost and oo.success and oo.objective else None
    # where replay and model part: the temperatures both have
    shared = [n for n in model.state_names if n in plant.output_names and n in model.output_names]
    gap = np.abs(mo.y[:, [model.output_names.index(n) for n in shared]] - sim.y[:, [plant.output_names.index(n) for n in shared]])
    i, j = np.unravel_index(int(np.argmax(gap)), gap.shape)
    row.update(max_gap_K=float(gap[i, j]), gap_channel=shared[j], gap_t=float(t[i]),
               gap_T_bat_K=float(np.max(gap[:, shared.index(list(cost.track)[0])])) if list(cost.track)[0] in shared else None)
    row["_arrays"] = {"t": t, "plant_y": sim.y, "plant_names": plant.output_names}
    return row


# --- metrics ---------------------------------------------------------------------------------
def input_std_frac(u: np.ndarray, scale: np.ndarray) -> float:
    """The largest input standard deviation over the horizon as a share of its range."""
    return float(np.max(np.std(u, axis=0) / scale)) if u is not None and len(u) else 0.0


def input_move_frac(u: np.ndarray, u_held: np.ndarray, scale: np.ndarray) -> float:
    """The largest departure of an input from its held value (the case's), as a share of its range:
    ``max_k max_t |u[t, k] - u_held[k]| / scale[k]`` for ``u`` ``(N, n_u)``. An optimum that steps to a
    bound and stays there has a small standard deviation but a large departure."""
    return float(np.max(np.abs(u - u_held[None, :]) / scale)) if u is not None and len(u) else 0.0


def chain_solve_s(a: Assessment, key: str) -> float | None:
    """The solve time from nothing to run ``key``'s optimum: its own, plus every solve its initial
    point came from (the coarser meshes of its chain and all their presolves, tried or failed)."""
    by_key = {j.key: j for j in a.jobs}
    total, key_ = 0.0, key
    while key_ is not None:
        o, j = a.outcomes.get(key_), by_key[key_]
        if o is None or o.skipped:
            return None if key_ == key else total
        total += o.solve_s
        if isinstance(j.source, tuple):  # the presolves, which start from a simulation
            return total + sum(a.outcomes[k].solve_s for k in j.source if k in a.outcomes)
        key_ = j.source
    return total


def metrics(a: Assessment) -> dict:
    model, cost = a.model_setup.model, a.cost
    track0 = list(cost.track)[0]
    yi = model.output_names.index(track0)
    ref = a.reference[track0]
    scale = np.array([cost.scale.get(n, 1.0) for n in model.input_names])
    runs, counts = {}, {}
    sweep = [j for j in a.jobs if j.role == "sweep"]
    n_solved = n_acc = n_skip = 0
    act_ok, nearer_ok, depart_ok = [], [], []
    for j in sweep:
        o = a.outcomes[j.key]
        counts[o.status] = counts.get(o.status, 0) + 1
        n_solved += o.status == "Solve_Succeeded"
        n_acc += o.status == "Solved_To_Acceptable_Level"
        n_skip += o.skipped
        const = a.constant[j.case]
        k_end = min(int(round(j.T)), len(const["t"]) - 1)
        entry = {"status": o.status, "iterations": o.iterations if not o.skipped else None,
                 "solve_s": o.solve_s if not o.skipped else None, "chain_s": chain_solve_s(a, j.key),
                 "objective": o.objective, "input_std_frac": input_std_frac(o.u, scale) if o.success else None,
                 "input_move_frac": input_move_frac(o.u, j.u_prev, scale) if o.success else None,
                 "T_bat_end": float(o.y[-1, yi]) if o.success else None,
                 "T_bat_end_constant_inputs": float(const["y"][k_end, yi]) if k_end < len(const["y"]) else None,
                 "substeps": o.substeps, "build_s": o.build_s if not o.skipped else None,
                 "hessian": o.hessian or None, "guess": o.guess or None}
        runs[run_key(j.T, j.N, j.case)] = entry
        if o.success and j.T >= a.recipe.sweep.act_min_horizon_s:
            act_ok.append(entry["input_std_frac"] >= 0.05)
            depart_ok.append(entry["input_move_frac"] >= 0.05)
            if entry["T_bat_end_constant_inputs"] is not None:
                nearer_ok.append(abs(entry["T_bat_end"] - ref) < abs(entry["T_bat_end_constant_inputs"] - ref))
    n = max(1, len(sweep))
    out = {"runs": runs, "n_runs": len(sweep), "solved_fraction": n_solved / n, "acceptable_fraction": n_acc / n,
           "skipped": n_skip, "status_counts": counts,
           "inputs_act_fraction": float(np.mean(act_ok)) if act_ok else None,
           "nearer_than_constant_fraction": float(np.mean(nearer_ok)) if nearer_ok else None,
           "inputs_depart_fraction": float(np.mean(depart_ok)) if depart_ok else None,
           "budget_s": a.recipe.sweep.budget_s, "solves_wall_s": a.budget_spent_s, "compile_s": a.compile_s,
           "solver": {"hessian": a.recipe.solver.hessian, "continuation": a.recipe.solver.continuation},
           "substeps": sorted({o.substeps for o in a.outcomes.values() if o.substeps}),
           "model": {"name": model.name, **{k: v for k, v in a.resolved.provenance.items() if k != "command_line"}},
           "bounds": {"mode": a.recipe.bounds.mode, "margin": a.recipe.bounds.margin,
                      "trusted": {k: list(v) for k, v in a.model_setup.boxes["trusted"].items()},
                      "plant": {k: list(v) for k, v in a.model_setup.boxes["plant"].items()}},
           "input_box_check": {f"{c}.{b}": {"n_diverged": ch.n_diverged, "n_corners": len(ch.corners),
                                            "worst_gap_K": ch.worst_gap.max_gap_to_plant if ch.worst_gap else None,
                                            "worst_gap_channel": ch.worst_gap.gap_channel if ch.worst_gap else None}
                               for (c, b), ch in a.checks.items()}}
    out["presolves"] = {j.key: {"status": a.outcomes[j.key].status, "start": j.start, "horizon_s": j.T, "intervals": j.N,
                                "iterations": a.outcomes[j.key].iterations, "solve_s": a.outcomes[j.key].solve_s,
                                "objective": a.outcomes[j.key].objective}
                        for j in a.jobs if j.role == "presolve"}
    if a.replay:
        out["replay"] = {box: {c: {k: v for k, v in row.items() if not k.startswith("_")} for c, row in rows.items()}
                         for box, rows in a.replay.items()}
    return out


def warnings_of(a: Assessment, m: dict, ctx) -> None:
    """Failures, skips and fallbacks as run warnings (degrading when they change what the user gets)."""
    runs = m["runs"]
    failed = [f"{k} ({v['status']})" for k, v in runs.items() if v["status"] not in ("Solve_Succeeded", "Solved_To_Acceptable_Level", "skipped")]
    skipped = [k for k, v in runs.items() if v["status"] == "skipped"]
    acceptable = [k for k, v in runs.items() if v["status"] == "Solved_To_Acceptable_Level"]
    if failed:
        ctx.warn("ocp_failed", f"{len(failed)} of {m['n_runs']} OCP runs did not solve: {', '.join(failed)}")
    if skipped:
        ctx.warn("ocp_skipped", f"{len(skipped)} of {m['n_runs']} OCP runs were skipped: the wall-time budget of "
                 f"{a.recipe.sweep.budget_s:g} s was spent ({', '.join(skipped)})")
    if acceptable:
        ctx.warn("ocp_acceptable", f"{len(acceptable)} runs stopped at IPOPT's acceptable level, not its tolerance: "
                 f"{', '.join(acceptable)}", degrades=False)
    extra = [o for o in a.outcomes.values() if not o.key[0].isdigit() and not o.key.startswith("presolve:")
             and not o.success]
    if extra:
        ctx.warn("replay_solve_failed", "replay solves that did not solve: "
                 + ", ".join(f"{o.key} ({o.status})" for o in extra))
    pres = m.get("presolves", {})
    pre = [f"{k} ({v['status']})" for k, v in pres.items() if v["status"] not in ("Solve_Succeeded", PRESOLVE_NOT_TRIED)]
    untried = [k for k, v in pres.items() if v["status"] == PRESOLVE_NOT_TRIED]
    if pre or untried:
        # a failed start only costs time: its chain starts from the other start's optimum, or from a simulation
        ctx.warn("ocp_presolve_failed", f"{len(pre)} of {len(pres)} coarse presolves did not solve"
                 + (": " + ", ".join(pre) if pre else "")
                 + (f"; {len(untried)} not tried after an earlier start of their chain failed: {', '.join(untried)}"
                    if untried else ""), degrades=False)
    for box, rows in (a.replay or {}).items():
        for c, row in rows.items():
            if row.get("ratio") is None and row.get("note"):
                ctx.warn("replay_failed", f"replay {box} box, {c} case: {row['note']}")
    for (c, b), ch in a.checks.items():
        if ch.n_diverged:
            ctx.warn("model_diverges_in_input_box", f"the model diverges at {ch.n_diverged} of {len(ch.corners)} corners of "
                     f"the {b} input box ({c} case): {ch.outside[0]}", degrades=False)
    if a.recipe.solver.compile and "virtual machine" in a.compile_note:
        ctx.warn("not_compiled", a.compile_note, degrades=False)


@runner("ocp")
def run_ocp(recipe: OCPRecipe, ctx):
    from tmscal.ocp_report import document

    a = assess(recipe, ctx)
    m = metrics(a)
    warnings_of(a, m, ctx)
    return m, document(a, m), {"name": a.dataset.name, "sha256": a.dataset.content_sha256()}
