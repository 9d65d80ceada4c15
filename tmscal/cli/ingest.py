"""``tmscal ingest SRC... --dataset NAME``: log files -> a validated dataset in the store."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from tmscal.cli import options as O
from tmscal.cli.common import console, finish_with_dataset, progress, recording, safe, say_report
from tmscal.cli.main import app
from tmscal.data import store
from tmscal.data.ingest import DEFAULT_MAX_GAP, command_line_of, ingest as ingest_sources
from tmscal.data.ingest_report import ingest_report
from tmscal.runs import start_run


@app.command("ingest")
def ingest(
    sources: list[Path] = typer.Argument(..., help="Log files: .csv/.txt/.tsv, .parquet, .mat, .mf4/.mdf, .dat."),
    dataset: str = typer.Option(..., "--dataset", help="Name of the dataset to create."),
    channels: Path = typer.Option(None, "--channels", help="Channel map TOML: source columns -> names, units, roles."),
    case_column: str = typer.Option(None, "--case-column", help="Split one file into cases by this column's value."),
    resample: str = typer.Option(None, "--resample", help="Align every channel on this step, e.g. 1s or 100ms."),
    max_gap: int = typer.Option(DEFAULT_MAX_GAP, "--max-gap", min=0, help="Longest run of missing samples to interpolate."),
    sep: str = typer.Option(None, "--sep", help="CSV separator: ',', ';' or 'tab' (default: detected)."),
    decimal: str = typer.Option(None, "--decimal", help="CSV decimal mark: '.' or ',' (default: detected)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing dataset of that name."),
    store_dir: Path = O.Store,
    out: Path = O.Out,
    quiet: bool = O.Quiet,
) -> None:
    """Read, map, convert, validate, split and align log files into a dataset."""
    t0 = time.perf_counter()
    # absolute paths: the recorded command reproduces the dataset from any directory (the files' sha256 are
    # recorded beside it)
    args = [*(str(Path(s).resolve()) for s in sources), "--dataset", dataset]
    for flag, value in (("--channels", channels), ("--case-column", case_column), ("--resample", resample),
                        ("--sep", sep), ("--decimal", decimal), ("--store", store_dir)):
        if value is not None:
            args += [flag, str(Path(value).resolve()) if flag in ("--channels", "--store") else str(value)]
    if max_gap != DEFAULT_MAX_GAP:
        args += ["--max-gap", str(max_gap)]
    if force:
        args.append("--force")
    command_line = command_line_of(["ingest", *args])
    store.check_free(dataset, store_dir, force=force)  # before anything is written
    run = start_run("ingest", name=f"ingest-{dataset}", out_root=out)
    run.t0 = t0  # the run's wall time includes the ingest before it
    # bad input leaves nothing: no dataset, no run directory (record_errors=False)
    with recording(run, quiet, record_errors=False), store.writing(dataset, store_dir, force=force) as writer:
        ds = ingest_sources(
            sources, name=dataset, channel_map=channels, case_column=case_column, resample=resample,
            max_gap=max_gap, sep=sep, decimal=decimal, command_line=command_line, progress=progress(quiet),
        )
        writer.stage(ds)
        run.dataset = {"name": dataset, "sha256": ds.content_sha256()}
        gaps = ds.provenance["gaps_filled"]
        run.metrics = {
            "cases": ds.n_cases,
            "samples": len(ds.table),
            "channels": len(ds.channels),
            "duration_s": sum(c["duration_s"] for c in ds.cases),
            "dt_s": ds.dt,
            "gaps_filled": sum(g["gaps"] for g in gaps.values()),
            "samples_filled": sum(g["samples"] for g in gaps.values()),
            "resampled": ds.provenance["resampling"] is not None,
        }
        run.extra = {"command_line": command_line, "store_path": str(writer.target)}
        run.document = ingest_report(ds)
        final = finish_with_dataset(run, writer, "ok", quiet=quiet)
    if not quiet:
        console.print(
            f"dataset {safe(dataset)}: {ds.n_cases} case(s), {len(ds.table)} samples, {len(ds.channels)} channels "
            f"-> {safe(writer.target)}"
        )
        reason = (ds.provenance["resampling"] or {}).get("reason")
        if reason:
            console.print(f"note: {safe(reason)}")
    say_report(final, quiet)
