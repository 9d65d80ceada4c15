"""Simulation-error refinement at a moderate size: 8 states, 60 active terms, 100 segments × 200 samples.

The problem: an 8-temperature BEV-like thermal network (battery, chiller, drive, radiator,
cabin loops) with flows, a valve, heater power and the load signals, identified as a SINDy
model with 60 active terms (the physics terms plus small extra terms, as a sparse fit keeps
them); the sparse fit is the truth with every coefficient off by up to ±20 %. Ten training
cases and five held-out cases of 1800 s at 1 s, 0.05 K measurement noise.

Side by side (each in its own process, peak RSS from ``getrusage``):

* ``ours``: :func:`tmscal.identify.sindy.refine.refine` (CasADi forward sensitivities built once
  for one segment, mapped over the segments, exact Jacobian into least_squares);
* ``fd``: the same residuals and least_squares with scipy's finite-difference Jacobian
  (``jac="2-point"``), the usual way without CasADi;
* ``naive``: the Jacobian of the unrolled multi-segment expression (SX, ``ca.jacobian``),
  built for 1 and 2 segments and extrapolated to 100 (building it for 100 does not fit in memory).

Run: ``python benchmarks/bench_refine.py`` (about two minutes on 2 cores).
"""

from __future__ import annotations

import json
import resource
import subprocess
import sys
import time

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from tmscal.identify import estimate as E
from tmscal.identify.sindy import refine as R
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.terms import advection, inverse, joule, library, polynomial, ram_air, valve_advection
from tmscal.models.protocol import Signal
from tmscal.models.simulate import simulate, step_function

TEMPS = [f"T_{i}" for i in range(1, 9)]
INPUTS = ["m_1", "m_2", "V1", "Q"]
DIST = ["T_amb", "v", "I_bat", "P_trac"]
N_SEGMENTS, L, N_ACTIVE = 100, 200, 60


def plant_library():
    pairs = [("T_2", "T_1"), ("T_3", "T_2"), ("T_7", "T_2"), ("T_5", "T_4"), ("T_6", "T_5"), ("T_8", "T_7")]
    return library(
        TEMPS + INPUTS + DIST,
        polynomial(TEMPS + ["Q", "T_amb", "P_trac"], 1),
        inverse(TEMPS, offset=273.15),
        advection(["m_1", "m_2"], pairs),
        valve_advection(["V1"], ["m_2"], pairs),
        ram_air(["T_3", "T_6"], "T_amb", "v"),
        joule(["I_bat"]),
    )


PHYSICS = {  # (state, term): coefficient
    ("T_1", "I_bat^2"): 2e-6, ("T_1", "T_1"): -0.01, ("T_1", "T_2"): 0.01,
    ("T_2", "T_1"): 0.004, ("T_2", "T_2"): -0.004, ("T_2", "m_1*(T_3-T_2)"): 0.002, ("T_2", "m_1*(T_7-T_2)"): 0.001,
    ("T_3", "m_1*(T_3-T_2)"): -0.002, ("T_3", "(T_3-T_amb)*v"): -2e-4,
    ("T_4", "P_trac"): 0.004, ("T_4", "T_4"): -0.02, ("T_4", "T_5"): 0.02,
    ("T_5", "T_4"): 0.008, ("T_5", "T_5"): -0.008, ("T_5", "V1*m_2*(T_6-T_5)"): 0.003,
    ("T_6", "V1*m_2*(T_6-T_5)"): -0.003, ("T_6", "(T_6-T_amb)*v"): -3e-4,
    ("T_7", "Q"): 0.02, ("T_7", "m_1*(T_7-T_2)"): -0.002, ("T_7", "T_7"): -0.001, ("T_7", "T_amb"): 0.001,
    ("T_8", "T_7"): 0.003, ("T_8", "T_8"): -0.003,
}


