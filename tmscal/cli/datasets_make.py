"""``tmscal datasets make PLANT [options]``: simulate a plant into a dataset, with a report of its checks.

The plants and their options come from the registry (:mod:`tmscal.plants.registry`): each
registered maker becomes a subcommand whose options are the ones it declares, plus those every
plant shares (``--dataset``, ``--jobs``, ``--scheduler``, ``--force``, ``--store``, ``--out``,
``--quiet``). ``tmscal datasets make --help`` lists the plants, ``tmscal datasets make PLANT
--help`` a plant's options.
"""

from __future__ import annotations

import time
from pathlib import Path

import click
import typer
from typer.core import TyperGroup

from tmscal.cli.common import console, finish_with_dataset, progress, recording, safe
from tmscal.cli.main import datasets_app
from tmscal.data import store
from tmscal.runs import start_run


def make_dataset_run(maker, values: dict, *, dataset=None, jobs: int = 1, scheduler=None, force: bool = False,
                     store_dir=None, out=Path("reports"), quiet: bool = False) -> int:
    """Resolve ``values`` against ``maker``'s options, make and save the dataset, write the run.

    Nothing is written when an option is refused or the dataset exists (without ``force``).
    Returns the exit code: 0 ok, 1 a check failed, 4 degraded.
    """
    from tmscal.cli.common import EXIT_OF_STATUS
    from tmscal.plants.registry import MakeContext

    t0 = time.perf_counter()
    opts = maker.resolve(values)
    name = dataset or maker.plant
    store.check_free(name, store_dir, force=force)
    run = start_run("datasets make", name=f"datasets-make-{name}", out_root=out,
                    seed=opts.get(maker.seed_option) if maker.seed_option else None)
    run.t0 = t0
    with recording(run, quiet), store.writing(name, store_dir, force=force) as writer:
        made = maker.run(opts, MakeContext(name, progress(quiet), jobs, scheduler))
        ds = made.dataset
        staged = writer.stage(ds)
        run.dataset = {"name": name, "sha256": ds.content_sha256()}
        run.metrics = {**made.metrics, "parquet_bytes": (staged / "data.parquet").stat().st_size}
        run.extra = {"command_line": ds.provenance["command_line"], "store_path": str(writer.target),
                     "checks": [c.to_dict() for c in made.checks]}
        run.document = made.document
        run.warnings.extend(made.warnings)
        failed = [c for c in made.checks if not c.passed]
        degrading = [w for w in run.warnings if w.degrades]
        status = "degraded" if degrading else "acceptance_failed" if failed else "ok"
        message = "; ".join([f"{w.code}: {w.message}" for w in degrading] + [c.message for c in failed])
        finish_with_dataset(run, writer, status, message, quiet)
    if not quiet:
        console.print(f"dataset {safe(name)}: {ds.n_cases} cases, {len(ds.table)} samples, {len(ds.channels)} channels "
                      f"-> {safe(writer.target)}")
    return EXIT_OF_STATUS[status]
