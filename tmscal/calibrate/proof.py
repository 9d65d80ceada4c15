"""The closed-loop proof: the new controller and the baseline on the plant over a test matrix.

Each condition is a cycle: a settling period at the first setpoints (left out of the metrics),
then the recipe's setpoint schedules per loop and its disturbance steps, on the plant that plays
the real system (rig effects on) through :func:`tmscal.closedloop.run_closed_loop`. Both
controllers start from the same state (the plant's steady state at the new controller's first
feedforward setting) and measure the controlled temperatures with thermocouple noise.

Metrics per loop and condition (id ``<loop>-<condition>``): RMSE of the true outlet temperature
to its setpoint, the share of time outside ``± band``, and the heater energy (kWh).
"""

from __future__ import annotations

import fnmatch
import math
from dataclasses import dataclass

import numpy as np

from tmscal.calibrate.recipe import ROLES, CalibrateRecipe, ProofCondition
from tmscal.calibrate.trim import DirectChannel, Trim, state_guess
from tmscal.closedloop import ClosedLoopResult, Cycle, run_closed_loop
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model


@dataclass
class ProofCase:
    """One condition of the test matrix, ready to run."""

    id: str
    condition: ProofCondition
    cycle: Cycle
    x0: np.ndarray
    u0: np.ndarray
    start_status: str


@dataclass
class LoopRun:
    """One controller on one condition."""

    case: str
    controller: str
    result: ClosedLoopResult
    y_true: np.ndarray
    metrics: dict


def schedule(points, t) -> np.ndarray:
    pts = sorted((float(a), float(b)) for a, b in points)
    times = np.array([a for a, _ in pts])
    values = np.array([b for _, b in pts])
    idx = np.searchsorted(times, t, side="right") - 1
    return values[np.clip(idx, 0, None)]


def build_cycle(recipe: CalibrateRecipe, plant: Model, cond: ProofCondition) -> Cycle:
    """The cycle of one condition (see module); times in the recipe count from the end of settling."""
    p = recipe.proof
    settle = p.settle_s
    t = np.arange(0.0, settle + p.duration + 0.5 * p.dt, p.dt)
    names = plant.disturbance_names
    s = recipe.signals
    role_names = {"speed": [s.speed], "load": [s.load], "water_temperature": [s.water_temperature],
                  "water_flow": [lp.water_flow for lp in recipe.loops]}
    base = np.zeros(len(names))
    lo, hi = plant.bounds("disturbances")
    for i, n in enumerate(names):
        if n in recipe.conditions.defaults:
            base[i] = recipe.conditions.defaults[n]
        else:
            mid = 0.5 * (lo[i] + hi[i])
            base[i] = mid if np.isfinite(mid) else 0.0
    for role in ROLES:
        for n in role_names[role]:
            if n not in names:
                raise ConfigError(f"proof: plant {plant.name!r} has no disturbance {n!r} ({role}); it has {names}")
            base[names.index(n)] = getattr(cond, role)
    D = np.tile(base, (len(t), 1))
    for step in p.steps:
        on = t >= settle + step.t
        for role, change in step.change.items():
            for n in role_names[role]:
                D[on, names.index(n)] += change
    D = np.clip(D, lo, hi)
    refs, ref_names = [], []
    for lp in recipe.loops:
        pts = p.setpoints.get(lp.name, [(0.0, lp.setpoint)])
        first = sorted(pts)[0][1]
        r = np.where(t < settle, first, schedule([(a + settle, b) for a, b in pts], t))
        refs.append(r)
        ref_names.append(lp.output)
    return Cycle(cond.id, t, D, np.column_stack(refs), ref_names)


def start_state(plant: Model, recipe: CalibrateRecipe, cycle: Cycle, heaters) -> tuple[np.ndarray, np.ndarray, str]:
    """The plant's steady state with the heaters at ``heaters`` and the valves trimmed to the first
    setpoints (softly: a valve that cannot hold its setpoint sits at its limit)."""
    loops = recipe.loops
    trim = Trim(plant, loops[0].output, loops[0].valve, loops[0].valve_limits,
                [DirectChannel(lp.output, lp.valve, lp.valve_limits) for lp in loops[1:]])
    lo, _ = plant.bounds("inputs")
    u = np.where(np.isfinite(lo), lo, 0.0)
    for lp, q in zip(loops, heaters):
        u[plant.input_names.index(lp.heater)] = q
    res = trim.solve(u, cycle.d[0], cycle.r[0], state_guess(plant, float(cycle.r[0, 0])))
    if res.status == "failed":  # at these heater levels the valves cannot be trimmed: start with the heaters off
        for lp in loops:
            u[plant.input_names.index(lp.heater)] = lp.heater_limits[0]
        res = trim.solve(u, cycle.d[0], cycle.r[0], state_guess(plant, float(cycle.r[0, 0])))
        if res.status == "failed":
            raise ConfigError(f"proof condition {cycle.name!r}: no steady state of plant {plant.name!r} to start from ({res.message})")
        return res.x, res.u, f"{res.status} (heaters off)"
    return res.x, res.u, res.status


