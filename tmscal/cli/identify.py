"""``tmscal identify RECIPE.toml``: identify a plant model from a dataset."""

from __future__ import annotations

from pathlib import Path

from tmscal.cli import options as O
from tmscal.cli.common import run_recipe
from tmscal.cli.main import app


@app.command()
def identify(recipe: Path = O.Recipe, dataset: str = O.Dataset, set_: list[str] = O.Set, out: Path = O.Out,
             quiet: bool = O.Quiet) -> int:
    """Identify a model from a dataset (recipe kinds: sindy)."""
    return run_recipe("identify", recipe, dataset=dataset, overrides=set_, out=out, quiet=quiet)
