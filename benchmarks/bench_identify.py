"""End-to-end identification at thesis scale: ``tmscal identify recipes/bev-sindy.toml`` on 700 cases.

Target (issue 5): the shipped recipe on a 700-case dataset, end to end (filter, derivatives,
5-value λ sweep, refinement, free run of every validation and test case), in ≤ 10 minutes
on 2 cores with progress bars on each stage.

The benchmark makes, in a temporary store, a ``--cases N`` BEV dataset (seed 3) and the
matching 12-case ambients set (10 and 45 °C), then runs ``tmscal identify`` on them as a
subprocess with ``--jobs``, progress bars on (stderr captured to a log and printed; the
subprocess gets ``COLUMNS=160`` so rich does not cut the bar labels at 80 columns). The recipe is used as shipped except for two ``--set``: ``evaluate.datasets``
names the new ambients set, and ``acceptance`` is the recipe's own table with its
``extrapolation.<shipped ambients set>.`` keys renamed to that set (same rules and
thresholds; otherwise the rules name a metric the run does not produce).

Measured: wall time of the subprocess; peak memory two ways: the sum of RSS over the
process and all its descendants, polled with psutil every ``--poll`` s (counts shared pages
once per process, so it overstates), and the largest single process's max RSS from
``getrusage(RUSAGE_CHILDREN)``; CPU seconds of the tree (``RUSAGE_CHILDREN`` delta); the
machine's load average at start and end (the machine may be shared). From the run's
``summary.json``: wall time per stage, the test and extrapolation figures, the acceptance
verdicts; from its report, whether refinement ran; exit code 0 = all passed, 1 = acceptance failed, 2 = error.

Run: ``python benchmarks/bench_identify.py [--cases 700] [--jobs 2] [--workdir DIR]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
AMBIENT_CASES = 12
TARGET_S = 600.0


def tmscal_cmd() -> list[str]:
    exe = shutil.which("tmscal")
    return [exe] if exe else [sys.executable, "-m", "tmscal"]


def load() -> str:
    return "/".join(f"{v:.2f}" for v in os.getloadavg())


class TreeSampler(threading.Thread):
    """Poll the summed RSS of a process and its descendants, and the 1-min load average."""

    def __init__(self, pid: int, period: float):
        super().__init__(daemon=True)
        self.proc, self.period = psutil.Process(pid), period
        self.peak_rss, self.peak_load, self.n = 0, 0.0, 0
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            total = 0
            try:
                procs = [self.proc, *self.proc.children(recursive=True)]
            except psutil.NoSuchProcess:
                return
            for p in procs:
                try:
                    total += p.memory_info().rss
                except psutil.NoSuchProcess:
                    pass
            self.peak_rss = max(self.peak_rss, total)
            self.peak_load = max(self.peak_load, os.getloadavg()[0])
            self.n += 1
            self.stop.wait(self.period)


def make_datasets(args, store: Path, reports: Path, name: str, amb_name: str) -> list[tuple[str, int, float]]:
    rows = []
    for ds, extra, n in ((name, [], args.cases), (amb_name, ["--ambients", "10,45"], AMBIENT_CASES)):
        cmd = [*tmscal_cmd(), "datasets", "make", "bev", "--cases", str(n), "--seed", str(args.seed), *extra,
               "--dataset", ds, "--jobs", str(args.jobs), "--store", str(store), "--out", str(reports), "-q"]
        t0 = time.perf_counter()
        rc = subprocess.run(cmd, cwd=ROOT).returncode
        rows.append((f"datasets make {ds} ({n} cases)", rc, time.perf_counter() - t0))
        if rc != 0:
            sys.exit(f"dataset make failed (exit {rc}): {' '.join(cmd)}")
    return rows


def acceptance_override(recipe: Path, amb_name: str) -> str:
    """The recipe's acceptance table as a ``--set``, extrapolation keys renamed to ``amb_name``."""
    data = tomllib.loads(recipe.read_text())
    shipped = data.get("evaluate", {}).get("datasets", [])
    rules = {}
    for key, rule in data.get("acceptance", {}).items():
        for old in shipped:
            if key.startswith(f"extrapolation.{old}."):
                key = f"extrapolation.{amb_name}." + key[len(f"extrapolation.{old}."):]
        rules[key] = rule
    return "acceptance={" + ", ".join(f"{json.dumps(k)} = {json.dumps(v)}" for k, v in rules.items()) + "}"


