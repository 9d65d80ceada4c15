"""``tmscal datasets make PLANT``: simulate a plant into a dataset, with a report of its checks."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from tmscal.cli import options as O
from tmscal.cli.common import console, finish_with_dataset, progress, recording, safe
from tmscal.cli.main import datasets_app
from tmscal.data import store
from tmscal.errors import ConfigError
from tmscal.runs import start_run

PLANTS = ("bev",)


def parse_ambients(text: str | None) -> list[float] | None:
    """``"10,45"`` -> ``[10.0, 45.0]``; None stays None (the plant's default climates)."""
    if text is None:
        return None
    values = []
    for item in text.split(","):
        try:
            values.append(float(item))
        except ValueError:
            raise ConfigError(f"--ambients: {item.strip()!r} is not a temperature in degC; expected a list such as 10,45") from None
    return values


@datasets_app.command("make")
def make(
    plant: str = typer.Argument(..., help="The plant to simulate: bev."),
    cases: int = typer.Option(48, "--cases", min=1, help="Number of cases (1800 s each); 700 is thesis scale."),
    seed: int = typer.Option(0, "--seed", help="Seeds the plant perturbation and every case."),
    perturb: float = typer.Option(0.0, "--perturb", min=0.0, max=0.99, help="Scale every physical parameter by a seeded factor in [1-F, 1+F]."),
    ambients: str = typer.Option(None, "--ambients", help="Ambient temperatures in degC, e.g. 10,45 (default 35,-15: hot and cold)."),
    dataset: str = typer.Option(None, "--dataset", help="Name of the dataset (default: the plant's name)."),
    noise: float = typer.Option(1.0, "--noise", min=0.0, help="Scale of the sensor noise (0 turns it off)."),
    jitter: float = typer.Option(1.0, "--jitter", min=0.0, help="Scale of the simulator ripple (0 turns it off)."),
    jobs: int = O.Jobs,
    scheduler: str = O.Scheduler,
    force: bool = typer.Option(False, "--force", help="Replace an existing dataset of that name."),
    store_dir: Path = O.Store,
    out: Path = O.Out,
    quiet: bool = O.Quiet,
) -> int:
    """Simulate a plant's designed cases into a dataset and report its checks."""
    from tmscal.plants import make_report
    from tmscal.plants.make import check_options, make_bev

    t0 = time.perf_counter()
    if plant not in PLANTS:
        raise ConfigError(f"unknown plant {plant!r}; datasets can be made from: {', '.join(PLANTS)}")
    name = dataset or plant
    amb = check_options(cases, perturb, parse_ambients(ambients))
    store.check_free(name, store_dir, force=force)
    run = start_run("datasets make", name=f"datasets-make-{name}", out_root=out, seed=seed)
    run.t0 = t0
    with recording(run, quiet), store.writing(name, store_dir, force=force) as writer:
        ds = make_bev(cases=cases, seed=seed, perturb=perturb, ambients=amb, jobs=jobs, progress=progress(quiet),
                      name=name, noise=noise, jitter=jitter, scheduler=scheduler)
        staged = writer.stage(ds)
        run.dataset = {"name": name, "sha256": ds.content_sha256()}
        run.metrics = {**make_report.metrics(ds), "parquet_bytes": (staged / "data.parquet").stat().st_size}
        run.extra = {"command_line": ds.provenance["command_line"], "store_path": str(writer.target)}
        run.document = make_report.document(ds)
        ok = make_report.balance_ok(ds)
        finish_with_dataset(run, writer, "ok" if ok else "acceptance_failed",
                            "" if ok else f"a heat balance misses {make_report.BALANCE_TOLERANCE_PCT:g} %", quiet)
    if not quiet:
        console.print(f"dataset {safe(name)}: {ds.n_cases} cases, {len(ds.table)} samples, {len(ds.channels)} channels "
                      f"-> {safe(writer.target)}")
    return 0 if ok else 1
