"""One loop's calibration: fitness grids, the SVM feedforward, its validation, the lookup tables
of Table III, and the feedback design (new PI + lag and the baseline's PI by the same rule)."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from tmscal.calibrate.feedback import FeedbackDesign, LQGWeights, PILag, design_feedback, fit_pi_lag, response
from tmscal.calibrate.feedforward import Candidate, SVMFeedforward, select_feedforward
from tmscal.calibrate.fitness import CLASS_NAMES, FitnessGrid, fitness_grid
from tmscal.calibrate.recipe import CalibrateRecipe
from tmscal.calibrate.setup import LoopSetup, role_values, sample_conditions
from tmscal.calibrate.tables import LookupTable
from tmscal.calibrate.trim import state_guess
from tmscal.errors import ConfigError, SolverError
from tmscal.models.linearise import linearise


@dataclass
class Validation:
    """How a map's classes compare with the optimal ones on a validation set."""

    accuracy: float
    n: int
    confusion: list[list[int]]
    shares_optimal: dict[str, float]
    shares_predicted: dict[str, float]
    fitness_loss_mean: float
    fitness_loss_p95: float
    tolerance: float = 0.0
    accuracy_within_tolerance: float = math.nan
    label_ambiguous: float = math.nan

    def to_dict(self) -> dict:
        return {"accuracy": self.accuracy, "n": self.n, "confusion": self.confusion, "shares_optimal": self.shares_optimal,
                "shares_predicted": self.shares_predicted, "fitness_loss_mean": _num(self.fitness_loss_mean),
                "fitness_loss_p95": _num(self.fitness_loss_p95), "tolerance": self.tolerance,
                "accuracy_within_tolerance": _num(self.accuracy_within_tolerance),
                "label_ambiguous": _num(self.label_ambiguous)}


def class_best_fitness(result) -> np.ndarray:
    """The best fitness each class offers at one condition, shape (3,): S0 the lowest slow level,
    S1 the highest, S2 the best level between (NaN where the class has no feasible candidate)."""
    F = np.where(result.feasible, result.F, np.nan)
    inner = F[1:-1]
    between = np.nanmax(inner) if np.any(np.isfinite(inner)) else math.nan
    return np.array([F[0], F[-1], between], dtype=float)


def tolerant_classes(result, tolerance: float) -> np.ndarray:
    """Which classes (S0, S1, S2) are within ``tolerance`` of the optimum at one condition, shape (3,)
    of bool: those whose best candidate has ``F >= (1 - tolerance) F(optimal)``. A condition with
    no feasible candidate admits only its saturated class."""
    ok = np.zeros(3, dtype=bool)
    if result.best < 0:
        ok[result.optimal_class] = True
        return ok
    best = class_best_fitness(result)
    ok[:] = ~np.isnan(best) & (best >= (1.0 - tolerance) * result.F[result.best])
    ok[result.optimal_class] = True
    return ok


@dataclass
class TableResult:
    n: int
    stored_values: int
    accuracy: float
    table: LookupTable
    accuracy_within_tolerance: float = math.nan


@dataclass
class LoopCalibration:
    """Everything calibrated for one loop."""

    setup: LoopSetup
    train: FitnessGrid
    validate: FitnessGrid
    feedforward: SVMFeedforward
    candidates: list[Candidate]
    budget_held: bool
    validation: Validation
    svm_nominal: Validation | None
    tables: list[TableResult]
    nominal: FitnessGrid | None
    feedback: FeedbackDesign
    baseline_pi: PILag
    design_point: dict
    baseline_point: dict
    wall_s: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.setup.name


