"""``tmscal identify RECIPE.toml``: identify a plant model from a dataset."""

from __future__ import annotations

from pathlib import Path

from tmscal.cli import options as O
from tmscal.cli.common import run_recipe
from tmscal.cli.main import app


@app.command()
def identify(recipe: Path = O.Recipe, dataset: str = O.Dataset, set_: list[str] = O.Set, out: Path = O.Out,
             quiet: bool = O.Quiet, jobs: int = O.Jobs, scheduler: str = O.Scheduler, store: Path = O.Store) -> int:
    """Identify a model from a dataset (recipe kinds: sindy, greybox, grnn)."""
    return run_recipe("identify", recipe, dataset=dataset, overrides=set_, out=out, quiet=quiet, jobs=jobs,
                      scheduler=scheduler, store=store)