def loop_metrics(recipe: CalibrateRecipe, plant: Model, run: ClosedLoopResult, y_true: np.ndarray) -> dict:
    """Per loop: RMSE, % time outside the band and heater energy over the samples after settling."""
    keep = run.t >= recipe.proof.settle_s
    out = {}
    for j, lp in enumerate(recipe.loops):
        e = y_true[keep, j] - run.r[keep, j]
        q = run.u[keep, plant.input_names.index(lp.heater)]
        out[lp.name] = {
            "rmse": float(np.sqrt(np.mean(e**2))) if keep.any() else math.nan,
            "pct_outside": float(100.0 * np.mean(np.abs(e) > recipe.proof.band)) if keep.any() else math.nan,
            "heater_kWh": float(np.sum(q) * recipe.proof.dt / 3600.0),
        }
    return out


def _run_item(item) -> LoopRun:
    """Job: ``(recipe, plant, model, controller, case, noise, seed)``."""
    recipe, plant, model, controller, case, noise, seed = item
    res = run_closed_loop(plant, controller, case.cycle, case.x0, case.u0, model=model, noise_std=noise, seed=seed)
    idx = [plant.output_names.index(lp.output) for lp in recipe.loops]
    y_true = true_outputs(plant, res)[:, idx]
    return LoopRun(case.id, controller.name, res, y_true, loop_metrics(recipe, plant, res, y_true))


def true_outputs(plant: Model, res: ClosedLoopResult) -> np.ndarray:
    """The plant's noise-free outputs along a run, shape (n, n_y), in one call of its mapped ``h``."""
    n = len(res.t)
    if n == 0:
        return np.zeros((0, plant.ny))
    Y = plant.h.map(n)(res.x.T, res.u.T, res.d.T, np.tile(plant.p[:, None], (1, n)))
    return np.asarray(Y).T


def noise_vector(recipe: CalibrateRecipe, plant: Model) -> np.ndarray:
    """Thermocouple noise on every temperature output (degC), none on the rest."""
    return np.array([recipe.plant.noise if s.unit in ("degC", "K") else 0.0 for s in plant.outputs])


def run_matrix(recipe, plant, model, controllers, cases, executor=None, progress=None, description="closed loops") -> list[LoopRun]:
    """Every controller on every case (seeded per case, the same noise for both controllers)."""
    from tmscal.parallel import Executor

    noise = noise_vector(recipe, plant)
    items = [(recipe, plant, model, ctrl, case, noise, recipe.seed + 1000 * k) for k, case in enumerate(cases) for ctrl in controllers]
    labels = [f"controller {ctrl.name!r} on condition {case.id!r}" for case in cases for ctrl in controllers]
    return (executor or Executor()).map(_run_item, items, progress=progress, description=description, labels=labels)


def scaled_params(plant: Model, patterns, factor: float) -> dict[str, float]:
    """The plant's parameters matching any of the glob ``patterns``, times ``factor``."""
    out = {s.name: float(v) * factor for s, v in zip(plant.params, plant.p) if any(fnmatch.fnmatch(s.name, pt) for pt in patterns)}
    if not out:
        raise ConfigError(f"sensitivity: no parameter of plant {plant.name!r} matches {list(patterns)}")
    return out


def approach_ise(model: Model, x0, u, d, i_y: int, target: float, t) -> tuple[float, float]:
    """``(∫ e² dt, t_arrival)``: the squared error (K²·s, trapezoidal) of output ``i_y`` approaching
    ``target`` from the state ``x0`` with the inputs ``u`` (n_u,) and disturbances ``d`` (n_d,) held
    over the grid ``t`` (n_t,), up to its first arrival (``t_arrival``, +inf if it does not arrive
    within ``t``: the integral then runs over all of ``t``).

    With the inputs at the limits that drive the output fastest towards the target, this is the
    least squared error any controller can have on that setpoint step from ``x0`` (the loop is
    monotone: no input history reaches the target sooner)."""
    from tmscal.models.simulate import simulate

    t = np.asarray(t, dtype=float)
    sim = simulate(model, t, x0, np.tile(np.asarray(u, dtype=float), (len(t), 1)), np.tile(np.asarray(d, dtype=float), (len(t), 1)))
    y = sim.y[:, i_y]
    sign = 1.0 if target >= y[0] else -1.0
    e = sign * (target - y)
    hit = np.flatnonzero(e <= 0)
    if len(hit):
        k = int(hit[0])
        frac = e[k - 1] / (e[k - 1] - e[k])  # the crossing between samples k-1 and k
        tt = np.r_[t[:k], t[k - 1] + frac * (t[k] - t[k - 1])]
        ee = np.r_[e[:k], 0.0]
    else:
        tt, ee = t, e
    return float(np.trapezoid(ee**2, tt)), (float(tt[-1] - t[0]) if len(hit) else math.inf)


