"""The two-step grey-box identification against one joint output-error fit from the same start.

On one dyno campaign (default: the shipped ``dyno``, rig effects and 0.2 K noise on), side by side:

* ``two-step``: ``recipes/dyno-greybox-quick.toml`` (the paper's two steps and the loop fit);
* ``two-step + refinement``: ``recipes/dyno-greybox.toml`` (the same, then every parameter
  refined jointly on simulation error from the two-step estimates);
* ``joint output error``: every parameter fitted at once on simulation error
  (:func:`tmscal.identify.estimate.estimate`, the refinement's segments and settings) from the
  recipe's starting values, the flows per speed and the fluids' properties as the two-step run has them.

Each row: CPU and wall time, the validation RMSE of the engine outlets (the whole plant in free
run on the validation campaign), the worst parameter error against the plant's true values, and
the fit's status. Run: ``python benchmarks/bench_greybox.py [--dataset NAME --store DIR]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from tmscal.data import store
from tmscal.identify.estimate import Case, estimate
from tmscal.identify.greybox import pipeline as P
from tmscal.identify.greybox.runner import pooled_rmse
from tmscal.paths import repo_root
from tmscal.plants import dyno as D
from tmscal.recipes import load_recipe


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - w0


def _worst(params: dict, true: dict) -> float:
    errs = [abs(v / true[k] - 1) for k, v in params.items() if k in true and k not in P.FIXED and true[k]]
    return 100 * max(errs)


def joint_output_error(recipe, store_dir):
    """Every free parameter at once on simulation error, from the recipe's starting values."""
    ds = store.load(recipe.dataset, store_dir)
    frame = lambda i: ds.table.iloc[ds.case_slices()[i]]  # noqa: E731
    cp = recipe.campaigns
    ident = P._frames(ds, cp.attribute, cp.steady + cp.transient)
    N = np.concatenate([frame(i)["N"].to_numpy() for i in ident])
    start = {**P._start_params(recipe), **P.heat_capacities(recipe)}
    for l in ("c", "o"):
        W = np.concatenate([frame(i)[f"W_{l}"].to_numpy() for i in ident])
        start[f"k_W_{l}"] = float(N @ W / (N @ N))
    spec = recipe.refine
    free = P.free_parameters(start, spec.parameters)
    model = P.reduced_model(start, free)
    cases = []
    for i in P._frames(ds, cp.attribute, spec.campaigns):
        fr = frame(i)
        u, d = P._measured_inputs(fr)
        cases.append(Case(fr["t"].to_numpy(), P._quasi_steady_states(start, fr), u, d, str(i),
                          y=np.column_stack([fr[o].to_numpy() for o in spec.outputs])))
    lower = np.where([k.startswith("a") for k in free], -np.inf, 0.0)
    res = estimate(model, np.array([start[k] for k in free]), cases, (lower, np.inf),
                   outputs=[model.output_names.index(o) for o in spec.outputs],
                   free_x0=["T_eng1", "T_eng2", "T_coil_c", "T_coil_o"], segment_samples=int(spec.segment_s / ds.dt) + 1,
                   n_segments=spec.n_segments, seed=recipe.seed, max_iter=spec.max_iter, ridge=spec.ridge,
                   substeps=D.SUBSTEPS, what="joint output error")
    params = {**start, **dict(zip(free, res.p))}
    m = D.greybox_model({k: v for k, v in params.items() if k in D.PARAMS})
    runs = [P._validate(m, frame(i), str(i)) for i in P._frames(ds, cp.attribute, cp.validation)]
    return params, runs, res.status


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dataset", default="dyno")
    ap.add_argument("--store", default=None)
    args = ap.parse_args(argv)
    rows = []
    for label, stem in (("two-step", "dyno-greybox-quick"), ("two-step + refinement", "dyno-greybox")):
        recipe = load_recipe(repo_root() / "recipes" / f"{stem}.toml", "identify", dataset=args.dataset)
        res, cpu, wall = _timed(lambda r=recipe: P.identify(r, store_dir=args.store))
        rows.append((label, cpu, wall, pooled_rmse(res, "T_eng_out_c"), pooled_rmse(res, "T_eng_out_o"),
                     _worst(res.params, res.true or {}), "ok" if not any(w[0].endswith("_failed") for w in res.warnings) else "step failed"))
    recipe = load_recipe(repo_root() / "recipes" / "dyno-greybox.toml", "identify", dataset=args.dataset)
    (params, runs, status), cpu, wall = _timed(lambda: joint_output_error(recipe, args.store))
    true = {k: v["value"] for k, v in store.load(args.dataset, args.store).provenance["plant_params"].items()}

    def pooled(ch):
        if any(r.status != "ok" for r in runs):
            return None
        e = np.concatenate([r.simulated[ch] - r.measured[ch] for r in runs])
        return float(np.sqrt(np.mean(e**2)))

    rows.append(("joint output error from the start", cpu, wall, pooled("T_eng_out_c"), pooled("T_eng_out_o"),
                 _worst(params, true), status))
    with open("/proc/loadavg") as fh:
        load = fh.read().split()[:3]
    print(f"dataset {args.dataset}; load average {' '.join(load)}")
    print(f"{'method':36s} {'CPU s':>7s} {'wall s':>7s} {'coolant K':>10s} {'oil K':>7s} {'worst param %':>14s}  status")
    fmt = lambda v, w, p: f"{v:{w}.{p}f}" if v is not None else f"{'diverged':>{w}s}"  # noqa: E731
    for label, cpu, wall, c, o, worst, st in rows:
        print(f"{label:36s} {cpu:7.1f} {wall:7.1f} {fmt(c, 10, 3)} {fmt(o, 7, 3)} {worst:14.1f}  {st}")


if __name__ == "__main__":
    main()
