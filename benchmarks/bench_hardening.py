"""Ingest of a 2 GB file whose first 1.5 MB are a valid CSV: memory stays bounded (issue 11).

The file: a valid head (t and 20 channels, 1.5 MB), then about 2 GB that is not a log, in two
variants: ``one-line`` (2 GB of digits without a line break: one field far larger than any
row) and ``junk-lines`` (2 GB of short lines of letters). ``tmscal ingest`` must refuse each
with exit 2 and a message naming the row, within a bounded peak memory (target ≤ 1 GB) or
within 5 s. Peer: ``pandas.read_csv`` (C engine, the default) of the same file, under an
address-space limit of 6 GiB so that it cannot take the shared machine down.
Each side runs in its own process; peak memory is that process's peak RSS (``VmHWM``,
imports included). The files are written to ``--dir`` (default: the system's temp directory)
and deleted afterwards.

Run: ``python benchmarks/bench_hardening.py`` (``--gb 0.2`` for a quick run).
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

HEAD_MB = 1.5
TARGET_PEAK_MIB = 1024
PEER_LIMIT_GIB = 6


def write_file(path: Path, variant: str, gb: float) -> None:
    rng = np.random.default_rng(0)
    header = "t," + ",".join(f"T_{j:02d} [degC]" for j in range(20)) + "\n"
    with open(path, "w") as fh:
        fh.write(header)
        row, written = 0, len(header)
        while written < HEAD_MB * 1e6:
            block = np.round(20 + rng.normal(0, 1, (2000, 20)), 3)
            text = "".join(f"{row + i}," + ",".join(map(str, r)) + "\n" for i, r in enumerate(block))
            fh.write(text)
            row, written = row + len(block), written + len(text)
        chunk = ("9" * (1 << 24)) if variant == "one-line" else ("abc,def,ghi\n" * ((1 << 24) // 12))
        for _ in range(int(gb * 1e9 / len(chunk))):
            fh.write(chunk)


def _peak_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(kind: str, path: str, out: str) -> None:
    """In a fresh process: one side on ``path``; prints JSON with wall time, peak RSS and outcome."""
    if kind == "pandas":
        import pandas as pd

        limit = PEER_LIMIT_GIB << 30
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        t0 = time.perf_counter()
        try:
            df = pd.read_csv(path)
            outcome = f"read {len(df)} rows"
        except MemoryError:
            outcome = f"MemoryError at the {PEER_LIMIT_GIB} GiB limit"
        except Exception as exc:  # noqa: BLE001 - the peer's outcome, whatever it is
            outcome = f"{type(exc).__name__}: {str(exc)[:60]}"
    else:
        import contextlib
        import io

        from tmscal.cli.main import _register, run

        _register()
        t0 = time.perf_counter()
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = run(["ingest", path, "--dataset", "big", "--store", str(Path(out) / "store"),
                        "--out", str(Path(out) / "reports"), "--quiet"])
        outcome = f"exit {code}: {err.getvalue().strip()[:140]}"
        left = [str(p) for p in Path(out).rglob("*")]
        if left:
            outcome += f" (left {len(left)} files!)"
    print(json.dumps({"wall_s": time.perf_counter() - t0, "peak_mib": _peak_mib(), "outcome": outcome}))


def _side(kind: str, path: Path, out: Path) -> dict:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    proc = subprocess.run([sys.executable, __file__, "--measure", kind, str(path), str(out)], capture_output=True,
                          text=True, env=env)
    if proc.returncode != 0 or not proc.stdout.strip():
        return {"wall_s": float("nan"), "peak_mib": float("nan"), "outcome": f"crashed ({proc.returncode}): {proc.stderr[-200:]}"}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gb", type=float, default=2.0, help="size of the file after its valid head, in GB")
    ap.add_argument("--dir", default=tempfile.gettempdir(), help="where to write the file (deleted afterwards)")
    ap.add_argument("--no-peer", action="store_true", help="skip pandas")
    ap.add_argument("--measure", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.measure:
        measure(*args.measure)
        return
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else ["?"] * 3
    print(f"load average {' '.join(load)}; {os.cpu_count()} cores")
    rows = []
    for variant in ("one-line", "junk-lines"):
        with tempfile.TemporaryDirectory(dir=args.dir, prefix="tmscal-bench-") as tmp:
            path = Path(tmp) / f"{variant}.csv"
            t0 = time.perf_counter()
            write_file(path, variant, args.gb)
            size = path.stat().st_size
            print(f"{variant}: wrote {size / 1e9:.2f} GB ({time.perf_counter() - t0:.1f} s)", flush=True)
            sides = ([] if args.no_peer else ["pandas"]) + ["tmscal"]
            for kind in sides:
                out = Path(tmp) / f"out-{kind}"
                out.mkdir()
                rows.append((variant, kind, _side(kind, path, out)))
    print(f"\n{'file':12s} {'who':8s} {'wall (s)':>9s} {'peak RSS (MiB)':>15s}  outcome")
    for variant, kind, r in rows:
        print(f"{variant:12s} {kind:8s} {r['wall_s']:9.2f} {r['peak_mib']:15.0f}  {r['outcome']}")
    ours = [r for _, k, r in rows if k == "tmscal"]
    ok = all(r["peak_mib"] <= TARGET_PEAK_MIB or r["wall_s"] <= 5.0 for r in ours) and all(
        r["outcome"].startswith("exit 2") and "left" not in r["outcome"] for r in ours)
    print(f"target: tmscal peak <= {TARGET_PEAK_MIB} MiB (or a refusal within 5 s), exit 2, nothing left: "
          f"{'ok' if ok else 'MISSED'}")


if __name__ == "__main__":
    main()
