"""Dataset generation speed: ``make_bev`` at thesis scale (700 cases × 1800 s) on 2 cores.

Target (issue 4): 700 cases in ≤ 10 minutes with ``jobs=2``. Ours: fixed-step RK4, two
sub-steps per 1 s sample, one CasADi ``mapaccum`` per 200 samples, cases spread over joblib
processes (:class:`tmscal.parallel.Executor`). Peers, per case on one core, extrapolated to
700 cases on 2 cores: the same plant through CVODES (``simulate(method="cvodes")``, BDF) and
through scipy's ``solve_ivp`` (LSODA, restarted every sample for the zero-order hold, the
right-hand side evaluated through CasADi).

Run: ``python benchmarks/bench_bev_make.py [--cases 700] [--jobs 2] [--peer-cases 2]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from tmscal.models.simulate import simulate
from tmscal.plants import bev, make


def _case(i: int):
    plant, vehicle = make.plant_params(0, 0.0)
    cfg, amb = make.case_plan(i + 1, make.DEFAULT_AMBIENTS)[i]
    spec = make.CaseSpec(i, 0, cfg, amb, plant, vehicle)
    u, d, _, _ = make._inputs(spec, np.random.default_rng([0, 1, i]))
    return bev.bev_energy_model(plant), u, d, np.r_[np.full(8, amb), u[0], np.zeros(4)]


def peer_cvodes(i: int) -> float:
    model, u, d, x0 = _case(i)
    t0 = time.perf_counter()
    res = simulate(model, np.arange(u.shape[0], dtype=float), x0, u, d, method="cvodes")
    assert res.success
    return time.perf_counter() - t0


def peer_scipy(i: int) -> float:
    model, u, d, x0 = _case(i)
    t0 = time.perf_counter()
    x = x0.copy()
    for k in range(u.shape[0] - 1):
        sol = solve_ivp(lambda _t, z: model.rhs(z, u[k], d[k]), (0.0, 1.0), x, method="LSODA", rtol=1e-8, atol=1e-8)
        x = sol.y[:, -1]
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", type=int, default=700)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--peer-cases", type=int, default=2)
    args = ap.parse_args()

    t0 = time.perf_counter()
    ds = make.make_bev(cases=args.cases, seed=0, jobs=args.jobs)
    ours = time.perf_counter() - t0
    per_700 = ours * 700 / args.cases
    rows = [("tmscal make_bev, RK4 mapaccum", f"jobs={args.jobs}", args.cases, ours, per_700)]
    for label, fn in (("same plant, CVODES (BDF)", peer_cvodes), ("same plant, scipy solve_ivp LSODA", peer_scipy)):
        wall = sum(fn(i) for i in range(args.peer_cases))
        rows.append((label, "1 core, x0.5 for 2", args.peer_cases, wall, wall / args.peer_cases * 700 / 2))

    print(f"BEV dataset generation: {len(ds.table):,} rows × {len(ds.channels)} channels made, "
          f"max heat-balance residual {max(c['heat_balance']['residual_pct'] for c in ds.cases):.2g} %")
    print(f"{'method':<36} {'workers':<20} {'cases':>6} {'wall (s)':>10} {'700 cases (s)':>14}")
    for label, workers, n, wall, est in rows:
        print(f"{label:<36} {workers:<20} {n:>6} {wall:>10.1f} {est:>14.1f}")
    print(f"target: 700 cases in <= 600 s on 2 cores -> {'met' if per_700 <= 600 else 'MISSED'} ({per_700:.0f} s)")


if __name__ == "__main__":
    main()
