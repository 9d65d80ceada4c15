"""Options every run command shares, declared once."""

from __future__ import annotations

from pathlib import Path

import typer

Recipe = typer.Argument(..., exists=False, dir_okay=False, help="The recipe TOML file.")
Dataset = typer.Option(None, "--dataset", help="Run on this dataset instead of the recipe's.")
Set = typer.Option([], "--set", help="Override a recipe field: key.path=value (a TOML literal). Repeatable.")
Out = typer.Option(Path("reports"), "--out", help="Reports root directory.")
Quiet = typer.Option(False, "--quiet", "-q", help="No progress bars.")
Store = typer.Option(None, "--store", help="Dataset store directory (default $TMSCAL_STORE or ./datasets).")
Jobs = typer.Option(1, "--jobs", "-j", min=1, help="Parallel worker processes.")
Scheduler = typer.Option(None, "--scheduler", help="Address of a Dask scheduler to run jobs on.")
