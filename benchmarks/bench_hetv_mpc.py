"""The seed's MPC on the tracked vehicle: tmscal's condensed Δu-QP beside do-mpc on the same model and horizon.

    python benchmarks/bench_hetv_mpc.py [--steps 600] [--condition 45C] [--start 1700] [--skip-do-mpc]

One run prints one table. The recipe is ``recipes/hetv-mpc.toml``: the HETV plant, the prediction
model identified from step tests on it at the condition's operating point, the controller ``mpc``
(the seed's weighted errors, Np = 50, Nc = 15, Q = 10, R = 3 on normalised moves, soft limits).
Every controller runs ``--steps`` samples of 1 s of the drive cycle from ``--start`` s (the plant
first driven there by the baseline) through the same closed loop (tmscal.closedloop):

- ``tmscal mpc (recipe)``: as configured (DAQP, warm-started, offset-free);
- ``tmscal mpc, do-mpc's problem``: the problem do-mpc can state: every move free (N_c = N_p), the
  output limits and the offset-free estimate off; solved with DAQP, OSQP and qpOASES;
- ``do-mpc``: do-mpc's MPC of that same problem: the same sampled model (forward Euler, as the
  seed's) as a discrete do-mpc model, the same errors as its stage cost, ``rterm`` the move
  penalty on normalised inputs, the same input bounds and the same previewed disturbances; do-mpc
  solves it as an NLP with IPOPT (its only solver for a linear MPC).

Times are wall times per step: the QP alone for tmscal (``qp``) and the whole controller step
(estimate, prediction, QP, bookkeeping), ``make_step`` for do-mpc. The speed-up is do-mpc's median
step over ours; the first moves of the two on the same problem are compared on the same states.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _dompc import DoMPC  # noqa: E402
from tmscal.closedloop import Cycle, run_closed_loop  # noqa: E402
from tmscal.control import factory  # noqa: E402
from tmscal.control.mpc import MPC  # noqa: E402
from tmscal.control.objective import Objective  # noqa: E402
from tmscal.loop_recipe import ClosedLoopRecipe, build_cycle, build_modes, build_plant, initial_state  # noqa: E402
from tmscal.models.discretise import discretise  # noqa: E402
from tmscal.models.linearise import linearise  # noqa: E402


class HetvDoMPC(DoMPC):
    """do-mpc's linear MPC of the recipe's problem: the sampled model and the weighted errors as its stage cost."""

    def __init__(self, objective, steps, modes, *, errors, discretisation, **kw):
        super().__init__(objective, steps, modes, **kw)
        self.errors, self.discretisation = errors, discretisation

    def problem(self, do_mpc, obs):
        import casadi as ca

        mode, est = self.modes_[0], self.estimators_[0]
        m = mode.model
        lin = discretise(linearise(m, est.x_, est.u_of(self.u_last_), est.d_of(obs.d, obs.y)), self.dt_, self.discretisation)
        model = do_mpc.model.Model("discrete", "SX")
        x = model.set_variable("_x", "x", shape=(m.nx, 1))
        u = model.set_variable("_u", "u", shape=(m.nu, 1))
        d = model.set_variable("_tvp", "d", shape=(m.nd, 1))
        model.set_variable("_tvp", "on", shape=(len(self.errors), 1))  # 1 while an error is active (ours: _switch)
        DM = ca.DM
        model.set_rhs("x", DM(lin.x0) + DM(lin.A) @ (x - DM(lin.x0)) + DM(lin.B) @ (u - DM(lin.u0))
                      + DM(lin.Bd) @ (d - DM(lin.d0)) + DM(lin.offset))
        model.setup()
        # the cost over the model's own symbols after setup (do-mpc rebuilds them there)
        x, u, d, on = model.x["x"], model.u["u"], model.tvp["d"], model.tvp["on"]
        y = DM(lin.y0) + DM(lin.C) @ (x - DM(lin.x0)) + DM(lin.D) @ (u - DM(lin.u0)) + DM(lin.Dd) @ (d - DM(lin.d0))
        sig = self.signals_
        lo = np.array([sig.u_lower[sig.inputs.index(n)] for n in m.input_names])
        span = self.input_span(m)
        iy = {n: i for i, n in enumerate(m.output_names)}
        iu = {n: i for i, n in enumerate(m.input_names)}
        on_y, on_u = 0, 0
        self.lin_, self.iy_ = lin, iy
        for i, e in enumerate(self.errors):  # z = gain · (Σ c·y + Σ c·ũ − reference), ũ the normalised input
            z = sum(c * (y[iy[n]] if n in iy else (u[iu[n]] - lo[iu[n]]) / span[iu[n]]) for n, c in e.coefficients.items())
            term = on[i] * e.weight * (e.gain * (z - e.reference)) ** 2
            if any(n in iu for n in e.coefficients):
                on_u = on_u + term
            else:
                on_y = on_y + term
        self.preview_ = est.d_of(obs.d_preview, obs.y)
        self.on_ = np.ones(len(self.errors))
        # do-mpc's lterm of x_k, u_k sums k = 0..N−1 and mterm adds x_N: the outputs at steps 1..N and the
        # inputs u_0..u_{N−1} as ours (the output term at the state now is a constant: no move changes it)
        return model, self.dt_ * (on_y + on_u), self.dt_ * on_y

    def fill(self, tvp, k):
        tvp["_tvp", k, "d"] = self.preview_[min(k, len(self.preview_) - 1)]
        tvp["_tvp", k, "on"] = self.on_

    def solve(self, index, x0, d, r, u_prev, k):
        self.preview_ = d
        lin = self.lin_  # the errors' `active` as ours decides it: the model's output at the state now
        y = lin.y0 + lin.C @ (np.asarray(x0, float) - lin.x0) + lin.D @ (u_prev - lin.u0) + lin.Dd @ (d[0] - lin.d0)
        self.on_ = np.array([1.0 if e.active is None else float((y[self.iy_[e.active["output"]]] > e.active.get("above", e.active.get("below")))
                                                                == ("above" in e.active)) for e in self.errors])
        return self.make_step(x0)


class Shadow(MPC):
    """Our MPC solving, at every step of another controller's loop, the same problem on the same state."""

    def __init__(self, *args, leader=None, **kw):
        super().__init__(*args, **kw)
        self.leader, self.moves = leader, []

    def reset(self, model, dt, u0, signals):
        super().reset(model, dt, u0, signals)
        self.leader.reset(model, dt, u0, signals)

    def start(self, obs):
        super().start(obs)
        self.leader.start(obs)

    def step(self, obs):
        ours = super().step(obs)
        theirs = self.leader.step(obs)
        self.moves.append((ours.u, theirs.u))
        return theirs

    def applied(self, u, obs):
        super().applied(u, obs)
        self.leader.applied(u, obs)


