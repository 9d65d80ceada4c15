"""STLSQ speed and memory: pysindy's ``STLSQ`` against tmscal's streamed Gram (``fit_gram``).

The problem is the issue's: 18 states + 6 inputs, a degree-2 polynomial library (325 terms).
Data are a known sparse system: inputs ``z`` standard normal (well-conditioned library: the
normalised Gram's condition number is about 10), derivatives ``x_dot = Θ(z) Ξᵀ + noise`` with
``Ξ`` 18 × 325 holding 4 terms per state (a decay ``-x_i`` and three others, |ξ| in [0.2, 2]),
noise standard deviation 0.05. λ = 0.05·√N (normalised units: a coefficient times its term's
rms below 0.05 is cut), and the same ridge α on both sides: ``--alpha``, default 0.05 (pysindy's
``STLSQ`` default), printed in the header. At α = 0.05 the ridge steps also keep the constant
term of two states (it correlates with the squares, E[z²] = 1; unbiased to about 1e-4), so
``truth support`` reads False on both sides alike; ``--alpha 1e-5`` recovers exactly Ξ's support.

pysindy: ``SINDy(PolynomialLibrary(2), STLSQ(threshold=λ, alpha=α, normalize_columns=True))``
fitted on ``x``, ``u`` and the given ``x_dot``. Ours: :func:`tmscal.identify.sindy.gram.gram_from_library`
(Θ built and summed 32768 rows at a time, never held) and :func:`tmscal.identify.sindy.gram.fit_gram`.
Both sides start from the same prebuilt arrays ``z`` and ``x_dot`` (made before the clock starts,
identical in every process); both times include building the library terms (ours: the chunked
Gram accumulation, reported apart as ``gram s``, then ``fit s`` for the STLSQ iterations and
unbiasing), as wall time and as the process's CPU time (user + system, all threads), which a
shared machine disturbs less. Each fit runs in its own subprocess, whose peak resident memory
(``ru_maxrss``, data included) is reported, with the memory held before the fit beside it, and
the 1-minute load average when it started: on a shared machine, a load above the cores makes
multithreaded BLAS stall (ours, nearly all BLAS, the more), so read a run's figures with its
load. ``--threads N`` sets the BLAS threads of both sides' workers (default: the libraries' own,
all cores).

Run: ``python benchmarks/bench_stlsq.py`` (about 3 minutes on 2 idle cores, up to 5 GB for
pysindy at 0.3 M rows); ``--quick`` for a small smoke run.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

N_STATES, N_INPUTS = 18, 6
N_TERMS = 1 + 24 + 24 * 25 // 2  # 325
SEED = 2024
GEN_CHUNK = 50_000
NOISE = 0.05
LAMBDA_PER_SQRT_N = 0.05
ALPHA = 0.05
"""Default ridge α of both sides, pysindy ``STLSQ``'s own default."""
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def true_coefficients() -> np.ndarray:
    """Ξ, shape (18, 325): per state a decay ``-x_i`` and three random other terms."""
    rng = np.random.default_rng(SEED)
    coef = np.zeros((N_STATES, N_TERMS))
    for i in range(N_STATES):
        coef[i, 1 + i] = -rng.uniform(0.5, 1.5)
        others = rng.choice(np.setdiff1d(np.arange(N_TERMS), [1 + i]), 3, replace=False)
        coef[i, others] = rng.choice([-1.0, 1.0], 3) * rng.uniform(0.2, 2.0, 3)
    return coef