def run_identify(args, store: Path, reports: Path, name: str, amb_name: str, log: Path) -> dict:
    cmd = [*tmscal_cmd(), "identify", str(args.recipe), "--dataset", name,
           "--set", f'evaluate.datasets=["{amb_name}"]', "--set", acceptance_override(args.recipe, amb_name),
           "--jobs", str(args.jobs), "--store", str(store), "--out", str(reports)]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    with log.open("w") as fh:
        t0 = time.perf_counter()
        env = {**os.environ, "COLUMNS": "160"}  # rich renders bars for a non-terminal at 80 columns, cutting labels
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, env=env)
        sampler = TreeSampler(proc.pid, args.poll)
        sampler.start()
        rc = proc.wait()
        wall = time.perf_counter() - t0
    sampler.stop.set()
    sampler.join()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"cmd": cmd, "rc": rc, "wall": wall, "cpu": cpu, "peak_tree_rss": sampler.peak_rss,
            "max_single_rss": after.ru_maxrss * 1024, "peak_load": sampler.peak_load, "samples": sampler.n}


def fmt(v, spec=".3f") -> str:
    if v is None:
        return "None"
    if isinstance(v, float):
        return format(v, spec)
    return str(v)


def log_lines(log: Path, limit: int = 80) -> list[str]:
    """The captured stderr (rich prints each bar's final state once when not on a terminal)."""
    lines = [ln.rstrip() for ln in log.read_text(errors="replace").replace("\r", "\n").splitlines() if ln.strip()]
    return lines[:limit] + ([f"... {len(lines) - limit} more lines"] if len(lines) > limit else [])


def refine_notes(run_dir: Path) -> list[str]:
    """The report's sentences about refinement (ran, on how many segments, or why skipped)."""
    path = run_dir / "artifacts" / "report.json"
    found: list[str] = []

    def walk(node) -> None:
        if isinstance(node, dict):
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
        elif isinstance(node, str) and node.startswith("Refinement"):
            found.append(node)

    if path.is_file():
        walk(json.loads(path.read_text()))
    return found


