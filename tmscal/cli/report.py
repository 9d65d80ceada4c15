"""``tmscal report RUN_DIR``: re-render a run's ``index.html`` from its summary and artifacts."""

from __future__ import annotations

from pathlib import Path

import typer

from tmscal.cli.main import app
from tmscal.report import render_run
from tmscal.text import printable


@app.command("report")
def report(
    run_dir: Path = typer.Argument(..., help="A run directory, reports/<name>/<timestamp> (or reports/<name>/latest)."),
) -> None:
    """Re-render a run's report from its summary.json and artifacts; nothing is recomputed."""
    typer.echo(printable(render_run(run_dir)))
