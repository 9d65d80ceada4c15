"""``tmscal datasets list`` and ``tmscal datasets show NAME``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import typer
from rich.console import Console
from rich.table import Table

from tmscal.cli import options as O
from tmscal.cli.main import datasets_app
from tmscal.data import store
from tmscal.errors import NotFoundError
from tmscal.paths import shipped_datasets, store_root

out = Console()


def _case_stats(path: Path, meta: dict) -> list[tuple[int, float]]:
    """``(samples, duration_s)`` per case, from the metadata or else from the table's case and t."""
    cases = meta["cases"]
    if all("samples" in c and "duration_s" in c for c in cases):
        return [(c["samples"], c["duration_s"]) for c in cases]
    table = pq.read_table(path / "data.parquet", columns=["case", "t"])
    case, t = table.column("case").to_numpy(), table.column("t").to_numpy()
    cuts = np.flatnonzero(np.diff(case)) + 1
    starts, stops = np.r_[0, cuts], np.r_[cuts, len(case)]
    return [(int(b - a), float(t[b - 1] - t[a])) for a, b in zip(starts, stops)]


def _where(path: Path) -> str:
    return "shipped" if path.parent.resolve() == shipped_datasets().resolve() else "store"


@datasets_app.command("list")
def list_(store_dir: Path = O.Store) -> None:
    """List the datasets in the store and the shipped ones."""
    found = store.list_datasets(store_dir)
    table = Table(title="datasets", caption=f"store: {store_root(store_dir)}; shipped: {shipped_datasets()}")
    table.add_column("name", no_wrap=True)
    for col in ("cases", "samples", "channels", "dt (s)", "duration (s)"):
        table.add_column(col, justify="right")
    table.add_column("in")
    for path, meta in found:
        stats = _case_stats(path, meta)
        table.add_row(
            meta["name"], str(len(meta["cases"])), str(meta.get("n_samples", sum(s for s, _ in stats))),
            str(len(meta["channels"])), "-" if meta.get("dt") is None else f"{meta['dt']:g}",
            f"{sum(d for _, d in stats):g}", _where(path),
        )
    out.print(table if found else "no datasets (tmscal ingest or tmscal datasets make creates one)")


@datasets_app.command("show")
def show(name: str = typer.Argument(..., help="Dataset name."), store_dir: Path = O.Store) -> None:
    """Show a dataset's channels, units, roles, cases, duration and the gaps filled."""
    path = store.locate(store.check_name(name), store_dir)
    if path is None:
        where = ", ".join(str(p) for p in store.search_path(store_dir))
        raise NotFoundError(f"no dataset {name!r} in {where}; `tmscal datasets list` shows what there is")
    meta = store.read_metadata(path)
    prov = meta.get("provenance", {})
    stats = _case_stats(path, meta)
    dt = meta.get("dt")
    out.print(f"[bold]{meta['name']}[/bold]  {path}")
    out.print(
        f"{len(meta['cases'])} case(s), {meta.get('n_samples', sum(s for s, _ in stats))} samples, "
        f"{sum(d for _, d in stats):g} s in all, " + ("not uniformly sampled" if dt is None else f"every {dt:g} s")
    )
    if meta.get("content_sha256"):
        out.print(f"content sha256 {meta['content_sha256']}")

    gaps = prov.get("gaps_filled", {})
    channels = Table(title="channels")
    for col in ("channel", "unit", "role", "quantity", "source", "recorded in", "interpolation", "samples filled"):
        channels.add_column(col, overflow="fold")
    for c in meta["channels"]:
        channels.add_row(
            c["name"], c["unit"], c["role"], c.get("quantity", "") + (" (difference)" if c.get("difference") else ""),
            c.get("source", ""), c.get("source_unit", ""), c.get("interpolation", ""),
            str(gaps.get(c["name"], {}).get("samples", 0)),
        )
    out.print(channels)

    attrs = list(dict.fromkeys(k for c in meta["cases"] for k in c if k not in ("label", "source", "samples", "duration_s")))
    cases = Table(title="cases")
    for col in ("case", "label", "source", "samples", "duration (s)", *attrs):
        cases.add_column(col, overflow="fold")
    for i, (c, (n, d)) in enumerate(zip(meta["cases"], stats)):
        cases.add_row(str(i), str(c.get("label", "")), str(c.get("source", "")), str(n), f"{d:g}",
                      *(str(c.get(a, "")) for a in attrs))
    out.print(cases)

    total = sum(g["samples"] for g in gaps.values())
    out.print(f"gaps filled: {sum(g['gaps'] for g in gaps.values())} gaps, {total} samples" if gaps else "gaps filled: none")
    if prov.get("resampling"):
        out.print(f"resampled on a {prov['resampling']['step']:g} s step"
                  + (f" ({prov['resampling']['reason']})" if prov["resampling"].get("reason") else ""))
    for s in prov.get("sources", []):
        out.print(f"source {s.get('path', s.get('file'))}  sha256 {s.get('sha256')}")
    if prov.get("command_line"):
        out.print(f"command: {prov['command_line']}")
