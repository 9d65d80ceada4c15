"""GRNN σ selection against statsmodels' KernelReg on the HETV bench campaign, side by side.

The peer is the same estimator family: statsmodels ``KernelReg(reg_type="lc", bw="cv_ls")`` is
Nadaraya–Watson (local constant) with a Gaussian kernel and one bandwidth per input chosen by
least-squares leave-one-out cross-validation, i.e. the GRNN of eq. (S15) with per-dimension σ.
It fits ONE output per call (its bandwidths are per output); ours chooses one σ vector for all
five outputs at once (one kernel), and its per-output variant beside it. Both fit on the same
train + validation points of the shipped campaign and are scored on the same test points.

    python benchmarks/bench_grnn.py                  # the full peer (minutes), output Q_blk
    python benchmarks/bench_grnn.py --peer-points 300 # the peer on a random subset of the fit points (say so)
    python benchmarks/bench_grnn.py --seeds 0,1,2,3   # ours on several campaign seeds (the reviewer's check)
"""

from __future__ import annotations

import argparse
import warnings
import os
import time

import numpy as np

from tmscal.identify.grnn.estimator import GRNNRegressor
from tmscal.identify.splits import split_cases
from tmscal.plants import hetv_bench as HB
from tmscal.plants.hetv_make import bench_of, plant_params


def campaign(seed: int, perturb: float = 0.0):
    plant, _ = plant_params(seed, perturb)
    E, Q, Q_true, sigma = HB.campaign(seed, bench_of(plant))
    sp = split_cases([{}] * len(E), seed=0)
    return E, Q, np.r_[sp["train"], sp["validation"]], np.array(sp["test"])


def r2(y, p):
    return 1 - np.sum((y - p) ** 2, axis=0) / np.sum((y - y.mean(axis=0)) ** 2, axis=0)


def ours(E, Q, fit, test, per_output=False):
    t0, c0 = time.perf_counter(), time.process_time()
    m = GRNNRegressor(per_output=per_output).fit(E[fit], Q[fit])
    fit_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    P = m.predict(E[test])
    return (fit_s, cpu_s), r2(Q[test], P), np.sqrt(np.mean((P - Q[test]) ** 2, axis=0)), m


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="campaign seed of the side-by-side run")
    ap.add_argument("--output", default="Q_blk", choices=HB.OUTPUTS, help="the one output the peer fits")
    ap.add_argument("--peer-points", type=int, default=None, help="fit the peer on this many of the fit points only")
    ap.add_argument("--no-peer", action="store_true", help="ours only")
    ap.add_argument("--seeds", default="", help="comma-separated campaign seeds to run ours on as well")
    ap.add_argument("--perturb", type=float, default=0.0, help="map perturbation of the --seeds campaigns")
    args = ap.parse_args()
    load = os.getloadavg()
    print(f"load average before: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} (2 cores)")
    E, Q, fit, test = campaign(args.seed)
    j = HB.OUTPUTS.index(args.output)
    print(f"campaign seed {args.seed}: {len(fit)} fit points (train + validation), {len(test)} test points, 5 inputs")

    fit_s, r2s, rmse, m = ours(E, Q, fit, test)
    fit_po, r2_po, rmse_po, _ = ours(E, Q, fit, test, per_output=True)
    rows = [("tmscal GRNN, σ per dimension, 5 outputs (one kernel)", fit_s, r2s, rmse),
            ("tmscal GRNN, σ per dimension and per output, 5 outputs", fit_po, r2_po, rmse_po)]
    if not args.no_peer:
        from statsmodels.nonparametric.kernel_regression import KernelReg

        pfit = fit
        if args.peer_points:
            pfit = np.random.default_rng(0).choice(fit, size=args.peer_points, replace=False)
        warnings.filterwarnings("ignore", category=FutureWarning)  # statsmodels' own note on its random state
        t0, c0 = time.perf_counter(), time.process_time()
        kr = KernelReg(Q[pfit, j], E[pfit], var_type="c" * 5, reg_type="lc", bw="cv_ls")
        peer_fit_s = (time.perf_counter() - t0, time.process_time() - c0)
        pred, _ = kr.fit(E[test])
        pr2 = float(r2(Q[test, j], pred))
        prmse = float(np.sqrt(np.mean((pred - Q[test, j]) ** 2)))
        label = f"statsmodels KernelReg lc/cv_ls, {args.output} only" + (f" ({args.peer_points} fit points)" if args.peer_points else "")
        rows.append((label, peer_fit_s, None, None))
    print()
    print(f"{'method':62s} {'fit s':>9s} {'CPU s':>9s} {args.output + ' R2':>10s} {args.output + ' RMSE kW':>14s} "
          f"{'min R2 (5)':>11s} {'max RMSE (5)':>13s}")
    for label, (s, c), r, e in rows:
        if r is None:
            print(f"{label:62s} {s:9.2f} {c:9.2f} {pr2:10.4f} {prmse:14.3f} {'-':>11s} {'-':>13s}")
        else:
            print(f"{label:62s} {s:9.2f} {c:9.2f} {r[j]:10.4f} {e[j]:14.3f} {r.min():11.4f} {e.max():13.3f}")
    if not args.no_peer:
        for what, (w, c), r in (("one kernel", fit_s, r2s), ("a sigma vector per output", fit_po, r2_po)):
            print(f"\nspeed-up, ours (5 outputs, {what}) over the peer (1 output): {peer_fit_s[0] / w:.0f}x wall, "
                  f"{peer_fit_s[1] / c:.0f}x CPU; test R2 of {args.output}: ours {r[j]:.4f}, peer {pr2:.4f}; "
                  f"ours on all five {r.min():.4f} at worst")
        print(f"peer bandwidths (input units): {np.round(kr.bw, 4).tolist()}; ours σ (input units): "
              f"{np.round(m.sigma_raw()[0], 4).tolist()}")
    if args.seeds:
        print(f"\nours on other campaigns (perturb {args.perturb:g}): seed, fit s, test R2 per output, RMSE kW per output")
        worst_r2, worst_rmse = 1.0, 0.0
        for s in [int(x) for x in args.seeds.split(",")]:
            E, Q, fit, test = campaign(s, args.perturb)
            (fs, _), r, e, _ = ours(E, Q, fit, test)
            worst_r2, worst_rmse = min(worst_r2, r.min()), max(worst_rmse, e.max())
            print(f"  {s:4d} {fs:6.2f}  " + " ".join(f"{v:.4f}" for v in r) + "   " + " ".join(f"{v:.2f}" for v in e))
        print(f"  worst over seeds: R2 {worst_r2:.4f}, RMSE {worst_rmse:.2f} kW (targets >= 0.996, <= 2.92)")
    load = os.getloadavg()
    print(f"load average after: {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


if __name__ == "__main__":
    main()
