"""``tmscal datasets list`` and ``tmscal datasets show NAME``."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from tmscal.cli import options as O
from tmscal.cli.common import console, safe
from tmscal.cli.main import datasets_app
from tmscal.data import store
from tmscal.errors import ArtifactError, NotFoundError
from tmscal.paths import shipped_datasets, store_root

out = Console()


def _case_stats(path: Path, meta: dict) -> list[tuple[int, float]]:
    """``(samples, duration_s)`` per case, from the metadata or else from the table's case and t."""
    cases = meta["cases"]
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
    if all(number(c.get("samples")) and number(c.get("duration_s")) for c in cases):
        return [(c["samples"], c["duration_s"]) for c in cases]
    table = store.read_table(path / "data.parquet", ["case", "t"])
    case, t = table["case"].to_numpy(), table["t"].to_numpy()
    if not len(case):
        return []
    cuts = np.flatnonzero(np.diff(case)) + 1
    starts, stops = np.r_[0, cuts], np.r_[cuts, len(case)]
    return [(int(b - a), float(t[b - 1] - t[a])) for a, b in zip(starts, stops)]


def _where(path: Path) -> str:
    return "shipped" if path.parent.resolve() == shipped_datasets().resolve() else "store"


@datasets_app.command("list")
def list_(store_dir: Path = O.Store) -> None:
    """List the datasets in the store and the shipped ones."""
    damaged: list = []
    found = store.list_datasets(store_dir, damaged)
    table = Table(title="datasets", caption=f"store: {safe(store_root(store_dir))}; shipped: {safe(shipped_datasets())}")
    table.add_column("name", no_wrap=True)
    for col in ("cases", "samples", "channels", "dt (s)", "duration (s)"):
        table.add_column(col, justify="right")
    table.add_column("in")
    for path, meta in found:
        try:
            stats = _case_stats(path, meta)
        except ArtifactError as exc:
            damaged.append((path, str(exc)))
            continue
        table.add_row(
            safe(meta["name"]), str(len(meta["cases"])), str(meta.get("n_samples", sum(s for s, _ in stats))),
            str(len(meta["channels"])), "-" if meta.get("dt") is None else f"{meta['dt']:g}",
            f"{sum(d for _, d in stats):g}", _where(path),
        )
    out.print(table if found else "no datasets (tmscal ingest or tmscal datasets make creates one)")
    for path, message in damaged:
        console.print(f"[yellow]damaged, left out[/yellow]: {safe(message)}")


@datasets_app.command("show")
def show(name: str = typer.Argument(..., help="Dataset name."), store_dir: Path = O.Store) -> None:
    """Show a dataset's channels, units, roles, cases, duration and the gaps filled."""
    path = store.locate(store.check_name(name), store_dir)
    if path is None:
        where = ", ".join(str(p) for p in store.search_path(store_dir))
        raise NotFoundError(f"no dataset {name!r} in {where}; `tmscal datasets list` shows what there is")
    meta = store.read_metadata(path)
    store.verify(path, meta)
    prov = meta.get("provenance", {})
    stats = _case_stats(path, meta)
    if len(stats) != len(meta["cases"]):
        raise ArtifactError(f"{path / 'data.parquet'}: holds {len(stats)} cases, dataset.json lists {len(meta['cases'])}; the dataset is damaged")
    dt = meta.get("dt")
    out.print(f"[bold]{safe(meta['name'])}[/bold]  {safe(path)}")
    if prov.get("layout") == "points":  # a campaign of steady points, one case each
        out.print(f"{len(meta['cases'])} steady points (one case and one sample each; not a time series)")
    else:
        out.print(
            f"{len(meta['cases'])} case(s), {meta.get('n_samples', sum(s for s, _ in stats))} samples, "
            f"{sum(d for _, d in stats):g} s in all, " + ("not uniformly sampled" if dt is None else f"every {dt:g} s")
        )
    if meta.get("content_sha256"):
        out.print(f"content sha256 {safe(meta['content_sha256'])}")

    gaps = prov.get("gaps_filled", {})
    gaps = gaps if isinstance(gaps, dict) else {}
    channels = Table(title="channels")
    for col in ("channel", "unit", "role", "quantity", "source", "recorded in", "interpolation", "samples filled"):
        channels.add_column(col, overflow="fold")
    for c in meta["channels"]:
        channels.add_row(*map(safe, (
            c["name"], c["unit"], c.get("role", ""), c.get("quantity", "") + (" (difference)" if c.get("difference") else ""),
            c.get("source", ""), c.get("source_unit", ""), c.get("interpolation", ""),
            _get(gaps, c["name"], "samples", default=0),
        )))
    out.print(channels)

    attrs = list(dict.fromkeys(k for c in meta["cases"] for k in c if k not in ("label", "source", "samples", "duration_s")))
    if prov.get("layout") == "points" and not attrs:  # a campaign of steady points: no table of a thousand one-sample cases
        labels = [c.get("label", "") for c in meta["cases"]]
        out.print(f"cases: {safe(labels[0])} … {safe(labels[-1])}, one steady point each")
    else:
        cases = Table(title="cases")
        for col in ("case", "label", "source", "samples", "duration (s)", *attrs):
            cases.add_column(safe(col), overflow="fold")
        for i, (c, (n, d)) in enumerate(zip(meta["cases"], stats)):
            cases.add_row(str(i), safe(c.get("label", "")), safe(c.get("source", "")), safe(n),
                          safe(f"{d:g}" if isinstance(d, (int, float)) else d), *(safe(c.get(a, "")) for a in attrs))
        out.print(cases)

    counts = [(_get(gaps, k, "gaps"), _get(gaps, k, "samples")) for k in gaps]
    if counts and all(isinstance(a, int) and isinstance(b, int) for a, b in counts):
        out.print(f"gaps filled: {sum(a for a, _ in counts)} gaps, {sum(b for _, b in counts)} samples")
    else:
        out.print("gaps filled: none" if not gaps else f"gaps filled: {safe(gaps)}")
    resampling = prov.get("resampling")
    if isinstance(resampling, dict) and isinstance(resampling.get("step"), (int, float)):
        reason = resampling.get("reason")
        out.print(f"resampled on a {resampling['step']:g} s step" + (f" ({safe(reason)})" if reason else ""))
    for s in prov.get("sources", []) if isinstance(prov.get("sources"), list) else []:
        if isinstance(s, dict):
            out.print(f"source {safe(s.get('path', s.get('file')))}  sha256 {safe(s.get('sha256'))}")
    if prov.get("command_line"):
        out.print(f"command: {safe(prov['command_line'])}")


def _get(table, key, field, default=""):
    """``table[key][field]`` of provenance that may have been edited; ``default`` when absent."""
    entry = table.get(key) if isinstance(table, dict) else None
    return entry.get(field, default) if isinstance(entry, dict) else default
