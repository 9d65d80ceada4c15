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
        """Read a document saved by :meth:`save`, checked key by key.

        Raises
        ------
        ArtifactError
            ``report.json`` or ``figures.npz`` unreadable, or a key missing or of the wrong
            type, or a figure naming an array that is not there, naming the file and the key.
        """
        directory = Path(directory)
        file = directory / "report.json"
        try:
            doc = json.loads(file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise ArtifactError(f"{file}: cannot read the report document ({exc})") from None
        arrays = read_npz(directory / "figures.npz")
        r = _Reader(file, arrays)
        r.check(doc, "", dict)
        if doc.get("schema") != SCHEMA:
            raise ArtifactError(f"{file}: schema {doc.get('schema')!r}, expected {SCHEMA!r}")
        version = r.need(doc, "schema_version", int)
        if version > SCHEMA_VERSION:
            raise ArtifactError(f"{file}: schema_version {version} is newer than this tmscal reads")
        sections = []
        for i, sd in enumerate(r.need(doc, "sections", list)):
            where = f"sections[{i}]"
            r.check(sd, where, dict)
            tables = []
            for j, td in enumerate(r.need(sd, "tables", list, where)):
                tw = f"{where}.tables[{j}]"
                r.check(td, tw, dict)
                columns = r.strings(td, "columns", tw)
                rows = r.need(td, "rows", list, tw)
                for k, row in enumerate(rows):
                    r.check(row, f"{tw}.rows[{k}]", list)
                    bad = next((c for c in row if not (c is None or isinstance(c, (str, int, float, bool)))), _NONE)
                    if bad is not _NONE:
                        raise ArtifactError(f"{file}: key '{tw}.rows[{k}]' holds {type(bad).__name__}, expected text or numbers")
                tables.append(Table(r.need(td, "title", str, tw), columns, rows, r.need(td, "note", str, tw)))
            figures = [r.figure(fd, f"{where}.figures[{j}]") for j, fd in enumerate(r.need(sd, "figures", list, where))]
            sections.append(Section(r.need(sd, "title", str, where), r.strings(sd, "text", where), tables, figures,
                                    r.strings(sd, "code", where, optional=True)))
        return cls(title=r.need(doc, "title", str), sections=sections)


_NONE = object()


def read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` (never with pickle); :class:`ArtifactError` if it cannot be read."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except FileNotFoundError:
        raise ArtifactError(f"{path}: missing") from None
    except Exception as exc:  # BadZipFile, zlib.error, EOFError, ValueError (object arrays), OSError
        raise ArtifactError(f"{path}: not a readable .npz archive ({type(exc).__name__}: {exc})") from None


class _Reader:
    """Typed access to a loaded ``report.json``, raising :class:`ArtifactError` with the key's path."""

    _TYPES = {str: "a string", int: "an integer", float: "a number", bool: "true/false", list: "a list", dict: "an object"}

    def __init__(self, file: Path, arrays: dict):
        self.file, self.arrays = file, arrays

    def fail(self, key: str, what: str):
        raise ArtifactError(f"{self.file}: key {key!r} {what}")

    def check(self, value, key: str, types):
        """``value`` (at ``key``) if it has one of ``types`` (``float`` takes integers too)."""
        types = types if isinstance(types, tuple) else (types,)
        ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
        ok = ok or (float in types and isinstance(value, int) and not isinstance(value, bool))
        if not ok:
            expected = " or ".join("null" if t is type(None) else self._TYPES[t] for t in types)
            self.fail(key or "(top level)", f"is {type(value).__name__}, expected {expected}")
        return value

    def need(self, d, key: str, types, where: str = "", optional: bool = False, default=None):
        """``d[key]`` checked against ``types`` (``d`` is an object already checked)."""
        full = f"{where}.{key}" if where else key
        if key not in d:
            if optional:
                return default
            self.fail(full, "is missing")
        return self.check(d[key], full, types)

    def strings(self, d, key: str, where: str, optional: bool = False) -> list[str]:
        items = self.need(d, key, list, where, optional=optional, default=[])
        if not all(isinstance(v, str) for v in items):
            self.fail(f"{where}.{key}", "must be a list of strings")
        return items

    def array(self, d, key: str, where: str) -> np.ndarray:
        name = self.need(d, key, str, where)
        if name not in self.arrays:
            self.fail(f"{where}.{key}", f"names array {name!r}, which figures.npz does not hold")
        a = self.arrays[name]
        if a.dtype.kind not in "fiub":
            self.fail(f"{where}.{key}", f"names array {name!r} of {a.dtype}, expected numbers")
        return a

    def number(self, d, key: str, where: str):
        v = self.need(d, key, (int, float, type(None)), where, optional=True)
        return None if v is None else float(v)

    def figure(self, d, where: str):
        self.check(d, where, dict)
        kind = self.need(d, "kind", str, where)
        title = self.need(d, "title", str, where)
        if kind == "lines":
            panels = []
            for i, pd_ in enumerate(self.need(d, "panels", list, where)):
                pw = f"{where}.panels[{i}]"
                self.check(pd_, pw, dict)
                band = self.need(pd_, "band", (list, type(None)), pw, optional=True)
                if band is not None and (len(band) != 2 or not all(b is None or isinstance(b, (int, float)) and not isinstance(b, bool) for b in band)):
                    self.fail(f"{pw}.band", "must be [lower, upper] (numbers or null)")
                series = []
                for j, sd in enumerate(self.need(pd_, "series", list, pw)):
                    sw = f"{pw}.series[{j}]"
                    self.check(sd, sw, dict)
                    x, y = self.array(sd, "x", sw), self.array(sd, "y", sw)
                    if x.size != y.size:
                        self.fail(sw, f"has x of {x.size} values and y of {y.size}")
                    series.append(Series(self.need(sd, "label", str, sw), x, y, self.need(sd, "style", str, sw)))
                panels.append(Panel(self.need(pd_, "ylabel", str, pw), series, tuple(band) if band else None))
            return LineFigure(title, self.need(d, "xlabel", str, where), panels)
        if kind == "heatmap":
            values = self.array(d, "values", where)
            rows, cols = self.strings(d, "row_labels", where), self.strings(d, "col_labels", where)
            if values.shape != (len(rows), len(cols)):
                self.fail(f"{where}.values", f"has shape {values.shape}, the labels say ({len(rows)}, {len(cols)})")
            return HeatmapFigure(title, rows, cols, values, self.number(d, "vmin", where), self.number(d, "vmax", where))
        if kind == "bars":
            categories = self.strings(d, "categories", where)
            groups = self.need(d, "groups", dict, where)
            for name, values in groups.items():
                if not isinstance(values, list) or len(values) != len(categories) or not all(
                        v is None or isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
                    self.fail(f"{where}.groups.{name}", f"must be a list of {len(categories)} numbers (or null)")
            return BarFigure(title, self.need(d, "ylabel", str, where), categories, groups,
                             self.need(d, "log", bool, where, optional=True, default=False))
        self.fail(f"{where}.kind", f"is {kind!r}, not one of lines, heatmap, bars")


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
