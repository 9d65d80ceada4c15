"""Run reports and overview pages as self-contained HTML (Jinja2 with autoescape on).

A run's ``index.html`` is rendered from its ``summary.json`` and, when present, the report
document saved in ``artifacts/`` (``report.json`` + ``figures.npz``); nothing is recomputed,
so rendering a run directory twice gives the same bytes. Every string from a run (channel
names, recipe text, table cells) is escaped; the only markup inserted unescaped is the SVG
that :mod:`tmscal.report.figures` draws. A page references nothing outside itself but the
run's own artifacts (relative links), and its Content-Security-Policy forbids any load.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from urllib.parse import quote

import jinja2
from markupsafe import Markup

from tmscal import __version__
from tmscal.data.atomic import write_text
from tmscal.document import Document, Table
from tmscal.errors import ArtifactError, NotFoundError
from tmscal.report.figures import figure_svg
from tmscal.report.format import MISSING, flatten, format_duration, format_number, format_timestamp, format_value
from tmscal.runs import load_summary

_STATUS_LABELS = {"ok": "ok", "acceptance_failed": "acceptance failed", "degraded": "degraded", "error": "error"}

_env = jinja2.Environment(
    loader=jinja2.PackageLoader("tmscal.report", "templates"),
    autoescape=True,
    undefined=jinja2.StrictUndefined,
    trim_blocks=True,
    lstrip_blocks=True,
)


def render_run(run_dir: str | Path) -> Path:
    """Write ``run_dir/index.html`` from the run's ``summary.json`` and artifacts.

    Parameters
    ----------
    run_dir : path
        A run directory, ``reports/<name>/<timestamp>`` (or its ``latest`` link).

    Returns
    -------
    Path
        The written ``index.html``.

    Raises
    ------
    NotFoundError
        ``run_dir`` holds no ``summary.json``.
    ArtifactError
        ``summary.json`` or the saved report document cannot be read.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise NotFoundError(f"{run_dir}: no such run directory (reports/<name>/<timestamp>/)")
    summary = load_summary(run_dir)
    artifacts = run_dir / "artifacts"
    document = Document.load(artifacts) if (artifacts / "report.json").is_file() else None
    out = run_dir / "index.html"
    write_text(out, render_document(summary, document, run_files(run_dir)))
    return out


def render_document(summary: dict, document: Document | None = None, files: list[tuple[str, int]] = ()) -> str:
    """The HTML of one run report.

    Parameters
    ----------
    summary : dict
        The run's ``summary.json``.
    document : Document or None
        The report document; without one the page shows the metrics and provenance only.
    files : list of (str, int)
        The run's files to link, as paths relative to the run directory and sizes in bytes
        (see :func:`run_files`).
    """
    status = str(summary.get("status") or "unknown")
    sections = _sections(document) if document is not None else []
    acceptance = [_verdict(v) for v in summary.get("acceptance") or []]
    name = _run_name(summary)
    command = summary.get("command") or "run"
    context = {
        "tmscal_version": __version__,
        "title": document.title if document is not None else f"{command} \u00b7 {name}",
        "command": command,
        "status": status,
        "status_label": _status_label(status),
        "status_class": _status_class(status),
        "message": summary.get("message") or "",
        "warnings": _warnings(summary),
        "meta": _meta(summary),
        "metrics": [_metric(k, v) for k, v in flatten(summary.get("metrics") or {})],
        "acceptance": acceptance,
        "contents": [
            *([("acceptance", "Acceptance")] if acceptance else []),
            *((s["anchor"], s["title"]) for s in sections),
            ("metrics", "All metrics"),
            ("provenance", "Provenance"),
        ],
        "sections": sections,
        "prov": _provenance(summary, files),
    }
    return _env.get_template("run.html").render(context)