def setpoint_step_floor(recipe: CalibrateRecipe, plant: Model, cond: ProofCondition, horizon_s: float = 900.0,
                        levels: int = 10) -> dict[str, dict[str, float]]:
    """The least RMSE any controller can reach on a proof condition's first setpoint step up and back
    down, per loop: from the plant's steady state at the old setpoint with each of ``levels``
    heater levels (valve trimmed; the other loops held by their valves at the hottest of their
    setpoints for a rise, the coldest for a fall), the valve and heater at the
    limits that drive the outlet to the new setpoint fastest (:func:`approach_ise`); the least ISE
    over the start settings, up and down, over the proof's ``duration`` (the error elsewhere counted
    as zero). The step back counts only when the fastest approach arrives at the new setpoint
    before the schedule steps back (else no controller completes the first step, and the return
    starts from wherever it got: only the first step is a floor then). Returns
    ``{loop: {"ise_up", "ise_down", "t_arrival_up", "rmse_floor"}}``."""
    loops = recipe.loops
    names = plant.disturbance_names
    d = np.zeros(plant.nd)
    for role, n in (("speed", recipe.signals.speed), ("load", recipe.signals.load),
                    ("water_temperature", recipe.signals.water_temperature)):
        d[names.index(n)] = getattr(cond, role)
    for lp in loops:
        d[names.index(lp.water_flow)] = cond.water_flow
    t = np.arange(0.0, horizon_s + 0.5 * recipe.proof.dt, recipe.proof.dt)
    out = {}
    for lp in loops:
        others = [o for o in loops if o.name != lp.name]
        pts = sorted(recipe.proof.setpoints.get(lp.name, [(0.0, lp.setpoint)]))
        if len(pts) < 2:
            continue
        r0, r1 = pts[0][1], pts[1][1]
        window = pts[2][0] - pts[1][0] if len(pts) > 2 else math.inf
        iv, ih = plant.input_names.index(lp.valve), plant.input_names.index(lp.heater)
        trim = Trim(plant, lp.output, lp.valve, tuple(lp.valve_limits), [DirectChannel(o.output, o.valve, tuple(o.valve_limits)) for o in others])

        def held(up: bool, others=others) -> list[float]:
            # the other loops at the hottest of their schedules while this one rises, the coldest while it
            # falls: their heat through the block only speeds the rise (slows the fall) -- a floor either way
            sched = [[b for _, b in recipe.proof.setpoints.get(o.name, [(0.0, o.setpoint)])] for o in others]
            return [max(v) if up else min(v) for v in sched]
        ise = {}
        for key, start, target in (("ise_up", r0, r1), ("ise_down", r1, r0)):
            up = target > start
            best, arrival = math.inf, math.inf
            for q in np.linspace(lp.heater_limits[0], lp.heater_limits[1], levels):
                for q_other in (0.0, 1.0):  # the other loops' heaters off, else full
                    u = np.zeros(plant.nu)
                    u[ih] = q
                    for o in others:
                        lo_, hi_ = o.heater_limits
                        u[plant.input_names.index(o.heater)] = lo_ + q_other * (hi_ - lo_)
                    res = trim.solve(u, d, [start] + held(up), state_guess(plant, float(start)))
                    if res.status == "ok":
                        break
                if res.status != "ok":
                    continue
                push = res.u.copy()
                push[iv] = lp.valve_limits[1] if up else lp.valve_limits[0]
                push[ih] = lp.heater_limits[1] if up else lp.heater_limits[0]
                try:
                    e2, t_arr = approach_ise(plant, res.x, push, d, plant.output_names.index(lp.output), target, t)
                except ConfigError:  # a start outside the plant's state bounds (a heater coil beyond 200 °C): not a setting
                    continue
                best, arrival = min(best, e2), min(arrival, t_arr)
            ise[key] = best
            if key == "ise_up":
                ise["t_arrival_up"] = arrival
        total = ise["ise_up"] + (ise["ise_down"] if ise["t_arrival_up"] <= window else 0.0)
        out[lp.name] = {**ise, "rmse_floor": math.sqrt(total / (recipe.proof.duration + recipe.proof.dt))}
    return out
