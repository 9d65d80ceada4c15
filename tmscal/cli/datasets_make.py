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

from tmscal.cli.common import console, finish_with_dataset, progress, recording, safe, say_report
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
        final = finish_with_dataset(run, writer, status, message, quiet)
    if not quiet:
        console.print(f"dataset {safe(name)}: {ds.n_cases} cases, {len(ds.table)} samples, {len(ds.channels)} channels "
                      f"-> {safe(writer.target)}")
    say_report(final, quiet, status)
    return EXIT_OF_STATUS[status]


def _click_option(o) -> click.Option:
    if o.type is bool:
        decl = f"{o.flag}/--no-{o.flag[2:]}" if o.default else o.flag
        return click.Option([decl], is_flag=True if not o.default else None, default=bool(o.default), help=o.help)
    if o.choices:
        kind = click.Choice(list(o.choices))
    elif o.type is int:
        kind = click.IntRange(min=o.min, max=o.max) if (o.min, o.max) != (None, None) else click.INT
    elif o.type is float:
        kind = click.FloatRange(min=o.min, max=o.max) if (o.min, o.max) != (None, None) else click.FLOAT
    else:
        kind = click.STRING
    return click.Option([o.flag], type=kind, default=o.default, show_default=o.default is not None, help=o.help)


def _common_options() -> list[click.Option]:
    return [
        click.Option(["--dataset"], default=None, help="Name of the dataset (default: the plant's name)."),
        click.Option(["--jobs", "-j"], type=click.IntRange(min=1), default=1, show_default=True, help="Parallel worker processes."),
        click.Option(["--scheduler"], default=None, help="Address of a Dask scheduler to run jobs on."),
        click.Option(["--force"], is_flag=True, default=False, help="Replace an existing dataset of that name."),
        click.Option(["--store", "store_dir"], type=click.Path(path_type=Path), default=None,
                     help="Dataset store directory (default $TMSCAL_STORE or ./datasets)."),
        click.Option(["--out"], type=click.Path(path_type=Path), default=Path("reports"), show_default=True,
                     help="Reports root directory."),
        click.Option(["--quiet", "-q"], is_flag=True, default=False, help="No progress bars."),
    ]


def maker_command(maker) -> click.Command:
    """The click command of one registered maker: its own options, then the shared ones."""
    own = [o.name for o in maker.options]

    def callback(**kw) -> int:
        values = {k: kw.pop(k) for k in own}
        return make_dataset_run(maker, values, **kw)

    return click.Command(maker.plant, params=[*map(_click_option, maker.options), *_common_options()],
                         callback=callback, help=maker.description or maker.summary, short_help=maker.summary)


class PlantMakers(TyperGroup):
    """``datasets make``'s subcommands: one per registered plant maker, built on demand."""

    def list_commands(self, ctx):
        from tmscal.plants.registry import dataset_makers

        return list(dataset_makers())

    def get_command(self, ctx, name):
        from tmscal.plants.registry import dataset_maker

        return maker_command(dataset_maker(name))  # an unknown plant: ConfigError naming the known ones


make_app = typer.Typer(cls=PlantMakers, no_args_is_help=True,
                       help="Simulate a plant's designed cases into a dataset and report its checks "
                            "(`tmscal datasets make PLANT --help` lists a plant's options).")
datasets_app.add_typer(make_app, name="make")
