"""``tmscal engines list`` and ``tmscal engines show NAME``: the engine store (:mod:`tmscal.engines`)."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from tmscal import engines
from tmscal.cli import options as O
from tmscal.cli.main import app

out = Console()
engines_app = typer.Typer(help="List and show the identified engines and their calibrations.", no_args_is_help=True)
app.add_typer(engines_app, name="engines")


def _figures(entry: engines.Entry) -> str:
    v = entry.meta.get("validation") or {}
    parts = [f"{k.replace('rmse_', '').replace('_K', '')} {val:.3g} K" for k, val in v.items() if isinstance(val, (int, float))]
    return ", ".join(parts)


@engines_app.command("list")
def list_(store_dir: Path = O.Store) -> None:
    """List the engines in the store and the shipped ones, with their newest entry of each kind."""
    names = engines.list_engines(store_dir)
    if not names:
        out.print(f"no engines in {engines.root(store_dir)} (tmscal identify with kind = \"greybox\" registers one)")
        return
    table = Table(title="engines", caption=f"store: {engines.root(store_dir)}")
    for col in ("name", "entries", "newest", "source", "validation"):
        table.add_column(col)
    for name in names:
        es = engines.entries(name, store_dir)
        kinds = sorted({e.kind for e in es})
        newest = ", ".join(f"{k} v{max(e.version for e in es if e.kind == k)}" for k in kinds)
        last = es[-1]
        src = last.meta.get("source", {})
        table.add_row(name, str(len(es)), newest, f"{src.get('recipe', '')} on {src.get('dataset', {}).get('name', '')}",
                      _figures(last))
    out.print(table)


@engines_app.command("show")
def show(name: str = typer.Argument(..., help="Engine name."), store_dir: Path = O.Store,
         as_json: bool = typer.Option(False, "--json", help="Print the entries as JSON.")) -> None:
    """Show every entry of an engine (kind, version, file, when, from what) and the newest model's parameters."""
    es = engines.entries(name, store_dir)
    if as_json:
        typer.echo(json.dumps([{"kind": e.kind, "version": e.version, "file": str(e.file), **e.meta} for e in es], indent=2))
        return
    table = Table(title=f"engine {name}")
    for col in ("kind", "version", "created", "file", "source", "figures"):
        table.add_column(col)
    for e in es:
        src = e.meta.get("source", {})
        table.add_row(e.kind, str(e.version), e.meta.get("created", ""), e.file.name,
                      f"{src.get('command', '')} {src.get('recipe', '')} {src.get('dataset', {}).get('name', '')}".strip(),
                      _figures(e))
    out.print(table)
    models = [e for e in es if e.kind == "model"]
    if models:
        newest = max(models, key=lambda e: e.version)
        pfile = newest.file.with_name(newest.file.stem + ".parameters.json")
        if pfile.is_file():
            payload = json.loads(pfile.read_text())["payload"]
            pt = Table(title=f"model v{newest.version} parameters ({pfile.name})")
            for col in ("parameter", "value", "± 95 %", "unit", "identifiable"):
                pt.add_column(col)
            for k, p in payload["parameters"].items():
                pt.add_row(k, f"{p['value']:.5g}", "-" if p.get("ci95") is None else f"{p['ci95']:.3g}",
                           payload["units"].get(k, ""), "yes" if p.get("identifiable") else "no")
            out.print(pt)