def truth_model(seed=0) -> SindyModel:
    lib = plant_library()
    coef = np.zeros((len(lib), 8))
    for (state, term), c in PHYSICS.items():
        coef[lib.names.index(term), TEMPS.index(state)] = c
    rng = np.random.default_rng(seed)
    free = np.argwhere(coef == 0)
    extra = free[rng.choice(len(free), N_ACTIVE - len(PHYSICS), replace=False)]
    z = np.column_stack([rng.uniform(5, 60, (2000, 8)), rng.uniform(2, 15, (2000, 2)), rng.uniform(0, 1, 2000),
                         rng.uniform(0, 3, 2000), rng.uniform(-15, 35, 2000), rng.uniform(0, 130, 2000),
                         rng.uniform(-150, 250, 2000), rng.uniform(-5, 40, 2000)])
    rms = np.sqrt(np.mean(lib.evaluate(z) ** 2, axis=0))
    for i, j in extra:  # small terms, each worth about 2e-4 K/s at typical values
        coef[i, j] = rng.choice([-1, 1]) * 2e-4 / rms[i]
    return SindyModel(
        terms=lib, coef=coef,
        states=[Signal(n, "degC") for n in TEMPS],
        inputs=[Signal("m_1", "l/min"), Signal("m_2", "l/min"), Signal("V1"), Signal("Q", "kW")],
        disturbances=[Signal("T_amb", "degC"), Signal("v", "km/h"), Signal("I_bat", "A"), Signal("P_trac", "kW")],
    )


