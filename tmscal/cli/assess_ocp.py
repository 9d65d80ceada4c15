"""``tmscal assess-ocp RECIPE.toml``: the optimal-control assessment of a model."""

from __future__ import annotations

from pathlib import Path

from tmscal.cli import options as O
from tmscal.cli.common import run_recipe
from tmscal.cli.main import app


@app.command("assess-ocp")
def assess_ocp(recipe: Path = O.Recipe, dataset: str = O.Dataset, set_: list[str] = O.Set, out: Path = O.Out,
               quiet: bool = O.Quiet, jobs: int = O.Jobs, scheduler: str = O.Scheduler, store: Path = O.Store) -> int:
    """Assess a model by optimal control: an OCP sweep, the replay on the plant (recipe kinds: ocp)."""
    return run_recipe("assess-ocp", recipe, dataset=dataset, overrides=set_, out=out, quiet=quiet, jobs=jobs,
                      scheduler=scheduler, store=store)
