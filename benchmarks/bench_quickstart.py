"""``tmscal quickstart`` against its budget: the default tier within 3 minutes on 2 cores.

Runs ``tmscal quickstart --jobs 2 --quiet`` (``--full`` with ``--full``) in a fresh temporary
directory, as a new user would, and prints each step's wall time, the total against the
budget, the CPU time of the whole process tree and the machine's load average before and
after (other work on the machine inflates the wall times).

Run: ``python benchmarks/bench_quickstart.py [--full] [--jobs N]``.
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

BUDGET_S = 180.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    load_before = Path("/proc/loadavg").read_text().split()[:3]
    with tempfile.TemporaryDirectory() as tmp:
        env = {k: v for k, v in os.environ.items() if k != "TMSCAL_STORE"}
        cmd = [sys.executable, "-m", "tmscal", "quickstart", "--jobs", str(a.jobs), "--quiet"] + (["--full"] if a.full else [])
        t0 = time.perf_counter()
        done = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        usage = resource.getrusage(resource.RUSAGE_CHILDREN)
        rows = []
        for summary in sorted(Path(tmp, "reports").glob("*/latest/summary.json")):
            s = json.loads(summary.read_text())
            rows.append((summary.parent.parent.name, s["status"], s["wall_s"]))
    print(f"tmscal quickstart{' --full' if a.full else ''} --jobs {a.jobs}: exit {done.returncode}")
    print(f"{'run':<28} {'status':<18} {'wall s':>8}")
    for name, status, w in rows:
        print(f"{name:<28} {status:<18} {w:>8.1f}")
    print(f"{'total (wall, incl. start-up)':<47} {wall:>8.1f}   budget {BUDGET_S:.0f} s: {'met' if wall <= BUDGET_S else 'MISSED'}")
    print(f"CPU of the process tree: {usage.ru_utime + usage.ru_stime:.1f} s")
    print(f"load average before: {' '.join(load_before)}; after: {' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
    if done.returncode not in (0, 1):
        print(done.stderr[-3000:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
