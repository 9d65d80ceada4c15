"""tmscal's NMPC and Δu-MPC beside do-mpc on the same model, horizon, weights and closed loop.

    python benchmarks/bench_mpc.py [--steps 300] [--horizon 120] [--mpc-horizon 50] [--control-horizon 15]
                                   [--run reports/bev-sindy/latest] [--configuration chiller]

One run prints one table. The prediction model is the bev-sindy run's model of one configuration
(``tmscal identify recipes/bev-sindy.toml`` makes it) with the priced power outputs of
``recipes/bev-nmpc.toml``; the plant is the BEV plant in the hot case (35 degC, everything at
ambient, the WLTC). Every controller runs ``--steps`` samples of 1 s through the same closed loop
(tmscal.closedloop) with the same state estimate, and is scored by the same cost on the plant.

- NMPC: tmscal's (multiple shooting, RK4, assembled exact derivatives, compiled, warm start) and
  do-mpc's orthogonal-collocation MPC (Radau, degree 2: its default) of the same OCP: N intervals
  of 1 s, the stage cost, the terminal tail, the move penalty (do-mpc's ``rterm``) and the box.
  do-mpc's terminal cost sees only the last state, ours holds the last input over the tail: for
  do-mpc the tail is a stage cost on the last interval (a time-varying flag), ``terminal_s·ℓ`` at
  ``x_{N−1} + Φ·f(x_{N−1}, u_{N−1}, d)``, ``Φ = ∫_0^{Δt+τ/2} e^{Js} ds``: for a linear model the
  same midpoint as ours (``x_N`` is the exponential step from ``x_{N−1}``).
- MPC: tmscal's condensed Δu-QP (DAQP, OSQP and qpOASES) and do-mpc with the same linearised,
  ZOH-discretised model as a discrete model (an NLP that IPOPT solves), horizon N_p; do-mpc has no
  control horizon, so it optimises every move (its optimum is at least as good as ours).

Solve times are wall times per step (the whole controller step for tmscal: estimate, solve,
bookkeeping; ``make_step`` for do-mpc), median and 99th percentile; ``cost`` is the plant's.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from scipy.linalg import expm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _dompc import DoMPC  # noqa: E402
from tmscal.closedloop import run_closed_loop  # noqa: E402
from tmscal.control.mpc import MPC  # noqa: E402
from tmscal.control.nmpc import NMPC  # noqa: E402
from tmscal.control.objective import Objective  # noqa: E402
from tmscal.loop_recipe import ClosedLoopRecipe, build_cycle, build_modes, build_plant, initial_state  # noqa: E402
from tmscal.models.discretise import discretise  # noqa: E402
from tmscal.models.linearise import linearise  # noqa: E402


class BevDoMPC(DoMPC):
    """do-mpc's MPC of the NMPC's problem: collocation on the model, or a discrete linear model (``linear``)."""

    def __init__(self, objective, steps, modes, *, terminal_s, linear=None, **kw):
        super().__init__(objective, steps, modes, **kw)
        self.terminal_s, self.linear = terminal_s, linear

    def problem(self, do_mpc, obs):
        import casadi as ca

        mode, est = self.modes_[0], self.estimators_[0]
        m = mode.model
        model = do_mpc.model.Model("discrete" if self.linear is not None else "continuous", "SX")
        x = model.set_variable("_x", "x", shape=(m.nx, 1))
        u = model.set_variable("_u", "u", shape=(m.nu, 1))
        d = model.set_variable("_tvp", "d", shape=(m.nd, 1))
        r = model.set_variable("_tvp", "r", shape=(1, 1))
        last = model.set_variable("_tvp", "last", shape=(1, 1))  # 1 on the horizon's last interval: the tail
        p = ca.DM(m.p)
        xp = np.clip(est.x_, mode.x_lower, mode.x_upper)
        lin_c = linearise(m, xp, np.clip(est.u_of(self.u_last_), mode.u_lower, mode.u_upper), est.d_of(obs.d, obs.y))
        if self.linear is None:
            model.set_rhs("x", m.f(x, u, d, p))

            def out(xx):
                return m.h(xx, u, d, p)

            def rate():
                return m.f(x, u, d, p)
        else:
            lin = self.linear
            model.set_rhs("x", lin.x0 + lin.A @ (x - lin.x0) + lin.B @ (u - lin.u0) + lin.Bd @ (d - lin.d0) + lin.offset)

            def out(xx):
                return lin.y0 + lin.C @ (xx - lin.x0) + lin.D @ (u - lin.u0) + lin.Dd @ (d - lin.d0)

            def rate():
                return lin_c.f0 + lin_c.A @ (x - lin_c.x0) + lin_c.B @ (u - lin_c.u0) + lin_c.Bd @ (d - lin_c.d0)
        iy = {n: i for i, n in enumerate(m.output_names)}
        (name, w), = self.objective.track.items()

        def stage(y):
            return w * (y[iy[name]] - r) ** 2 + sum(e * y[iy[n]] for n, e in self.objective.energy.items())

        model.setup()  # expressions of the variables built before it do not survive it
        tail = 0
        if self.terminal_s > 0:
            nx = m.nx
            phi = expm(np.block([[lin_c.A, np.eye(nx)], [np.zeros((nx, 2 * nx))]]) * (self.dt_ + 0.5 * self.terminal_s))[:nx, nx:]
            tail = last * self.terminal_s * stage(out(x + ca.DM(phi) @ rate()))
        self.preview_ = (est.d_of(obs.d_preview, obs.y), obs.r_preview[:, self.r_index_[0]])  # do-mpc calls tvp_fun at set-up
        # do-mpc sums lterm over the horizon without the step (t_step = 1 s here, as ours integrates h·ℓ)
        return model, self.dt_ * stage(out(x)) + tail, ca.SX(0)

    def fill(self, tvp, k):
        dd, rr = self.preview_
        tvp["_tvp", k, "d"] = dd[min(k, len(dd) - 1)]
        tvp["_tvp", k, "r"] = rr[min(k, len(rr) - 1)]
        tvp["_tvp", k, "last"] = 1.0 if k == self.horizon_steps - 1 else 0.0

    def solve(self, index, x0, d, r, u_prev, k):
        self.preview_ = (d, r[:, self.r_index_[0]])
        return self.make_step(x0)


def run(ctrl, plant, cycle, x0, u0, noise, objective) -> dict:
    res = run_closed_loop(plant, ctrl, cycle, x0, u0, noise_std=noise, seed=1)
    Y = np.array([plant.output(x, u, d) for x, u, d in zip(res.x, res.u, res.d)])
    y = dict(zip(plant.output_names, Y.T))
    parts = objective.parts(y, dict(zip(cycle.reference_names, res.r.T)), cycle.dt)
    ms = res.controller_s * 1e3
    return {"cost": parts["tracking"] + parts["energy"], "median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)),
            "statuses": dict(res.tally.counts), "fallback": int(res.fallback.sum()), "setup": res.setup_s,
            "qp": (res.controller_info.get("qp_ms_median"), res.controller_info.get("qp_ms_p99"))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--horizon", type=int, default=120, help="NMPC intervals of 1 s")
    ap.add_argument("--mpc-horizon", type=int, default=50)
    ap.add_argument("--control-horizon", type=int, default=15)
    ap.add_argument("--run", default=str(ROOT / "reports" / "bev-sindy" / "latest"))
    ap.add_argument("--configuration", default="chiller")
    ap.add_argument("--skip-do-mpc-nmpc", action="store_true", help="do-mpc's NMPC takes the longest")
    args = ap.parse_args()

    recipe_data = tomllib.loads((ROOT / "recipes" / "bev-nmpc.toml").read_text())
    recipe_data["model"]["run"] = args.run
    recipe_data["model"]["configuration"] = args.configuration
    recipe_data["cycle"]["duration_s"] = args.steps
    recipe = ClosedLoopRecipe.model_validate(recipe_data)
    plant = build_plant(recipe.plant)
    cycle = build_cycle(recipe, "hot", plant)
    x0, u0 = initial_state(recipe, "hot", plant.model, cycle.d[0])
    cycle.t, cycle.d, cycle.r = cycle.t[: args.steps], cycle.d[: args.steps], cycle.r[: args.steps]
    objective = Objective(dict(recipe.cost.track), dict(recipe.cost.energy))
    spec = recipe.controllers["nmpc"]
    modes = build_modes(recipe.model, plant.model).modes
    noise = np.array([recipe.noise.get(n, 0.0) for n in plant.model.output_names])
    est = dict(estimator=spec.get("estimator", "measured"), estimator_options=spec.get("ekf"))
    tail, move = float(spec.get("terminal_s", 0.0)), float(spec.get("move_weight", 1.0))
    print(f"bench_mpc: {args.steps} samples of the hot case on the {args.configuration} model of {args.run}; "
          f"load {os.getloadavg()[0]:.2f} {os.getloadavg()[1]:.2f}", flush=True)
    rows = []

    def add(label, ctrl):
        t0 = time.perf_counter()
        r = run(ctrl, plant.model, cycle, x0, u0, noise, objective)
        rows.append((label, r, time.perf_counter() - t0))
        qp = "" if r["qp"][0] is None else f"  QP median {r['qp'][0]:.3f} ms, p99 {r['qp'][1]:.3f} ms"
        print(f"  {label:34s} step median {r['median']:8.2f} ms  p99 {r['p99']:8.2f} ms  cost {r['cost']:10.1f}  "
              f"{r['statuses']}  fallbacks {r['fallback']}{qp}  (setup {r['setup']:.1f} s)", flush=True)

    N = args.horizon
    add(f"tmscal nmpc N={N}", NMPC(objective, N, N, modes, move_weight=move, terminal_s=tail, **est))
    if not args.skip_do_mpc_nmpc:
        add(f"do-mpc collocation N={N}", BevDoMPC(objective, N, modes, terminal_s=tail, move_weight=move, **est))
    Np, Nc = args.mpc_horizon, args.control_horizon
    for solver in ("daqp", "osqp", "qpoases"):
        add(f"tmscal mpc {solver} Np={Np} Nc={Nc}", MPC(objective, Np, Nc, modes, move_weight=move, terminal_s=tail,
                                                        qp_solver=solver, **est))
    mode = modes[0]
    lin = discretise(linearise(mode.model, np.clip(np.r_[np.full(8, 35.0), u0], mode.x_lower, mode.x_upper),
                               np.clip(u0, mode.u_lower, mode.u_upper), cycle.d[0]), 1.0)
    add(f"do-mpc linear Np={Np}", BevDoMPC(objective, Np, modes, terminal_s=tail, move_weight=move, linear=lin, **est))

    print("\nsummary (speed-up = do-mpc's median step / ours; cost ratio = ours / do-mpc's)")
    by = {label: r for label, r, _ in rows}
    ours_n, ours_m = by[f"tmscal nmpc N={N}"], by[f"tmscal mpc daqp Np={Np} Nc={Nc}"]
    if not args.skip_do_mpc_nmpc:
        theirs = by[f"do-mpc collocation N={N}"]
        print(f"  NMPC: {theirs['median'] / ours_n['median']:.1f}x faster (median), cost ratio {ours_n['cost'] / theirs['cost']:.4f}")
    theirs = by[f"do-mpc linear Np={Np}"]
    print(f"  MPC:  {theirs['median'] / ours_m['median']:.1f}x faster (median step), cost ratio {ours_m['cost'] / theirs['cost']:.4f}; "
          f"QP median {ours_m['qp'][0]:.3f} ms, p99 {ours_m['qp'][1]:.3f} ms")


if __name__ == "__main__":
    main()