def render_index(out_path: str | Path, runs: list[dict], title: str = "tmscal quickstart") -> Path:
    """Write an overview page linking each run's report with its status.

    Parameters
    ----------
    out_path : path
        The page to write (for example ``reports/quickstart/index.html``).
    runs : list of dict
        One per run, in the order shown: ``name`` and ``status`` (ok / acceptance_failed /
        error / skipped); the report as ``run_dir`` (its directory, linked relative to the
        page) or ``href`` (a relative link), or neither for a run that wrote none; optionally
        ``command``, ``exit_code``, ``wall_s`` and ``note``.

    Returns
    -------
    Path
        ``out_path``.

    Raises
    ------
    ValueError
        An ``href`` that is not a relative link.
    """
    out_path = Path(out_path)
    rows = [_index_row(r, out_path.parent) for r in runs]
    statuses = [str(r.get("status")) for r in runs]
    counted = [s for s in statuses if s != "skipped"]
    if all(s == "ok" for s in counted):
        overall = "ok"
    elif any(s not in ("ok", "acceptance_failed", "degraded") for s in counted):
        overall = "error"
    elif "degraded" in counted:
        overall = "degraded"
    else:
        overall = "acceptance_failed"
    tally = [f"{len(runs)} run{'s' if len(runs) != 1 else ''}"]
    order = [*_STATUS_LABELS, "skipped", *sorted(set(statuses) - set(_STATUS_LABELS) - {"skipped"})]
    tally += [f"{statuses.count(s)} {_status_label(s)}" for s in order if s in statuses]
    html = _env.get_template("index.html").render(
        tmscal_version=__version__, title=title, runs=rows, tally=tally,
        show_exit=any("exit_code" in r for r in runs),
        overall_class=overall, overall_label="all ok" if overall == "ok" else _status_label(overall),
    )
    write_text(out_path, html)
    return out_path


def _index_row(run: dict, page_dir: Path) -> dict:
    href = run.get("href")
    if run.get("run_dir") is not None:
        href = Path(os.path.relpath(Path(run["run_dir"]) / "index.html", start=page_dir)).as_posix()
    elif href is not None and ("://" in href or href.startswith("/")):
        raise ValueError(f"run {run.get('name')!r}: href {href!r} is not a relative link")
    status = str(run.get("status") or "unknown")
    return {
        "name": str(run["name"]),
        "href": None if href is None else quote(href, safe="/%#"),
        "command": run.get("command") or MISSING,
        "status_label": _status_label(status),
        "status_class": _status_class(status),
        "exit_code": run.get("exit_code", MISSING),
        "wall": format_duration(run.get("wall_s")),
        "note": run.get("note") or "",
    }


def _warnings(summary: dict) -> list[dict]:
    """The run's warnings as ``{code, message, degrades}`` (malformed entries shown as text)."""
    out = []
    for w in summary.get("warnings") or []:
        if isinstance(w, dict):
            out.append({"code": str(w.get("code", "")), "message": str(w.get("message", "")), "degrades": bool(w.get("degrades", True))})
        else:
            out.append({"code": "", "message": str(w), "degrades": True})
    return out


def _status_label(status: str) -> str:
    return _STATUS_LABELS.get(status, status)


def _status_class(status: str) -> str:
    return status if status in _STATUS_LABELS or status == "skipped" else "unknown"


def run_files(run_dir: str | Path) -> list[tuple[str, int]]:
    """``summary.json`` and the files under ``artifacts/``, as ``(relative posix path, bytes)``."""
    run_dir = Path(run_dir)
    root = run_dir / "artifacts"
    files = [p for p in root.rglob("*") if p.is_file() and not any(part.startswith(".") for part in p.relative_to(root).parts)]
    listed = sorted((p.relative_to(run_dir).as_posix(), p.stat().st_size) for p in files)
    summary = run_dir / "summary.json"
    return [("summary.json", summary.stat().st_size), *listed] if summary.is_file() else listed


# -- context building -------------------------------------------------------------------------
def _run_name(summary: dict) -> str:
    recipe, dataset = summary.get("recipe"), summary.get("dataset")
    if recipe and recipe.get("name"):
        return str(recipe["name"])
    if dataset and dataset.get("name"):
        return f"{summary.get('command') or 'run'}-{dataset['name']}"
    return str(summary.get("command") or "run")


