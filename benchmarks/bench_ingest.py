"""Ingest at thesis scale: 1.3 M rows x 50 channels, 700 cases by a case column, one CSV.

Peer: a bare ``pandas.read_csv(engine="pyarrow")`` + ``DataFrame.to_parquet`` of the same
file (no mapping, units, validation, case split, gap filling, hashing or report). Ours: the
whole ``tmscal ingest SRC --dataset NAME --case-column case`` command, report included.
Each measurement runs in its own process, its libraries imported before the clock starts;
peak memory is that process's peak RSS (``VmHWM``, imports included), compared
with the size of the dataset's table in memory.

Targets (issue 2): wall time <= 1.5 x the peer's; peak memory <= 3 x the table's size.
Run: ``python benchmarks/bench_ingest.py`` (``--cases 70`` for a quick, smaller run).
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

N_CHANNELS = 50
SAMPLES_PER_CASE = 1860  # 700 cases x 1860 = 1.302 M rows
UNITS = ["degC", "K", "kW", "W", "rpm", "l/min", "l/s", "kPa", "bar", "%"]
TARGET_WALL, TARGET_MEMORY = 1.5, 3.0


def generate(path: Path, n_cases: int, seed: int = 0) -> None:
    """A CSV as a bench system exports it: case, t, 50 channels in mixed units, a few short gaps."""
    import pyarrow as pa
    import pyarrow.csv as pacsv

    rng = np.random.default_rng(seed)
    n = n_cases * SAMPLES_PER_CASE
    cols = {
        "case": np.repeat(np.arange(1, n_cases + 1), SAMPLES_PER_CASE),
        "t": np.tile(np.arange(SAMPLES_PER_CASE, dtype=float), n_cases),
    }
    for j in range(N_CHANNELS):
        x = np.round(np.cumsum(rng.normal(0.0, 0.1, n)) + 50.0, 3)
        gaps = rng.choice(n - 3, size=n // 20_000, replace=False)
        x[gaps] = np.nan  # one missing sample per 20 000: filled, and counted in the provenance
        cols[f"ch{j:02d} [{UNITS[j % len(UNITS)]}]"] = x
    pacsv.write_csv(pa.table(cols), path)


def _peak_mib() -> float:
    """This process's peak RSS (VmHWM: unlike ``ru_maxrss`` it does not carry the parent's over ``exec``)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(kind: str, csv: str, out: str) -> None:
    """In a fresh process: run one side, print JSON with its wall time and peak RSS."""
    if kind == "pandas":
        import pandas as pd

        baseline = _peak_mib()
        t0 = time.perf_counter()
        pd.read_csv(csv, engine="pyarrow").to_parquet(Path(out) / "bare.parquet")
    else:
        from tmscal.cli.main import _register, run

        _register()  # import the command modules now: imports are outside the timing on both sides
        baseline = _peak_mib()
        t0 = time.perf_counter()
        code = run(["ingest", csv, "--dataset", "bench", "--case-column", "case", "--store", str(Path(out) / "store"),
                    "--out", str(Path(out) / "reports"), "--quiet"])
        if code != 0:
            raise SystemExit(f"tmscal ingest failed with exit code {code}")
    wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "peak_mib": _peak_mib(), "baseline_mib": baseline}))


def _child(kind: str, csv: Path, out: Path) -> dict:
    proc = subprocess.run([sys.executable, __file__, "--measure", kind, str(csv), str(out)], capture_output=True,
                          text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"{kind} measurement failed:\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=700)
    parser.add_argument("--repeat", type=int, default=1, help="best wall time of this many runs of each side")
    parser.add_argument("--measure", nargs=3, metavar=("KIND", "CSV", "OUT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.measure:
        measure(*args.measure)
        return

    work = Path(tempfile.mkdtemp(prefix="tmscal-bench-ingest-"))
    try:
        csv = work / "thesis.csv"
        t0 = time.perf_counter()
        generate(csv, args.cases)
        print(f"generated {csv.stat().st_size / 2**20:.0f} MiB CSV: {args.cases * SAMPLES_PER_CASE:,} rows x "
              f"{N_CHANNELS} channels, {args.cases} cases ({time.perf_counter() - t0:.1f} s)")
        results = {}
        for kind in ("pandas", "tmscal"):
            runs = []
            for _ in range(args.repeat):
                shutil.rmtree(work / "store", ignore_errors=True)
                runs.append(_child(kind, csv, work))
            results[kind] = {"wall_s": min(r["wall_s"] for r in runs), "peak_mib": max(r["peak_mib"] for r in runs),
                             "baseline_mib": runs[0]["baseline_mib"]}

        from tmscal.data import store

        ds = store.load("bench", work / "store")
        table_mib = ds.table.memory_usage(deep=True).sum() / 2**20
        filled = sum(g["samples"] for g in ds.provenance["gaps_filled"].values())
        print(f"dataset table in memory: {table_mib:.0f} MiB ({len(ds.table):,} rows x {ds.table.shape[1]} columns; "
              f"{ds.n_cases} cases; {filled} missing samples filled)")
        print(f"{'':34}{'wall (s)':>10}{'peak RSS (MiB)':>16}{'peak / table':>14}{'imports (MiB)':>15}")
        for kind, label in (("pandas", "pandas read_csv(pyarrow)+to_parquet"), ("tmscal", "tmscal ingest (whole command)")):
            r = results[kind]
            print(f"{label:34}{r['wall_s']:>10.2f}{r['peak_mib']:>16.0f}{r['peak_mib'] / table_mib:>14.2f}"
                  f"{r['baseline_mib']:>15.0f}")
        wall = results["tmscal"]["wall_s"] / results["pandas"]["wall_s"]
        memory = results["tmscal"]["peak_mib"] / table_mib
        print(f"wall: tmscal / pandas = {wall:.2f} (target <= {TARGET_WALL}) {'ok' if wall <= TARGET_WALL else 'MISSED'}")
        print(f"memory: tmscal peak / table = {memory:.2f} (target <= {TARGET_MEMORY}) "
              f"{'ok' if memory <= TARGET_MEMORY else 'MISSED'}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
