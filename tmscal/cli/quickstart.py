"""``tmscal quickstart``: the shipped recipes on the shipped datasets, one overview page.

Which recipes run is each recipe's top-level ``quickstart`` key: ``"default"`` (the default)
runs always, ``"full"`` only with ``--full`` (the thesis-scale recipes), ``"skip"`` never. A
recipe whose TOML holds, at any key named ``run``, the stem of another shipped recipe (for
example ``[model] run = "bev-sindy-quick"``) runs after that recipe, and pulls it in when it
would not run otherwise.

It first re-ingests every shipped dataset made by ``tmscal ingest`` from the recordings in
``data/real/`` (skipped when the sources' and the channel map's sha256 match the stored
dataset's), then runs each recipe through its own command, and writes
``<out>/quickstart/index.html`` linking each run with its status.
"""

from __future__ import annotations

import json
import os
import time
import tomllib
from pathlib import Path

import typer
from rich.table import Table

from tmscal.cli import options as O
from tmscal.cli.common import console, safe
from tmscal.cli.main import app
from tmscal.errors import ConfigError
from tmscal.paths import repo_root, shipped_datasets, shipped_recipes

TIERS = ("default", "full", "skip")

PARALLEL_COMMANDS = ("identify", "calibrate", "validate", "assess-ocp")
"""Recipe commands that take ``--jobs``."""

DEFAULT_JOBS = min(os.cpu_count() or 1, 4)
"""Quickstart's worker processes unless ``--jobs`` says: the machine's cores, at most 4 (every
run's results are the same whatever the number of workers)."""


def _run_values(node) -> list[str]:
    """Every string value at a key named ``run``, anywhere in a parsed TOML document."""
    out = []
    if isinstance(node, dict):
        for k, v in node.items():
            if k == "run" and isinstance(v, str):
                out.append(v)
            else:
                out += _run_values(v)
    elif isinstance(node, list):
        for v in node:
            out += _run_values(v)
    return out


def plan(recipes_dir: Path, full: bool = False) -> list[Path]:
    """The recipes quickstart runs, in order: each after the shipped recipes it names as ``run``.

    Raises
    ------
    ConfigError
        A recipe that is not valid TOML, a ``quickstart`` value not in :data:`TIERS`, or recipes
        that name each other in a cycle.
    """
    paths = {p.stem: p for p in sorted(recipes_dir.glob("*.toml"))}
    tier, deps = {}, {}
    for stem, path in paths.items():
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        tier[stem] = data.get("quickstart", "default")
        if tier[stem] not in TIERS:
            raise ConfigError(f"{path}: quickstart = {tier[stem]!r}; expected one of {', '.join(TIERS)}")
        deps[stem] = sorted({v for v in _run_values(data) if v in paths and v != stem})
    wanted = {s for s, t in tier.items() if t == "default" or (full and t == "full")}
    stack = list(wanted)
    while stack:  # what a wanted recipe runs after is wanted too
        for d in deps[stack.pop()]:
            if d not in wanted:
                wanted.add(d)
                stack.append(d)
    order, done, visiting = [], set(), []

    def visit(s):
        if s in done:
            return
        if s in visiting:
            cycle = visiting[visiting.index(s):] + [s]
            raise ConfigError(f"recipes name each other as run in a cycle: {' -> '.join(cycle)}")
        visiting.append(s)
        for d in deps[s]:
            visit(d)
        visiting.pop()
        done.add(s)
        order.append(s)

    for s in sorted(wanted):
        visit(s)
    return [paths[s] for s in order]


def ingest_steps(out: Path) -> list[dict]:
    """One step per shipped dataset that ``tmscal ingest`` made from recordings shipped in ``data/real/``."""
    from tmscal.data.ingest import sources_match

    real = repo_root() / "data" / "real"
    steps = []
    for meta_path in sorted(shipped_datasets().glob("*/dataset.json")):
        meta = json.loads(meta_path.read_text())
        prov = meta.get("provenance") or {}
        if not str(prov.get("command_line", "")).startswith("tmscal ingest") or not prov.get("channel_map"):
            continue  # made by `datasets make`: shipped as it is
        name = meta["name"]
        srcs = [real / s["file"] for s in prov.get("sources", [])]
        cmap = real / prov["channel_map"]["file"]
        if not srcs or not all(p.is_file() for p in [*srcs, cmap]):
            continue
        step = {"name": f"ingest-{name}", "command": "ingest"}
        if sources_match(name, [str(p) for p in srcs], cmap):
            step.update(skipped="sources unchanged", code=0)
        else:
            step["argv"] = ["ingest", *map(str, srcs), "--dataset", name, "--channels", str(cmap), "--force", "--out", str(out)]
        steps.append(step)
    return steps


def _latest(out: Path, name: str) -> Path | None:
    link = out / name / "latest"
    return link.resolve() if link.exists() else None


@app.command()
def quickstart(
    out: Path = O.Out,
    quiet: bool = O.Quiet,
    jobs: int = typer.Option(DEFAULT_JOBS, "--jobs", "-j", min=1,
                             help="Parallel worker processes (default: the machine's cores, at most 4)."),
    full: bool = typer.Option(False, "--full", help="Also the thesis-scale recipes (quickstart = \"full\")."),
) -> int:
    """Run the shipped recipes on the shipped datasets; write <out>/quickstart/index.html."""
    from tmscal.cli.main import run as run_cli
    from tmscal.recipes import command_of
    from tmscal.report.html import render_index

    steps = ingest_steps(out)
    for recipe in plan(shipped_recipes(), full):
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

    table = Table(title="quickstart" + (" --full" if full else ""))
    for col in ("run", "command", "status", "exit", "s"):
        table.add_column(col)
    for r in rows:
        table.add_row(r["name"], r["command"], r["status"], str(r["exit_code"]), f"{r['wall_s']:.1f}")
    table.add_row("total", "", "", "", f"{sum(r['wall_s'] for r in rows):.1f}")
    console.print(table)
    console.print(f"overview: {safe(index)}")
    return 0 if all(r["exit_code"] == 0 for r in rows) else max(r["exit_code"] for r in rows)
