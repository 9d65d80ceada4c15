"""``tmscal calibrate RECIPE.toml [--engine NAME]``: calibrate a controller on a model and prove it
closed-loop; ``--engine new --dataset LOGS --baseline OLD`` recalibrates it for a new engine."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from tmscal.cli import options as O
from tmscal.cli.common import run_recipe
from tmscal.cli.main import app


@app.command()
def calibrate(recipe: Path = O.Recipe, dataset: str = O.Dataset, set_: list[str] = O.Set, out: Path = O.Out,
              quiet: bool = O.Quiet, jobs: int = O.Jobs, scheduler: str = O.Scheduler, store: Path = O.Store,
              engine: str = typer.Option(None, "--engine", help="An engine of the store to calibrate (its newest model; the "
                                         "calibration is added to it), or 'new' to recalibrate for a new engine."),
              baseline: str = typer.Option(None, "--baseline", help="With --engine new: the old engine (or its calibration)."),
              name: str = typer.Option(None, "--name", help="With --engine new: the new engine's name (default: the dataset's).")) -> int:
    """Calibrate a controller on a model and prove it closed-loop (recipe kinds: fitness-svm)."""
    overrides = list(set_)
    if engine is not None:
        overrides.append(f"engine={json.dumps(engine)}")
    if baseline is not None:
        overrides.append(f"recalibration.baseline={json.dumps(baseline)}")
    if name is not None:
        overrides.append(f"recalibration.name={json.dumps(name)}")
    return run_recipe("calibrate", recipe, dataset=dataset, overrides=overrides, out=out, quiet=quiet, jobs=jobs,
                      scheduler=scheduler, store=store)
