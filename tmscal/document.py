"""The report document: what a run shows, as plain data the library builds.

Library code describes a report as sections of text, tables and figure specifications with
their numbers; :mod:`tmscal.report` renders a document to HTML and SVG, and never recomputes.
A document saves as ``report.json`` plus ``figures.npz`` (the arrays), so ``tmscal report
RUN_DIR`` can re-render a run from its artifacts alone.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from tmscal.data.atomic import atomic_path, write_json
from tmscal.errors import ArtifactError

SCHEMA = "tmscal.report-document"
SCHEMA_VERSION = 1


@dataclass
class Series:
    """One plotted series: ``x`` and ``y`` of equal length; ``style`` is line, step, scatter or dashed."""

    label: str
    x: np.ndarray
    y: np.ndarray
    style: str = "line"


@dataclass
class Panel:
    """One axes of a line figure; panels of a figure share the x axis."""

    ylabel: str
    series: list[Series] = field(default_factory=list)
    band: tuple[float, float] | None = None


@dataclass
class LineFigure:
    title: str
    xlabel: str
    panels: list[Panel]
    kind: str = "lines"


@dataclass
class BarFigure:
    """Grouped bars: ``groups`` maps a legend label to one value per category."""

    title: str
    ylabel: str
    categories: list[str]
    groups: dict[str, list[float]]
    log: bool = False
    kind: str = "bars"


@dataclass
class HeatmapFigure:
    """A matrix with row and column labels (for example a correlation matrix)."""

    title: str
    row_labels: list[str]
    col_labels: list[str]
    values: np.ndarray
    vmin: float | None = None
    vmax: float | None = None
    kind: str = "heatmap"


@dataclass
class Table:
    """A table of ``rows`` (lists of str / number / None) under ``columns``."""

    title: str
    columns: list[str]
    rows: list[list]
    note: str = ""


@dataclass
class Section:
    title: str
    text: list[str] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list = field(default_factory=list)
    code: list[str] = field(default_factory=list)


@dataclass
class Document:
    """A whole report: a title, a status badge and sections in order."""

    title: str
    sections: list[Section] = field(default_factory=list)

    def section(self, title: str, *text: str) -> Section:
        s = Section(title=title, text=list(text))
        self.sections.append(s)
        return s

    # -- persistence ----------------------------------------------------------
    def save(self, directory: str | Path) -> None:
        """Write ``report.json`` and ``figures.npz`` into ``directory``."""
        directory = Path(directory)
        arrays: dict[str, np.ndarray] = {}

        def stash(a) -> str:
            key = f"a{len(arrays)}"
            arrays[key] = np.asarray(a, dtype=float)
            return key

        def fig_json(fig) -> dict:
            if isinstance(fig, LineFigure):
                return {
                    "kind": "lines",
                    "title": fig.title,
                    "xlabel": fig.xlabel,
                    "panels": [
                        {
                            "ylabel": p.ylabel,
                            "band": list(p.band) if p.band else None,
                            "series": [
                                {"label": s.label, "x": stash(s.x), "y": stash(s.y), "style": s.style} for s in p.series
                            ],
                        }
                        for p in fig.panels
                    ],
                }
            if isinstance(fig, HeatmapFigure):
                d = asdict(fig)
                d["values"] = stash(fig.values)
                return d
            if isinstance(fig, BarFigure):
                return {**asdict(fig), "groups": {k: [_num(v) for v in vals] for k, vals in fig.groups.items()}}
            raise TypeError(f"not a figure: {fig!r}")

        doc = {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "title": self.title,
            "sections": [
                {
                    "title": s.title,
                    "text": s.text,
                    "code": s.code,
                    "tables": [
                        {"title": t.title, "columns": t.columns, "rows": [[_cell(c) for c in r] for r in t.rows], "note": t.note}
                        for t in s.tables
                    ],
                    "figures": [fig_json(f) for f in s.figures],
                }
                for s in self.sections
            ],
        }
        directory.mkdir(parents=True, exist_ok=True)
        with atomic_path(directory / "figures.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **arrays)
        write_json(directory / "report.json", doc)

    @classmethod
    def load(cls, directory: str | Path) -> "Document":
        """Read a document saved by :meth:`save`."""
        directory = Path(directory)
        try:
            doc = json.loads((directory / "report.json").read_text())
            arrays = dict(np.load(directory / "figures.npz"))
        except (OSError, ValueError) as exc:
            raise ArtifactError(f"{directory}: cannot read the report document ({exc})") from None
        if doc.get("schema") != SCHEMA:
            raise ArtifactError(f"{directory / 'report.json'}: schema {doc.get('schema')!r}, expected {SCHEMA!r}")
        if doc.get("schema_version", 0) > SCHEMA_VERSION:
            raise ArtifactError(f"{directory / 'report.json'}: schema_version {doc['schema_version']} is newer than this tmscal reads")

        def fig(d):
            if d["kind"] == "lines":
                return LineFigure(
                    d["title"],
                    d["xlabel"],
                    [
                        Panel(
                            p["ylabel"],
                            [Series(s["label"], arrays[s["x"]], arrays[s["y"]], s["style"]) for s in p["series"]],
                            tuple(p["band"]) if p["band"] else None,
                        )
                        for p in d["panels"]
                    ],
                )
            if d["kind"] == "heatmap":
                return HeatmapFigure(d["title"], d["row_labels"], d["col_labels"], arrays[d["values"]], d["vmin"], d["vmax"])
            if d["kind"] == "bars":
                return BarFigure(d["title"], d["ylabel"], d["categories"], d["groups"], d["log"])
            raise ArtifactError(f"{directory / 'report.json'}: unknown figure kind {d['kind']!r}")

        return cls(
            title=doc["title"],
            sections=[
                Section(
                    s["title"],
                    s["text"],
                    [Table(t["title"], t["columns"], t["rows"], t["note"]) for t in s["tables"]],
                    [fig(f) for f in s["figures"]],
                    s.get("code", []),
                )
                for s in doc["sections"]
            ],
        )


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else None


def _cell(c):
    if isinstance(c, (bool, np.bool_)):
        return bool(c)
    if isinstance(c, (int, np.integer)):
        return int(c)
    if isinstance(c, (float, np.floating)):
        return _num(c)
    return c if c is None else str(c)