def _meta(summary: dict) -> list[str]:
    recipe, dataset = summary.get("recipe"), summary.get("dataset")
    items = []
    if recipe:
        items.append(f"recipe {recipe.get('name', MISSING)}")
    if dataset:
        items.append(f"dataset {dataset.get('name', MISSING)}")
    items.append(f"started {format_timestamp(summary.get('started'))}")
    items.append(f"wall time {format_duration(summary.get('wall_s'))}")
    return items


def _exact(v) -> str:
    """The full value behind a rounded one, for a tooltip; empty when nothing was rounded."""
    if isinstance(v, float) and float(format_number(v)) != v:
        return repr(v)
    return ""


def _metric(key: str, value) -> dict:
    return {"key": key, "text": format_value(value), "exact": _exact(value)}


def _verdict(v: dict) -> dict:
    """One acceptance rule's outcome, ``{metric, rule, value, passed}`` as the recipe check writes it."""
    return {"metric": str(v.get("metric", MISSING)), "rule": str(v.get("rule", MISSING)), **_cell(v.get("value")),
            "passed": bool(v.get("passed"))}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _cell(v) -> dict:
    if v is None:
        return {"text": MISSING, "cls": "missing", "exact": ""}
    return {"text": format_value(v), "cls": "num" if _is_number(v) else "", "exact": _exact(v)}


def _table(table: Table, number: int) -> dict:
    for i, row in enumerate(table.rows, start=1):
        if len(row) != len(table.columns):
            raise ArtifactError(f"table {table.title!r}: row {i} has {len(row)} cells for {len(table.columns)} columns")
    numeric = [
        any(_is_number(r[j]) for r in table.rows) and all(r[j] is None or _is_number(r[j]) for r in table.rows)
        for j in range(len(table.columns))
    ]
    return {
        "number": number,
        "title": table.title,
        "columns": [{"name": c, "numeric": n} for c, n in zip(table.columns, numeric)],
        "rows": [[_cell(v) for v in row] for row in table.rows],
        "note": table.note,
    }


def _sections(document: Document) -> list[dict]:
    out, n_tables, n_figures = [], 0, 0
    for i, s in enumerate(document.sections, start=1):
        tables, figures = [], []
        for t in s.tables:
            n_tables += 1
            tables.append(_table(t, n_tables))
        for f in s.figures:
            n_figures += 1
            figures.append({
                "number": n_figures,
                "anchor": f"figure-{n_figures}",
                "title": f.title,
                "svg": Markup(figure_svg(f, id_prefix=f"f{n_figures}-")),
            })
        out.append({"anchor": f"section-{i}", "title": s.title, "text": s.text, "code": s.code, "tables": tables, "figures": figures})
    return out


def _size(n: int) -> str:
    if n < 1000:
        return f"{n} B"
    for unit in ("kB", "MB", "GB"):
        n /= 1000
        if n < 1000 or unit == "GB":
            return f"{format_number(n, 3)} {unit}"


def _provenance(summary: dict, files: list[tuple[str, int]]) -> dict:
    recipe, dataset = summary.get("recipe"), summary.get("dataset")
    seed = summary.get("seed")
    wall = summary.get("wall_s")
    return {
        "command": summary.get("command") or MISSING,
        "command_line": summary.get("command_line") or MISSING,
        "started": format_timestamp(summary.get("started")),
        "wall": format_duration(wall),
        "wall_exact": repr(float(wall)) if _is_number(wall) else "",
        "seed": "none" if seed is None else str(seed),
        "tmscal_version": summary.get("tmscal_version") or MISSING,
        "versions": [(k, str(v)) for k, v in (summary.get("versions") or {}).items()],
        "recipe": None if not recipe else {
            "name": recipe.get("name") or MISSING,
            "path": recipe.get("path") or MISSING,
            "sha256": recipe.get("sha256") or MISSING,
            "text": recipe.get("text") or "",
        },
        "dataset": None if not dataset else {"name": dataset.get("name") or MISSING, "sha256": dataset.get("sha256") or MISSING},
        "resolved": json.dumps(summary["recipe_resolved"], indent=2) if summary.get("recipe_resolved") else "",
        "files": [{"name": name, "href": quote(name), "size": _size(size)} for name, size in files],
    }
