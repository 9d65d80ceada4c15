"""The OCP of `tmscal assess-ocp` against the thesis's formulation, on the same identified model.

The thesis (Appendix A.2): no scaling, N tied to T (Δt = 1 s), one RK4 step per interval, the
initial state and input repeated as the initial point, IPOPT's defaults (monotone μ), CasADi's own
derivatives of the whole NLP. Ours: scaled, M from the eigenvalues, a simulated initial guess,
adaptive μ, Jacobian and Hessian assembled from compiled per-interval functions. Both at
T = 300 s, N = 300 from the hot case in the plant's full box (the thesis's bounds), then ours in
the trusted box, with the exact Hessian, Gauss-Newton and L-BFGS (capped by --wall-cap), and ours
at T = 1800 s, N = 1800 (target: <= 60 s on 2 cores), hot and cold: from a simulation, and from
the N = 900 optimum interpolated (primal-dual; assess-ocp's continuation), with N = 900's own row.

    python benchmarks/bench_ocp.py                       # the model of reports/bev-sindy/latest
    python benchmarks/bench_ocp.py --run PATH/TO/RUN     # another bev-sindy run
    python benchmarks/bench_ocp.py --quick               # T = 120 s only (a smoke run)
    python benchmarks/bench_ocp.py --only 1800           # the rows matching a substring

Prints one table: formulation, box, case, T, N, M, status, iterations, wall s, CPU s, objective.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tmscal.control.ocp import OCP, Cost, operating_points  # noqa: E402
from tmscal.control.ocp_bounds import bounds_of, full_box, ocp_box  # noqa: E402
from tmscal.data import store  # noqa: E402
from tmscal.models.reference import ModelRef, resolve_model  # noqa: E402
from tmscal.ocp_assessment import THESIS_LIMITS, CasesSpec, pick_cases  # noqa: E402
from tmscal.plants.registry import plant_model  # noqa: E402

THESIS_IPOPT = {"mu_strategy": "monotone", "max_iter": 3000}


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def solve(model, case, bounds, cost, T, N, *, thesis: bool, derivatives="assembled", hessian="exact", source=None,
          wall_cap=None, jit=True):
    """One solve; ``source`` an optimum of the same case at ``N/2`` to start from (primal-dual)."""
    x0, u0 = case.x0(model), case.inputs(model)
    d = case.disturbances(model, T / N, N)
    r = np.full((N, 1), 25.0)
    opts = {"max_wall_time": wall_cap} if wall_cap else {}
    c0, t0 = cpu_s(), time.perf_counter()
    if thesis:
        ocp = OCP(model, horizon=T, intervals=N, cost=cost, bounds=bounds, substeps=1, scale=False,
                  derivatives="casadi", options={"mu_strategy": "monotone"}, jit=False)
        res = ocp.solve(x0, d, r, u0, guess=ocp.constant_guess(x0, u0))
    else:
        ocp = OCP(model, horizon=T, intervals=N, cost=cost, bounds=bounds, derivatives=derivatives, hessian=hessian,
                  options=opts, substep_points=operating_points(model, x0, d[0], bounds), jit=jit and derivatives == "assembled")
        res = ocp.solve(x0, d, r, u0, warm_start=ocp.warm_start_from(source, d) if source is not None else None)
    return ocp, res, time.perf_counter() - t0, cpu_s() - c0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", default="bev-sindy", help="a bev-sindy run (recipe stem under --out-root, or a path)")
    ap.add_argument("--out-root", default="reports")
    ap.add_argument("--store", default=None)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="", help="only the rows whose 'formulation box case T' contains this")
    ap.add_argument("--wall-cap", type=float, default=180.0, help="IPOPT's max_wall_time for the approximate Hessians")
    args = ap.parse_args()
    res = resolve_model(ModelRef(run=args.run, configuration="heat_pumping"), out_root=args.out_root, store=args.store)
    model = res.model
    ds = store.load(res.dataset, args.store)
    prov = ds.provenance.get("plant_params", {})
    plant = plant_model("bev", {k: v["value"] for k, v in prov.items()} or None)
    cases = {c.name: c for c in pick_cases(ds, CasesSpec(), "heat_pumping")}
    full = full_box(model, THESIS_LIMITS, plant)
    trusted, _ = ocp_box(model, full, res.trusted.box if res.trusted else None, 0.05)
    boxes = {"plant": bounds_of(model, full), "trusted": bounds_of(model, trusted)}
    scale = {n: hi - lo for n, (lo, hi) in full.items() if n in model.input_names}
    cost = Cost(track={"T_1": 1.0}, moves={n: 10.0 for n in model.input_names}, scale=scale)
    T1 = 120.0 if args.quick else 300.0
    # name, box, case, T, N, thesis, derivatives, hessian, from (a row's name whose optimum starts it)
    plan = [("thesis (A.2)", "plant", "hot", T1, int(T1), True, "casadi", "exact", None),
            ("ours, CasADi derivatives", "plant", "hot", T1, int(T1), False, "casadi", "exact", None),
            ("ours", "plant", "hot", T1, int(T1), False, "assembled", "exact", None),
            ("ours", "trusted", "hot", T1, int(T1), False, "assembled", "exact", None),
            ("ours, Gauss-Newton", "trusted", "hot", T1, int(T1), False, "assembled", "gauss-newton", None),
            ("ours, L-BFGS", "trusted", "hot", T1, int(T1), False, "assembled", "limited-memory", None)]
    if not args.quick:
        for case in ("hot", "cold"):
            plan += [("ours", "trusted", case, 1800.0, 1800, False, "assembled", "exact", None),
                     ("ours", "trusted", case, 1800.0, 900, False, "assembled", "exact", None),
                     ("ours, from N = 900", "trusted", case, 1800.0, 1800, False, "assembled", "exact", 900)]
    if args.only:
        plan = [p for p in plan if args.only in f"{p[0]} {p[1]} {p[2]} {p[3]:g}"]
    print(f"model {model.name} ({model.nx} states), dataset {ds.name}, load {os.getloadavg()[0]:.2f} at start")
    # compile (or load from the cache) before anything is timed
    c0 = time.perf_counter()
    warm = OCP(model, horizon=1.0, intervals=1, cost=cost, bounds=boxes["trusted"],
               substep_points=operating_points(model, cases["hot"].x0(model), cases["hot"].disturbances(model, 1.0, 1)[0],
                                               boxes["trusted"]), jit=True)
    print(f"compile / cache: {time.perf_counter() - c0:.1f} s: {warm.compile_report.reason if warm.compile_report else '-'}")
    head = f"{'formulation':<26} {'box':<8} {'case':<5} {'T':>6} {'N':>5} {'M':>3} {'status':<28} {'iter':>5} {'wall s':>8} {'CPU s':>8} {'objective':>12}"
    print(head)
    print("-" * len(head))
    solved = {}
    for name, box, case, T, N, thesis, der, hess, src in plan:
        cap = args.wall_cap if hess != "exact" else None
        ocp, r, wall, cpu = solve(model, cases[case], boxes[box], cost, T, N, thesis=thesis, derivatives=der, hessian=hess,
                                  source=solved.get((box, case, T, src)) if src else None, wall_cap=cap)
        if r.status == "Solve_Succeeded":
            solved[(box, case, T, N)] = r
        print(f"{name:<26} {box:<8} {case:<5} {T:>6g} {N:>5} {ocp.M:>3} {r.status:<28} {r.iterations:>5} {wall:>8.1f} {cpu:>8.1f} "
              f"{r.objective:>12.5g}", flush=True)
    print(f"load {os.getloadavg()[0]:.2f} at the end (2 cores); wall includes building the NLP, CPU is this process's")


if __name__ == "__main__":
    main()