def cases(model: SindyModel, n_cases: int, seed: int, n: int = 1801):
    rng = np.random.default_rng(seed)
    plant = model.to_model("plant")
    t = np.arange(n, dtype=float)
    out = []
    for k in range(n_cases):
        held = lambda lo, hi, every: np.repeat(rng.uniform(lo, hi, n // every + 1), every)[:n]  # noqa: E731
        u = np.column_stack([held(2, 12, 120), held(2, 15, 150), held(0, 1, 200), held(0, 3, 180)])
        v = held(0, 130, 60)
        d = np.column_stack([np.full(n, rng.uniform(-15, 35)), v, held(-150, 250, 30), 0.2 * v + held(-5, 20, 30)])
        sim = simulate(plant, t, rng.uniform(5, 40, 8), u, d)
        assert sim.success, sim.message
        out.append(E.Case(t, sim.x + rng.normal(scale=0.05, size=sim.x.shape), u, d, name=f"{seed}-{k}"))
    return out


def problem():
    truth = truth_model()
    train, test = cases(truth, 10, seed=1), cases(truth, 5, seed=2)
    rng = np.random.default_rng(3)
    start = truth.with_theta(truth.theta * (1 + rng.uniform(-0.2, 0.2, truth.theta.size)))
    return truth, start, train, test


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_ours():
    truth, start, train, test = problem()
    base = peak_rss_mb()
    before = R.check_stability(start, test)
    t0 = time.perf_counter()
    res = R.refine(start, train, segment_samples=L, n_segments=N_SEGMENTS, seed=0, max_iter=30)
    wall = time.perf_counter() - t0
    after = R.check_stability(res.model, test)
    floor = R.check_stability(truth, test)
    return {
        "wall_s": wall, "status": res.status, "iterations": res.iterations, "nfev": res.nfev,
        "substeps": res.substeps, "n_theta": int(res.theta_after.size), "jacobian_mb": res.jacobian_bytes / 2**20,
        "cost_before": res.cost_before, "cost_after": res.cost_after,
        "test_rmse_before": float(before.rmse.mean()), "test_rmse_after": float(after.rmse.mean()),
        "test_rmse_truth": float(floor.rmse.mean()), "n_diverged_before": before.n_diverged,
        "coef_err_before": float(np.abs(start.theta / truth.theta - 1).max()),
        "coef_err_after": float(np.abs(res.theta_after / truth.theta - 1).max()),
        "rss_before_mb": base, "peak_rss_mb": peak_rss_mb(),
    }


def _segments_data(start, train):
    pm = start.to_model("p", parametric=True)
    segs = E.sample_segments(train, L, N_SEGMENTS, seed=0)
    scale = E._scale(np.concatenate([c.x for c in train]), None, "bench")
    n_sub = E._substeps(pm, train, segs, 1.0, pm.p)
    fns = tuple(E._segment_function(pm, 1.0, n_sub, L, 1 / scale, jacobian=j) for j in (False, True))
    return pm, E._Segments(fns, pm.nx, train, segs, L), n_sub, scale


def run_fd():
    truth, start, train, test = problem()
    base = peak_rss_mb()
    t0 = time.perf_counter()
    _, seg, _, _ = _segments_data(start, train)
    theta0 = start.theta
    s = np.abs(theta0)
    root_n = np.sqrt(seg.m)
    n_calls = [0]

    def fun(delta):
        n_calls[0] += 1
        return seg.residual(theta0 + s * delta) / root_n

    sol = least_squares(fun, np.zeros(theta0.size), jac="2-point", method="trf", x_scale="jac", max_nfev=30)
    wall = time.perf_counter() - t0
    after = R.check_stability(start.with_theta(theta0 + s * sol.x), test)
    return {
        "wall_s": wall, "status": E.LEAST_SQUARES_STATUS[sol.status], "iterations": int(sol.njev or 0),
        "residual_evaluations": n_calls[0], "cost_after": float(np.mean((fun(sol.x) * root_n) ** 2)),
        "test_rmse_after": float(after.rmse.mean()), "rss_before_mb": base, "peak_rss_mb": peak_rss_mb(),
    }


def run_naive(n_seg: int):
    truth, start, train, test = problem()
    base = peak_rss_mb()
    t0 = time.perf_counter()
    pm = start.to_model("p", parametric=True)
    segs = E.sample_segments(train, L, N_SEGMENTS, seed=0)[:n_seg]
    step = step_function(pm, 1.0, E._substeps(pm, train, segs, 1.0, pm.p))
    th = ca.SX.sym("th", len(pm.params))
    r = []
    for c, k in segs:
        case = train[c]
        x = ca.DM(case.x[k])
        for j in range(L - 1):
            x = step(x, case.u[k + j], case.d[k + j], th)
            r.append(x - case.x[k + j + 1])
    r = ca.vertcat(*r)
    J = ca.Function("J", [th], [r, ca.jacobian(r, th)])
    build = time.perf_counter() - t0
    t1 = time.perf_counter()
    J(start.theta)
    return {"n_segments": n_seg, "build_s": build, "eval_s": time.perf_counter() - t1,
            "rss_before_mb": base, "peak_rss_mb": peak_rss_mb()}


def child(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ours = child(["ours"])
    fd = child(["fd"])
    naive = [child(["naive", str(n)]) for n in (1, 2)]
    print(f"refinement: 8 states, {ours['n_theta']} active terms, {N_SEGMENTS} segments x {L} samples, "
          f"RK4 {ours['substeps']} substep(s)/sample; 10 training and 5 test cases of 1800 s")
    print(f"{'':28s}{'ours (CasADi sens.)':>22s}{'fd (scipy 2-point)':>22s}")
    print(f"{'wall time [s]':28s}{ours['wall_s']:22.1f}{fd['wall_s']:22.1f}")
    print(f"{'status':28s}{ours['status']:>22s}{fd['status']:>22s}")
    print(f"{'Jacobian evaluations':28s}{ours['iterations']:22d}{fd['iterations']:22d}")
    print(f"{'segment cost after':28s}{ours['cost_after']:22.3e}{fd['cost_after']:22.3e}")
    print(f"{'test free-run RMSE [K]':28s}{ours['test_rmse_after']:22.3f}{fd['test_rmse_after']:22.3f}")
    print(f"{'peak RSS [MB]':28s}{ours['peak_rss_mb']:22.0f}{fd['peak_rss_mb']:22.0f}")
    print(f"{'  of which before the solve':28s}{ours['rss_before_mb']:22.0f}{fd['rss_before_mb']:22.0f}")
    print(f"ours: segment cost {ours['cost_before']:.3e} -> {ours['cost_after']:.3e}; test free-run RMSE "
          f"{ours['test_rmse_before']:.3f} K -> {ours['test_rmse_after']:.3f} K (truth {ours['test_rmse_truth']:.3f} K, "
          f"the 0.05 K noise); max coefficient error {ours['coef_err_before']:.1%} -> {ours['coef_err_after']:.2%}; "
          f"Jacobian held {ours['jacobian_mb']:.0f} MB")
    per = [(n["peak_rss_mb"] - n["rss_before_mb"], n["build_s"] + n["eval_s"]) for n in naive]
    mb_per_seg, s_per_seg = per[1][0] - per[0][0], per[1][1] - per[0][1]
    for n in naive:
        print(f"naive unrolled SX Jacobian, {n['n_segments']} segment(s): build {n['build_s']:.1f} s, "
              f"evaluate {n['eval_s']:.1f} s, peak RSS {n['peak_rss_mb']:.0f} MB")
    print(f"naive extrapolated to {N_SEGMENTS} segments: ~{(per[0][0] + (N_SEGMENTS - 1) * mb_per_seg) / 1024:.0f} GB, "
          f"~{per[0][1] + (N_SEGMENTS - 1) * s_per_seg:.0f} s")


if __name__ == "__main__":
    if len(sys.argv) == 1:
        main()
    else:
        kind = sys.argv[1]
        result = run_ours() if kind == "ours" else run_fd() if kind == "fd" else run_naive(int(sys.argv[2]))
        print(json.dumps(result))
