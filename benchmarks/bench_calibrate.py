"""The fitness grid of ``tmscal calibrate``: 500 training conditions of the dyno's coolant loop,
serial and with ``--jobs 2`` side by side, and a naive peer (scipy's LSODA, one run at a time,
on a subset, extrapolated to the grid).

    python benchmarks/bench_calibrate.py                 # 500 conditions, serial and 2 jobs, peer on 10
    python benchmarks/bench_calibrate.py --n 100 --peer-n 4
    python benchmarks/bench_calibrate.py --floor         # the proof's setpoint-step floor beside a run's RMSEs

Target (issue 15): the 500-condition grid in <= 5 minutes on 2 cores with --jobs 2. The grid
is identical whichever way it runs (checked here). Each condition: 10 heater levels, the valve
trimmed at each, 4 open-loop responses of 300 s per feasible candidate on the 12-state model.
"""

from __future__ import annotations

import argparse
import os
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.integrate import solve_ivp

from tmscal.calibrate.fitness import _weighted_gains, fitness_grid, fitness_values, weighted_integral
from tmscal.calibrate.recipe import CalibrateRecipe
from tmscal.calibrate.setup import loop_setups, sample_conditions
from tmscal.parallel import Executor
from tmscal.plants.registry import plant_model

ROOT = Path(__file__).resolve().parents[1]


def peer_condition(problem, values, setpoint):
    """The same fitness, run by run with scipy's LSODA (no batching, no compiled responses)."""
    m, lp, spec = problem.model, problem.loop, problem.spec
    trim = problem.trim()
    d0 = problem.disturbances(values)
    t_eval = np.arange(spec.n_steps + 1) * spec.dt
    F = []
    for level in lp.levels():
        u = problem.u_default.copy()
        u[problem.i_slow] = level
        res = trim.solve(u, d0, [setpoint] + [h.setpoint for h in lp.held], np.full(m.nx, setpoint))
        if not res.feasible:
            F.append(np.nan)
            continue
        x, u0 = res.x, res.u
        y_ss = m.output(x, u0, d0)[problem.i_y]
        g_u, g_d = _weighted_gains(m, x, u0, d0, problem.i_y, spec.tau)
        up, um = u0.copy(), u0.copy()
        for i, (lo, hi) in ((problem.i_fast, lp.fast_limits), (problem.i_slow, lp.slow_limits)):
            up[i], um[i] = (hi, lo) if g_u[i] >= 0 else (lo, hi)
        step = np.zeros(m.nd)
        step[problem.i_cond] = np.asarray(lp.directions) * np.asarray(lp.steps)
        lo, hi = (np.asarray(b, dtype=float) for b in problem.d_bounds)  # the disturbance steps stay in the ranges
        runs = [(up, d0), (um, d0), (u0, np.clip(d0 + step, lo, hi)), (u0, np.clip(d0 - step, lo, hi))]
        Y = []
        for uu, dd in runs:
            sol = solve_ivp(lambda t, xx: m.rhs(xx, uu, dd), (0, t_eval[-1]), x, method="LSODA", t_eval=t_eval, rtol=1e-6, atol=1e-8)
            Y.append(np.array([m.output(xx, uu, dd)[problem.i_y] for xx in sol.y.T]))
        dy = np.stack([Y[0] - y_ss, y_ss - Y[1], Y[2] - y_ss, y_ss - Y[3]])
        I = weighted_integral(t_eval, dy, spec.tau)
        F.append(fitness_values(*I, spec.eta)[2])
    return np.array(F)