def report(args, made, r, summary: dict | None, run_dir: Path, log: Path, load_start: str, load_end: str) -> None:
    gib = 1024 ** 3
    print(f"tmscal identify {args.recipe.relative_to(ROOT)} on {args.cases} cases (seed {args.seed}), "
          f"--jobs {args.jobs}, {os.cpu_count()} CPUs")
    print(f"load average (1/5/15 min): start {load_start}, end {load_end}, "
          f"peak 1-min during identify {r['peak_load']:.2f}")
    for label, rc, wall in made:
        print(f"  {label:<44} exit {rc}  {wall:7.1f} s")
    print("command: " + shlex.join(r["cmd"]))
    print()
    verdict = "met" if r["wall"] <= TARGET_S and r["rc"] in (0, 1) else "MISSED"
    print(f"{'quantity':<46} {'measured':>14} {'target':>12}")
    print(f"{'wall time, identify subprocess (s)':<46} {r['wall']:>14.1f} {'<= 600':>12}  {verdict}")
    if summary is not None:
        print(f"{'wall time, summary.json wall_s (s)':<46} {summary['wall_s']:>14.1f}")
    print(f"{'CPU time of the tree, user+sys (s)':<46} {r['cpu']:>14.1f}   ({r['cpu'] / r['wall']:.2f} cores busy on average)")
    print(f"{'peak RSS, sum over process tree (GiB)':<46} {r['peak_tree_rss'] / gib:>14.2f}   "
          f"(psutil, every {args.poll} s, {r['samples']} samples)")
    print(f"{'max RSS, largest single process (GiB)':<46} {r['max_single_rss'] / gib:>14.2f}   "
          "(getrusage RUSAGE_CHILDREN; includes the dataset makes)")
    print(f"exit code {r['rc']} ({ {0: 'all acceptance passed', 1: 'acceptance failed', 2: 'error'}.get(r['rc'], 'other')}), "
          f"status {summary.get('status') if summary else 'no summary.json'}"
          + (f": {summary['message']}" if summary and summary.get("message") else ""))
    print()
    print("progress bars (the identify subprocess's stderr, verbatim):")
    for line in log_lines(log):
        print(f"  {line}")
    if summary is None:
        print("\n(no summary.json)")
        return
    m = summary["metrics"]
    print()
    stages = m.get("wall_s", {})
    total = stages.get("total") or 1.0
    print(f"{'stage (summary.json metrics.wall_s)':<46} {'s':>10} {'share':>8}")
    for k, v in stages.items():
        print(f"{k:<46} {v:>10.1f} {100 * v / total if k != 'total' else 100:>7.1f}%")
    print()
    sets = m.get("sets", {})
    print("split: " + ", ".join(f"{s} {v.get('n_cases')} cases" for s, v in sets.items()))
    print(f"selected: {m.get('model_selected')} model, λ {m.get('lambda_selected')}, {m.get('stage_selected')}, "
          f"{m.get('n_active_terms')} active terms, validation score {fmt(m.get('validation_score'), '.4g')}")
    print()
    print(f"{'metric':<52} {'value':>10}")
    for k in ("n_diverged_test", "n_diverged_validation", "mean_test_sim_rmse_temperature",
              "max_test_sim_rmse_temperature", "mean_test_sim_smape_flow", "mean_validation_sim_rmse_temperature"):
        print(f"{k:<52} {fmt(m.get(k)):>10}")
    for name, e in m.get("extrapolation", {}).items():
        for k in ("n_cases", "n_diverged", "mean_sim_rmse_temperature", "max_sim_rmse_temperature",
                  "mean_sim_smape_flow", "max_sim_smape_flow"):
            print(f"{f'extrapolation.{name}.{k}':<52} {fmt(e.get(k)):>10}")
        w = e.get("worst_case_temperature")
        if w:
            print(f"{f'extrapolation.{name}.worst_case_temperature':<52} {w['case']} {w['channel']} {w['rmse']:.3f}")
    print()
    print("refinement (from the run's report):")
    for line in refine_notes(run_dir) or ["(no sentence about refinement in the report)"]:
        print(f"  {line}")
    print()
    verdicts = summary.get("acceptance")
    if verdicts is None:
        print("acceptance: not in summary.json (the run ended before it was checked)")
        return
    print(f"{'acceptance rule':<52} {'value':>10} {'rule':>8}  verdict")
    for v in verdicts:
        print(f"{v['metric']:<52} {fmt(v['value']):>10} {v['rule']:>8}  {'pass' if v['passed'] else 'FAIL'}")
    print(f"acceptance: {sum(v['passed'] for v in verdicts)}/{len(verdicts)} passed")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=700)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--recipe", type=Path, default=ROOT / "recipes" / "bev-sindy.toml")
    ap.add_argument("--poll", type=float, default=0.5, help="RSS polling period, s")
    ap.add_argument("--workdir", type=Path, help="keep the store, reports and log here (default: a temp dir)")
    args = ap.parse_args()
    args.recipe = args.recipe.resolve()

    load_start = load()
    work = args.workdir or Path(tempfile.mkdtemp(prefix="bench_identify_"))
    work.mkdir(parents=True, exist_ok=True)
    store, reports, log = work / "store", work / "reports", work / "identify.log"
    name, amb_name = f"bev-{args.cases}", f"bev-{args.cases}-ambients"
    try:
        made = make_datasets(args, store, reports, name, amb_name)
        r = run_identify(args, store, reports, name, amb_name, log)
        run_dir = reports / args.recipe.stem / "latest"
        summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").is_file() else None
        report(args, made, r, summary, run_dir, log, load_start, load())
    finally:
        if args.workdir is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