def validate_map(classes_of, grid: FitnessGrid, slow_of=None, tolerance: float = 0.0) -> Validation:
    """Accuracy of a map (``classes_of(conditions, setpoints) -> classes``) on a fitness grid, and the
    fitness it gives up: ``1 - F(setting) / F(optimal)``, with ``F(setting)`` interpolated between
    the grid levels at the map's slow input (``slow_of``) where it is feasible.

    Beside the raw accuracy (the paper's: same class as the optimum), ``accuracy_within_tolerance``
    also counts a class whose best candidate is within ``tolerance`` of the optimal fitness
    (:func:`tolerant_classes`), and ``label_ambiguous`` is the share of conditions where some other
    class is that close: there the optimal class is decided by fitness differences below the
    tolerance, which no map of the condition can be expected to resolve."""
    pred = np.asarray(classes_of(grid.conditions, grid.setpoints), dtype=int)
    true = grid.classes
    tol_ok = np.array([tolerant_classes(r, tolerance) for r in grid.results], dtype=bool).reshape(len(true), 3)
    conf = np.zeros((3, 3), dtype=int)
    for a, b in zip(true, pred):
        conf[a, b] += 1
    losses = []
    if slow_of is not None:
        slow = np.asarray(slow_of(grid.conditions, grid.setpoints), dtype=float)
        for r, q in zip(grid.results, slow):
            if r.best < 0 or not np.isfinite(r.F[r.best]):  # no fitness ratio where no disturbance can push
                continue
            ok = np.isfinite(r.F)
            Fq = np.interp(q, r.slow[ok], r.F[ok], left=np.nan, right=np.nan)
            if np.isfinite(Fq) and r.F[r.best] > 0:
                losses.append(max(0.0, 1.0 - Fq / r.F[r.best]))
            else:  # the map's setting is not feasible here
                losses.append(1.0)
    n = len(true)
    shares = lambda c: {CLASS_NAMES[k]: float(np.mean(c == k)) if n else 0.0 for k in CLASS_NAMES}  # noqa: E731
    return Validation(
        accuracy=float(np.mean(pred == true)) if n else math.nan, n=n, confusion=conf.tolist(),
        shares_optimal=shares(true), shares_predicted=shares(pred),
        fitness_loss_mean=float(np.mean(losses)) if losses else math.nan,
        fitness_loss_p95=float(np.percentile(losses, 95)) if losses else math.nan,
        tolerance=float(tolerance),
        accuracy_within_tolerance=float(np.mean(tol_ok[np.arange(n), pred])) if n else math.nan,
        label_ambiguous=float(np.mean(tol_ok.sum(axis=1) > 1)) if n else math.nan,
    )


def _trim_at(setup: LoopSetup, condition, setpoint, heater):
    """The model's steady state with the loop's heater at ``heater`` and its valve trimmed (the other
    loops held at their setpoints)."""
    pr = setup.problem
    d = setup.disturbances(condition)
    u = pr.u_default.copy()
    u[pr.i_slow] = heater
    targets = [setpoint] + [h.setpoint for h in pr.loop.held]
    res = pr.trim().solve(u, d, targets, state_guess(pr.model, float(setpoint)))
    if res.status != "ok":
        raise SolverError(
            f"loop {setup.name!r}: the design condition {np.round(condition, 3).tolist()} cannot hold {setpoint:g} with the "
            f"heater at {heater:g} ({res.status}{': ' + res.side if res.side else ''}); choose another [feedback] condition"
        )
    return res, d


def design_loop_feedback(setup: LoopSetup, recipe: CalibrateRecipe, feedforward: SVMFeedforward):
    """The new PI + lag at the design condition with the feedforward's setting, and the baseline's
    PI by the same rule (LQG, then the least-squares fit, here of a PI alone) at the baseline's own
    steady state there: heater off when the valve can hold the setpoint, else valve at its top and
    the heater holding it (the split range (41) at rest)."""
    fb = recipe.feedback
    lp = setup.spec
    cond = role_values(fb.condition, "feedback.condition")
    d = setup.disturbances(cond)
    heater = float(feedforward.heater(setup.features(d, lp.setpoint))[0])
    res, d = _trim_at(setup, cond, lp.setpoint, heater)
    model = setup.problem.model
    over = {k: float(v) for k, v in fb.loops.get(lp.name, {}).items()}
    bad = [k for k in over if k not in ("output_weight", "integral_weight", "input_weight", "process_noise", "measurement_noise")]
    if bad:
        raise ConfigError(f"feedback.loops.{lp.name}: unknown keys {bad}")
    get = lambda k: over.get(k, getattr(fb, k))  # noqa: E731
    weights = LQGWeights(get("output_weight"), get("integral_weight"), get("input_weight"), get("process_noise"),
                         get("measurement_noise"))
    spans = [lp.valve_limits[1] - lp.valve_limits[0]]
    inputs = [setup.problem.i_fast]
    names = [lp.valve]
    if fb.heater_in_feedback:
        spans.append(lp.heater_limits[1] - lp.heater_limits[0])
        inputs.append(setup.problem.i_slow)
        names.append(lp.heater)
    lin = linearise(model, res.x, res.u, d)
    design = design_feedback(lin, inputs, names, setup.problem.i_y, spans, weights, fb.band_decades, fb.min_delay_margin)
    point = {"condition": cond.tolist(), "setpoint": lp.setpoint, "heater": heater, "valve": float(res.u[setup.problem.i_fast])}
    # the baseline's operating point
    try:
        base_res, _ = _trim_at(setup, cond, lp.setpoint, lp.heater_limits[0])
    except SolverError:
        base_res = None
    if base_res is None:  # heating: valve at its top, heater trimmed -> linearise the valve channel there
        base_res = _baseline_heating_point(setup, cond, lp.setpoint)
    blin = linearise(model, base_res.x, base_res.u, d)
    bdesign = design_feedback(blin, [setup.problem.i_fast], [lp.valve], setup.problem.i_y, spans[:1], weights, fb.band_decades,
                              fb.min_delay_margin)
    comp = bdesign.compensator
    pi = fit_pi_lag(lambda w: response(comp, w), bdesign.fits[0].band, lag=False).controller
    bpoint = {"condition": cond.tolist(), "setpoint": lp.setpoint, "heater": float(base_res.u[setup.problem.i_slow]),
              "valve": float(base_res.u[setup.problem.i_fast])}
    return design, pi, point, bpoint


