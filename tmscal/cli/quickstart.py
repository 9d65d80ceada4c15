"""``tmscal quickstart``: every shipped recipe on the shipped datasets, one overview page.

It first re-ingests the shipped real recordings (skipped when the sources' sha256 match the
stored dataset's), then runs each recipe in ``recipes/`` through its own command, and writes
``<out>/quickstart/index.html`` linking each run with its status.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from rich.table import Table

from tmscal.cli import options as O
from tmscal.cli.common import console, safe
from tmscal.cli.main import app
from tmscal.paths import repo_root, shipped_recipes

# The shipped real recordings: (dataset, sources, channel map), relative to the repo root.
INGESTS = [
    ("daisy-heating", ["data/real/daisy-99-001-heating-system.dat"], "data/real/daisy-heating.toml"),
    ("daisy-exchanger", ["data/real/daisy-97-002-exchanger.dat"], "data/real/daisy-exchanger.toml"),
]


def _latest(out: Path, name: str) -> Path | None:
    link = out / name / "latest"
    return link.resolve() if link.exists() else None


PARALLEL_COMMANDS = ("identify",)
"""Recipe commands that take ``--jobs``."""


@app.command()
def quickstart(out: Path = O.Out, quiet: bool = O.Quiet, jobs: int = O.Jobs) -> int:
    """Run every shipped recipe on the shipped datasets; write <out>/quickstart/index.html."""
    from tmscal.cli.main import run as run_cli
    from tmscal.data.ingest import sources_match
    from tmscal.recipes import command_of
    from tmscal.report.html import render_index

    root = repo_root()
    steps = []
    for name, sources, channel_map in INGESTS:
        srcs = [str(root / s) for s in sources]
        if sources_match(name, srcs):
            steps.append({"name": f"ingest-{name}", "command": "ingest", "skipped": "sources unchanged", "code": 0})
            continue
        argv = ["ingest", *srcs, "--dataset", name, "--channels", str(root / channel_map), "--force", "--out", str(out)]
        steps.append({"name": f"ingest-{name}", "command": "ingest", "argv": argv})
    for recipe in sorted(shipped_recipes().glob("*.toml")):
        argv = [command_of(recipe), str(recipe), "--out", str(out)]
        if argv[0] in PARALLEL_COMMANDS:
            argv += ["--jobs", str(jobs)]
        steps.append({"name": recipe.stem, "command": argv[0], "argv": argv})

    rows = []
    for step in steps:
        t0 = time.perf_counter()
        if "argv" in step:
            if not quiet:
                console.rule(safe(f"tmscal {' '.join(step['argv'][:2])}"))
            step["code"] = run_cli(step["argv"] + (["--quiet"] if quiet else []))
        run_dir = _latest(out, step["name"])
        summary = json.loads((run_dir / "summary.json").read_text()) if run_dir and "argv" in step else {}
        status = summary.get("status", "skipped" if step.get("skipped") else "error")
        rows.append({
            "name": step["name"], "command": step["command"], "status": status, "exit_code": step["code"],
            "wall_s": time.perf_counter() - t0, "note": step.get("skipped", summary.get("message", "")),
            "href": f"../{run_dir.relative_to(out.resolve())}/index.html" if run_dir and "argv" in step else None,
        })
    index = render_index(out / "quickstart" / "index.html", rows)

    table = Table(title="quickstart")
    for col in ("run", "command", "status", "exit", "s"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["name"], r["command"], r["status"], str(r["exit_code"]), f"{r['wall_s']:.1f}")
    console.print(table)
    console.print(f"overview: {safe(index)}")
    return 0 if all(r["exit_code"] == 0 for r in rows) else max(r["exit_code"] for r in rows)
