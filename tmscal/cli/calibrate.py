"""``tmscal calibrate RECIPE.toml``: calibrate a controller on an identified model and prove it closed-loop."""

from __future__ import annotations

from pathlib import Path

from tmscal.cli import options as O
from tmscal.cli.common import run_recipe
from tmscal.cli.main import app


@app.command()
def calibrate(recipe: Path = O.Recipe, dataset: str = O.Dataset, set_: list[str] = O.Set, out: Path = O.Out,
              quiet: bool = O.Quiet, jobs: int = O.Jobs, scheduler: str = O.Scheduler, store: Path = O.Store) -> int:
    """Calibrate a controller on a model and prove it closed-loop (recipe kinds: fitness-svm)."""
    return run_recipe("calibrate", recipe, dataset=dataset, overrides=set_, out=out, quiet=quiet, jobs=jobs,
                      scheduler=scheduler, store=store)
