"""``tmscal validate RECIPE.toml``: controllers closed-loop on a plant over cycles."""

from __future__ import annotations

from pathlib import Path

from tmscal.cli import options as O
from tmscal.cli.common import run_recipe
from tmscal.cli.main import app


@app.command()
def validate(recipe: Path = O.Recipe, dataset: str = O.Dataset, set_: list[str] = O.Set, out: Path = O.Out,
             quiet: bool = O.Quiet, jobs: int = O.Jobs, scheduler: str = O.Scheduler, store: Path = O.Store) -> int:
    """Validate controllers closed-loop on a plant over cycles (recipe kinds: pi, closed_loop); one loop
    per controller and condition, spread over --jobs."""
    return run_recipe("validate", recipe, dataset=dataset, overrides=set_, out=out, quiet=quiet, jobs=jobs,
                      scheduler=scheduler, store=store)