def _baseline_heating_point(setup: LoopSetup, cond, setpoint):
    """Valve at its top, the heater level that holds the setpoint (bisection on the heater)."""
    from tmscal.calibrate.trim import Trim

    pr, lp = setup.problem, setup.spec
    trim = Trim(pr.model, lp.output, lp.heater, tuple(lp.heater_limits), [h.channel() for h in pr.loop.held])
    u = pr.u_default.copy()
    u[pr.i_fast] = lp.valve_limits[1]
    targets = [setpoint] + [h.setpoint for h in pr.loop.held]
    res = trim.solve(u, setup.disturbances(cond), targets, state_guess(pr.model, float(setpoint)))
    if res.status != "ok":
        raise SolverError(f"loop {setup.name!r}: the design condition has no steady state for the baseline either ({res.status})")
    return res


def calibrate_loop(setup: LoopSetup, recipe: CalibrateRecipe, executor=None, progress=None,
                   tables: bool = True) -> LoopCalibration:
    """Run the whole calibration of one loop (see module)."""
    c, s, lp = recipe.conditions, recipe.svm, setup.spec
    chunk = recipe.fitness.chunk
    wall = {}
    t0 = time.perf_counter()
    cond, sp = sample_conditions(recipe, lp, c.n_train, c.seed_train)
    train = fitness_grid(setup.problem, cond, sp, executor, progress, chunk, f"{lp.name}: fitness of {len(cond)} training conditions")
    wall["train_grid_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    X = setup.feature_matrix(train.conditions, train.setpoints)
    ff, cands, held = select_feedforward(X, train.classes, setup.features.names, lp.heater_limits, s.C, s.sigma, s.folds,
                                         recipe.seed, s.max_stored_values)
    wall["svm_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    vcond, vsp = sample_conditions(recipe, lp, c.n_validate, c.seed_validate)
    val = fitness_grid(setup.problem, vcond, vsp, executor, progress, chunk, f"{lp.name}: fitness of {len(vcond)} validation conditions")
    wall["validate_grid_s"] = time.perf_counter() - t0

    def svm_classes(C, S):
        return ff.classes(setup.feature_matrix(C, S))

    def svm_heater(C, S):
        return ff.heater(setup.feature_matrix(C, S))

    validation = validate_map(svm_classes, val, svm_heater, s.fitness_tolerance)
    table_results, nominal, svm_nominal = [], None, None
    if tables and recipe.tables.cells:
        t0 = time.perf_counter()
        tcond, tsp = sample_conditions(recipe, lp, recipe.tables.n_validate, recipe.tables.seed_validate, setpoint=lp.setpoint)
        nominal = fitness_grid(setup.problem, tcond, tsp, executor, progress, chunk,
                               f"{lp.name}: fitness of {len(tcond)} validation conditions at {lp.setpoint:g}")
        svm_nominal = validate_map(svm_classes, nominal, svm_heater, s.fitness_tolerance)
        ranges = np.array([recipe.conditions.ranges[r] for r in ("speed", "load", "water_temperature", "water_flow")])
        for n in recipe.tables.cells:
            centres = LookupTable.centres(ranges, n)
            g = fitness_grid(setup.problem, centres, lp.setpoint, executor, progress, chunk,
                             f"{lp.name}: fitness at the {n}^4 table's cell centres")
            table = LookupTable(ranges, n, g.optimal_slow, g.optimal_fast, tuple(lp.heater_limits))
            v = validate_map(lambda C, S, t=table: t.classes(C), nominal, tolerance=s.fitness_tolerance)
            table_results.append(TableResult(n, table.stored_values(), v.accuracy, table, v.accuracy_within_tolerance))
        wall["tables_s"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    design, pi, point, bpoint = design_loop_feedback(setup, recipe, ff)
    wall["feedback_s"] = time.perf_counter() - t0
    return LoopCalibration(setup, train, val, ff, cands, held, validation, svm_nominal, table_results, nominal, design, pi,
                           point, bpoint, wall)


def _num(v):
    v = float(v)
    return v if math.isfinite(v) else None