def floor(summary: Path, engine_change: float | None = None, only: list[str] | None = None) -> None:
    """Per proof condition and loop, the least RMSE any controller can reach on the cycle's setpoint
    steps alone (:func:`tmscal.calibrate.proof.setpoint_step_floor`, on the plant of the recipe),
    beside the RMSEs of a ``dyno-calibrate`` run: baseline RMSE / floor bounds the ratio baseline /
    new any controller can reach. With ``engine_change``, the floor on the engine whose a1..a3
    are that many times the plant's as well (``datasets make dyno --engine-change``); ``only``: these
    proof condition ids, in this order (default: all)."""
    import json

    from tmscal.calibrate.engine_change import changed_params
    from tmscal.calibrate.proof import setpoint_step_floor

    recipe = CalibrateRecipe.model_validate(tomllib.loads((ROOT / "recipes" / "dyno-calibrate.toml").read_text()))
    plant = plant_model(recipe.plant.name)
    changed = plant_model(recipe.plant.name, changed_params(engine_change)) if engine_change else None
    metrics = json.loads(summary.read_text())["metrics"]["conditions"] if summary.exists() else {}
    load = os.getloadavg()
    print(f"setpoint-step floor on plant {plant.name!r} ({plant.nx} states); run {summary if metrics else '(none)'}; "
          f"load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    print(f"{'loop-condition':24s} {'floor [K]':>10s} {'new [K]':>9s} {'baseline [K]':>13s} {'baseline/new':>13s} {'baseline/floor':>15s}")
    ratios, bounds, floors, floors_changed = [], [], [], []
    t0 = time.perf_counter()
    by_id = {c.id: c for c in recipe.proof.conditions}
    unknown = [c for c in only or [] if c not in by_id]
    if unknown:
        raise SystemExit(f"--conditions: {unknown} are not proof conditions ({list(by_id)})")
    for cond in [by_id[c] for c in only] if only else recipe.proof.conditions:
        other = setpoint_step_floor(recipe, changed, cond) if changed else {}
        for loop, v in setpoint_step_floor(recipe, plant, cond).items():
            key = f"{loop}-{cond.id}"
            m = metrics.get(key, {})
            new, base = m.get("rmse_new", float("nan")), m.get("rmse_baseline", float("nan"))
            ratios.append(base / new)
            bounds.append(base / v["rmse_floor"])
            floors.append(v["rmse_floor"])
            extra = ""
            if loop in other:
                floors_changed.append(other[loop]["rmse_floor"])
                extra = f"   floor ×{engine_change:g} engine {other[loop]['rmse_floor']:.3f}"
            print(f"{key:24s} {v['rmse_floor']:10.3f} {new:9.3f} {base:13.3f} {base / new:13.2f} {base / v['rmse_floor']:15.2f}"
                  f"{extra}", flush=True)
    print(f"median baseline/new {np.nanmedian(ratios):.2f}; median baseline/floor {np.nanmedian(bounds):.2f} "
          f"(no controller's median ratio can exceed it); {time.perf_counter() - t0:.0f} s")
    if floors_changed:
        print(f"mean floor: this engine {np.mean(floors):.3f} K, the ×{engine_change:g} engine {np.mean(floors_changed):.3f} K "
              f"(ratio {np.mean(floors_changed) / np.mean(floors):.3f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=500)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--peer-n", type=int, default=10)
    ap.add_argument("--no-serial", action="store_true", help="skip the serial run")
    ap.add_argument("--floor", action="store_true", help="instead: the proof's setpoint-step RMSE floor beside a run's RMSEs")
    ap.add_argument("--summary", type=Path, default=ROOT / "reports" / "dyno-calibrate" / "latest" / "summary.json",
                    help="with --floor: the dyno-calibrate run whose RMSEs are compared")
    ap.add_argument("--conditions", nargs="+", default=None, help="with --floor: only these proof condition ids, in this order")
    ap.add_argument("--engine-change", type=float, default=None, help="with --floor: also the floor on an engine with a1..a3 this many times")
    a = ap.parse_args()
    if a.floor:
        floor(a.summary, a.engine_change, a.conditions)
        return
    recipe = CalibrateRecipe.model_validate(tomllib.loads((ROOT / "recipes" / "dyno-calibrate.toml").read_text()) | {"model": {"plant": "dyno_greybox"}})
    model = plant_model("dyno_greybox")
    setup = loop_setups(model, recipe)[0]
    cond, sp = sample_conditions(recipe, setup.spec, a.n, recipe.conditions.seed_train)
    load = os.getloadavg()
    print(f"fitness grid: {a.n} conditions of loop {setup.name!r} on {model.name} ({model.nx} states), "
          f"{recipe.fitness.levels} levels, horizon {recipe.fitness.horizon_taus:g} tau; load {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")
    rows = []
    grids = {}
    if not a.no_serial:
        t0 = time.perf_counter()
        grids["serial"] = fitness_grid(setup.problem, cond, sp, Executor(), chunk=recipe.fitness.chunk)
        rows.append(("tmscal, serial", time.perf_counter() - t0, a.n))
    t0 = time.perf_counter()
    with Executor(jobs=a.jobs) as ex:
        grids["jobs"] = fitness_grid(setup.problem, cond, sp, ex, chunk=recipe.fitness.chunk)
    rows.append((f"tmscal, --jobs {a.jobs}", time.perf_counter() - t0, a.n))
    if a.peer_n:
        t0 = time.perf_counter()
        peer = [peer_condition(setup.problem, c, s) for c, s in zip(cond[: a.peer_n], sp[: a.peer_n])]
        el = time.perf_counter() - t0
        rows.append((f"scipy LSODA run by run ({a.peer_n} conditions, extrapolated)", el * a.n / a.peer_n, a.peer_n))
        ours = np.array([r.F for r in grids["jobs"].results[: a.peer_n]])
        ok = np.isfinite(ours) & np.isfinite(np.array(peer))
        rel = np.max(np.abs(np.array(peer)[ok] / ours[ok] - 1)) if ok.any() else float("nan")
    print(f"{'':52s} {'wall [s]':>10s} {'per condition [ms]':>20s}")
    for name, s, n in rows:
        print(f"{name:52s} {s:10.1f} {1000 * s / a.n:20.1f}")
    if "serial" in grids:
        same = all(np.array_equal(x.F, y.F, equal_nan=True) for x, y in zip(grids["serial"].results, grids["jobs"].results))
        print(f"serial and --jobs {a.jobs} grids identical: {same}")
    if a.peer_n:
        print(f"peer fitness vs ours on {a.peer_n} conditions: max relative difference {rel:.2e} (LSODA rtol 1e-6, ours RK4 at dt = 1 s)")
    print(f"classes: {grids['jobs'].class_shares()}, no feasible setting: {grids['jobs'].n_infeasible}")
    target = 300.0
    t_jobs = rows[1 if "serial" in grids else 0][1]
    print(f"target: --jobs {a.jobs} <= {target:g} s: {'met' if t_jobs <= target else 'NOT met'} ({t_jobs:.1f} s)")


if __name__ == "__main__":
    main()