def make_data(n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """``z`` (n_rows, 24) and ``x_dot`` (n_rows, 18), the same rows in every process."""
    from tmscal.identify.sindy.gram import polynomial_terms

    coef = true_coefficients()
    z = np.empty((n_rows, N_STATES + N_INPUTS))
    x_dot = np.empty((n_rows, N_STATES))
    for k, start in enumerate(range(0, n_rows, GEN_CHUNK)):
        rng = np.random.default_rng([SEED, k])
        m = min(GEN_CHUNK, n_rows - start)
        zc = rng.normal(size=(m, N_STATES + N_INPUTS))
        z[start : start + m] = zc
        x_dot[start : start + m] = polynomial_terms(zc) @ coef.T + NOISE * rng.normal(size=(m, N_STATES))
    return z, x_dot


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2**20


def cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def worker(kind: str, n_rows: int, alpha: float, out: Path) -> None:
    """Fit once and save the coefficients, wall time and memory to ``out`` (.npz)."""
    import pysindy as ps

    from tmscal.identify.sindy.gram import fit_gram, gram_from_library

    z, x_dot = make_data(n_rows)
    threshold = LAMBDA_PER_SQRT_N * np.sqrt(n_rows)
    before_mb = rss_mb()
    info = {"load": os.getloadavg()[0]}
    cpu0 = cpu_s()
    t0 = time.perf_counter()
    if kind == "pysindy":
        model = ps.SINDy(
            feature_library=ps.PolynomialLibrary(degree=2),
            optimizer=ps.STLSQ(threshold=threshold, alpha=alpha, normalize_columns=True),
        )
        model.fit(z[:, :N_STATES], t=1.0, x_dot=x_dot, u=z[:, N_STATES:])
        coef = model.coefficients()
        info["iterations"] = len(model.optimizer.history_) - 1
    else:
        gram = gram_from_library(ps.PolynomialLibrary(degree=2), z, x_dot)
        t_gram = time.perf_counter() - t0
        fit = fit_gram(gram.G, gram.b, gram.n_samples, threshold, alpha)
        coef = fit.coef
        info.update(iterations=fit.iterations, status=fit.status, gram_s=t_gram, max_condition=fit.max_condition)
    wall = time.perf_counter() - t0
    info["cpu_s"] = cpu_s() - cpu0
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    np.savez(out, coef=coef, info=json.dumps({**info, "wall_s": wall, "peak_mb": peak_mb, "before_mb": before_mb}))


def run(kind: str, n_rows: int, alpha: float, threads: int | None, tmp: Path) -> tuple[np.ndarray, dict]:
    out = tmp / f"{kind}-{n_rows}.npz"
    env = dict(os.environ)
    if threads is not None:
        env.update({name: str(threads) for name in THREAD_VARS})
    subprocess.run(
        [sys.executable, __file__, "--worker", kind, "--rows", str(n_rows), "--alpha", repr(alpha), "--out", str(out)],
        check=True,
        env=env,
    )
    with np.load(out) as f:
        return f["coef"], json.loads(str(f["info"]))


def compare(coef: np.ndarray, ref: np.ndarray) -> tuple[bool, float]:
    """Same support, and the largest relative difference over the support."""
    same = bool(np.array_equal(coef != 0, ref != 0))
    on = ref != 0
    return same, float(np.max(np.abs(coef[on] - ref[on]) / np.abs(ref[on]))) if on.any() else 0.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--worker", choices=["pysindy", "ours"])
    parser.add_argument("--rows", type=int)
    parser.add_argument("--out", type=Path)
    parser.add_argument("--quick", action="store_true", help="small sizes, a smoke run")
    parser.add_argument("--alpha", type=float, default=ALPHA, help=f"ridge alpha of both sides (default {ALPHA})")
    parser.add_argument("--threads", type=int, help="BLAS threads of both sides (default: the libraries' own)")
    args = parser.parse_args()
    if args.worker:
        worker(args.worker, args.rows, args.alpha, args.out)
        return

    if args.quick:
        peer_rows, own_rows = [20_000], [20_000, 50_000]
    else:
        peer_rows, own_rows = [100_000, 300_000], [100_000, 300_000, 1_300_000]
    truth = true_coefficients()
    print(
        f"STLSQ, {N_STATES} states + {N_INPUTS} inputs, degree-2 library ({N_TERMS} terms), "
        f"lambda = {LAMBDA_PER_SQRT_N}*sqrt(N), alpha = {args.alpha} (both sides), noise {NOISE}, "
        f"BLAS threads {args.threads or 'default'} on {os.cpu_count()} cores"
    )
    header = (
        f"{'rows':>9} | {'pysindy s':>9} {'cpu s':>7} {'peak MB':>8} {'load':>4} | "
        f"{'ours s':>7} {'gram s':>7} {'fit s':>6} {'cpu s':>6} {'peak MB':>8} {'pre-fit MB':>10} {'load':>4} | "
        f"{'speed-up':>8} {'(cpu)':>7} | {'same support':>12} {'max rel diff':>12} | {'truth support':>13} {'cond':>5}"
    )
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory() as tmp:
        for n in own_rows:
            ours, oi = run("ours", n, args.alpha, args.threads, Path(tmp))
            truth_ok = bool(np.array_equal(ours != 0, truth != 0))
            if n in peer_rows:
                ref, pi = run("pysindy", n, args.alpha, args.threads, Path(tmp))
                same, diff = compare(ours, ref)
                peer = f"{pi['wall_s']:9.2f} {pi['cpu_s']:7.2f} {pi['peak_mb']:8.0f} {pi['load']:4.1f}"
                speed = f"{pi['wall_s'] / oi['wall_s']:7.1f}x {pi['cpu_s'] / oi['cpu_s']:6.1f}x"
                vs = f"{speed} | {str(same):>12} {diff:12.1e}"
            else:
                peer = f"{'-':>9} {'-':>7} {'-':>8} {'-':>4}"
                vs = f"{'-':>8} {'-':>7} | {'-':>12} {'-':>12}"
            print(
                f"{n:9d} | {peer} | {oi['wall_s']:7.2f} {oi['gram_s']:7.2f} {oi['wall_s'] - oi['gram_s']:6.3f} "
                f"{oi['cpu_s']:6.2f} {oi['peak_mb']:8.0f} {oi['before_mb']:10.0f} {oi['load']:4.1f} | "
                f"{vs} | {str(truth_ok):>13} {oi['max_condition']:5.1f}",
                flush=True,
            )
    print(
        "cpu s: the worker's CPU time (user + system, all threads) over the fit; peak MB: its peak resident memory, "
        "data included; pre-fit MB: resident before the fit; load: 1-minute load average as the fit began."
    )


if __name__ == "__main__":
    main()