def run(ctrl, plant, cycle, x0, u0) -> dict:
    res = run_closed_loop(plant, ctrl, cycle, x0, u0)
    ms = res.controller_s * 1e3
    info = res.controller_info
    Y = dict(zip(plant.output_names, np.array([plant.output(x, u, d) for x, u, d in zip(res.x, res.u, res.d)]).T))
    return {"median": float(np.median(ms)), "p99": float(np.percentile(ms, 99)), "statuses": dict(res.tally.counts),
            "qp": (info.get("qp_ms_median"), info.get("qp_ms_p99")), "setup": res.setup_s, "wall": res.wall_s,
            "max_T_high_in": float(Y["T_high_in"].max()), "range_T_high_out": float(np.ptp(Y["T_high_out"]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--condition", default="45C")
    ap.add_argument("--start", type=int, default=1700, help="s of the cycle the compared loops start at")
    ap.add_argument("--recipe", default=str(ROOT / "recipes" / "hetv-mpc.toml"))
    ap.add_argument("--skip-do-mpc", action="store_true")
    args = ap.parse_args()
    threadpool_limits(1, user_api="blas")  # as `tmscal validate` runs (tmscal.cli.common.blas_threads)

    recipe = ClosedLoopRecipe.model_validate(tomllib.loads(Path(args.recipe).read_text()))
    plant = build_plant(recipe.plant)
    cycle = build_cycle(recipe, args.condition, plant)
    x0, u0 = initial_state(recipe, args.condition, plant.model, cycle.d[0])
    spec = recipe.controller_spec("mpc")
    setup = build_modes(recipe.model, plant.model, cycle=cycle, x0=x0)
    objective = Objective(dict(recipe.cost.track), dict(recipe.cost.energy))
    # drive the plant to --start with the recipe's baseline, then compare there
    base = factory.build_controller("baseline", recipe.controller_spec("baseline"), objective, setup.modes)
    head = Cycle(cycle.name, cycle.t[: args.start + 1], cycle.d[: args.start + 1], cycle.r[: args.start + 1], cycle.reference_names)
    pre = run_closed_loop(plant.model, base, head, x0, u0)
    x_s, u_s = pre.x[-1], pre.u[-1]
    sl = slice(args.start, args.start + args.steps)
    part = Cycle(cycle.name, cycle.t[sl] - cycle.t[sl][0], cycle.d[sl], cycle.r[sl], cycle.reference_names)
    la = os.getloadavg()
    print(f"bench_hetv_mpc: {args.steps} samples of the {args.condition} cycle from {args.start} s, on the model "
          f"identified from step tests; load {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}", flush=True)
    rows = []

    def add(label, ctrl):
        r = run(ctrl, plant.model, part, x_s, u_s)
        rows.append((label, r))
        qp = "" if r["qp"][0] is None else f"  QP median {r['qp'][0]:.3f} ms p99 {r['qp'][1]:.3f} ms"
        print(f"  {label:44s} step median {r['median']:8.3f} ms  p99 {r['p99']:8.3f} ms{qp}  {r['statuses']}  "
              f"max T_high_in {r['max_T_high_in']:.1f}  (setup {r['setup']:.2f} s, loop {r['wall']:.1f} s)", flush=True)

    recipe_mpc = factory.build_controller("mpc", spec, objective, setup.modes)
    add(f"tmscal mpc (recipe) Np={spec.prediction_steps} Nc={spec.control_steps}", recipe_mpc)
    Np = spec.prediction_steps
    from tmscal.control.mpc import LinearError

    # a reference named by the error is the condition's (constant) reference: do-mpc's stage cost takes a number
    errors = [LinearError(**{**e.model_dump(), "reference": float(part.r[0, part.reference_names.index(e.reference)])
                             if isinstance(e.reference, str) else e.reference}) for e in spec.errors]
    same = dict(errors=errors, subsystems=[(s.errors, s.inputs) for s in spec.subsystems], move_weight=spec.move_weight,
                discretisation=spec.discretisation, rate_limits={}, limits={}, slack_weight=spec.slack_weight)
    for solver in ("daqp", "osqp", "qpoases"):
        add(f"tmscal mpc, do-mpc's problem Np=Nc={Np} {solver}", MPC(objective, Np, Np, setup.modes, qp_solver=solver, **same))
    if not args.skip_do_mpc:
        if spec.subsystems:
            print("  (do-mpc states the coupled problem: the subsystems' decoupling is not expressible there; "
                  "ours is compared without it)")
            same["subsystems"] = []
        leader = HetvDoMPC(objective, Np, setup.modes, errors=errors, move_weight=spec.move_weight,
                       discretisation=spec.discretisation)
        shadow = Shadow(objective, Np, Np, setup.modes, leader=leader, **same)
        t0 = time.perf_counter()
        res = run_closed_loop(plant.model, shadow, part, x_s, u_s)
        ms = np.array([r.wall_s for r in res.results]) * 1e3
        moves = np.array([[a - b for a, b in [m]] for m in shadow.moves]).reshape(len(shadow.moves), -1)
        span = plant.model.bounds("inputs")[1] - plant.model.bounds("inputs")[0]
        dev = np.abs(moves) / span
        ours_q = np.array(shadow.qp_s_) * 1e3
        print(f"  do-mpc (IPOPT) Np={Np}                            make_step median {np.median(ms):8.3f} ms  p99 "
              f"{np.percentile(ms, 99):8.3f} ms  {dict(res.tally.counts)}  ({time.perf_counter() - t0:.1f} s)")
        print(f"  ours on do-mpc's states: QP median {np.median(ours_q):.3f} ms; first moves differ by at most "
              f"{dev.max():.2e} of each input's range (median {np.median(dev):.1e})")
        ours = next(r for label, r in rows if label.startswith(f"tmscal mpc, do-mpc's problem Np=Nc={Np} daqp"))
        print(f"\nspeed-up (do-mpc's median make_step / ours): whole step {np.median(ms) / ours['median']:.0f}x, "
              f"QP alone {np.median(ms) / ours['qp'][0]:.0f}x")
    la = os.getloadavg()
    print(f"load at the end {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")


if __name__ == "__main__":
    main()
