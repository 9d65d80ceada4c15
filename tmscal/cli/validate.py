"""``tmscal validate RECIPE.toml``: a controller closed-loop on a plant over a cycle."""

from __future__ import annotations

from pathlib import Path

from tmscal.cli import options as O
from tmscal.cli.common import run_recipe
from tmscal.cli.main import app


@app.command()
def validate(recipe: Path = O.Recipe, dataset: str = O.Dataset, set_: list[str] = O.Set, out: Path = O.Out,
             quiet: bool = O.Quiet) -> int:
    """Validate a controller closed-loop on a plant over a cycle (recipe kinds: pi)."""
    return run_recipe("validate", recipe, dataset=dataset, overrides=set_, out=out, quiet=quiet)
