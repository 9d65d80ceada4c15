"""The report of an ingest: what came in, from where, and what was done to it.

Builds a :class:`tmscal.document.Document` (rendered by :mod:`tmscal.report`): the sources
with their sha256, a table of channels with units and roles, the cases, the gaps filled, the
resampling done, and plots of every channel (up to :data:`MAX_PLOTTED`) in a few cases.
"""

from __future__ import annotations

import numpy as np

from tmscal.data.dataset import Dataset
from tmscal.document import Document, LineFigure, Panel, Section, Series, Table

PLOTTED_CASES = 3
MAX_PLOTTED = 12
PANELS_PER_FIGURE = 6
MAX_POINTS = 2000
MAX_CASE_ROWS = 50


def _plotted_cases(n_cases: int) -> list[int]:
    """The first, middle and last case (fewer when there are fewer)."""
    return sorted({0, n_cases // 2, n_cases - 1})[:PLOTTED_CASES] if n_cases else []


def _decimate(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    stride = max(1, int(np.ceil(len(x) / MAX_POINTS)))
    return x[::stride], y[::stride]


def ingest_report(ds: Dataset) -> Document:
    """The report document of an ingested dataset.

    Parameters
    ----------
    ds : Dataset
        As returned by :func:`tmscal.data.ingest.ingest`.

    Returns
    -------
    Document
    """
    prov = ds.provenance
    table = ds.table
    n = len(table)
    duration = sum(c.get("duration_s", 0.0) for c in ds.cases)
    doc = Document(title=f"Ingest of dataset {ds.name}")

    summary = doc.section(
        "Dataset",
        f"{ds.n_cases} case(s), {n} samples, {len(ds.channels)} channels, {duration:g} s recorded in all; "
        + (f"sampled every {ds.dt:g} s." if ds.dt else "not uniformly sampled."),
        f"Command: {prov.get('command_line') or 'library call'}",
    )
    summary.tables.append(Table(
        "Sources",
        ["file", "format", "bytes", "sha256", "cases"],
        [[s["path"], s["format"], s["bytes"], s["sha256"], _span(s["cases"])] for s in prov.get("sources", [])],
        note=_map_note(prov.get("channel_map")),
    ))

    gaps = prov.get("gaps_filled", {})
    values = {c.name: table[c.name].to_numpy() for c in ds.channels}
    channels = doc.section("Channels", "Values are in the canonical unit of each channel's quantity.")
    channels.tables.append(Table(
        "Channels",
        ["channel", "role", "unit", "quantity", "source", "recorded in", "interpolation", "min", "max", "filled"],
        [
            [c.name, c.role, c.unit, c.quantity + (" (difference)" if c.difference else ""), c.source,
             c.source_unit, c.interpolation, float(np.min(values[c.name])) if n else None,
             float(np.max(values[c.name])) if n else None, gaps.get(c.name, {}).get("samples", 0)]
            for c in ds.channels
        ],
    ))

    attrs = list(dict.fromkeys(k for c in ds.cases for k in c if k not in ("label", "source", "samples", "duration_s")))
    cases = doc.section("Cases")
    cases.tables.append(Table(
        "Cases",
        ["case", "label", "source", "samples", "duration (s)", *attrs],
        [[i, c["label"], c["source"], c.get("samples"), c.get("duration_s"), *(c.get(a) for a in attrs)]
         for i, c in enumerate(ds.cases[:MAX_CASE_ROWS])],
        note=f"The first {MAX_CASE_ROWS} of {ds.n_cases} cases." if ds.n_cases > MAX_CASE_ROWS else "",
    ))

    filled = doc.section("Gaps filled", _gap_text(gaps, prov.get("max_gap")))
    if gaps:
        filled.tables.append(Table(
            "Gaps filled", ["channel", "gaps", "samples"], [[k, g["gaps"], g["samples"]] for k, g in gaps.items()]
        ))

    resampling = prov.get("resampling")
    resampled = doc.section(
        "Resampling",
        "Not resampled: every channel is on the time base it was recorded on." if not resampling else
        f"Every channel resampled on a {resampling['step']:g} s step: upsampling interpolates linearly "
        f"(hold channels take the previous value), downsampling averages each bin [t - step/2, t + step/2)."
        + (f" Why: {resampling['reason']}." if resampling and resampling.get("reason") else ""),
    )
    if resampling:
        resampled.tables.append(Table(
            "Resampling",
            ["source", "channel", "recorded every (s)", "method"],
            [[f, ch, d["from_step"], d["method"]] for f, per in resampling["sources"].items() for ch, d in per.items()],
        ))

    doc.sections.append(_signals(ds, values))
    return doc


def _signals(ds: Dataset, values: dict[str, np.ndarray]) -> Section:
    shown = _plotted_cases(ds.n_cases)
    names = ds.channel_names[:MAX_PLOTTED]
    labels = ", ".join(str(ds.cases[c]["label"]) for c in shown)
    text = [f"Cases {labels}, against time from each case's start."]
    if len(ds.channels) > MAX_PLOTTED:
        text.append(f"The first {MAX_PLOTTED} of {len(ds.channels)} channels; the table above lists them all.")
    section = Section("Signals", text)
    slices = ds.case_slices()
    t = ds.table["t"].to_numpy()
    for k in range(0, len(names), PANELS_PER_FIGURE):
        panels = []
        for name in names[k:k + PANELS_PER_FIGURE]:
            ch = ds.channel(name)
            style = "step" if ch.interpolation == "hold" else "line"
            series = [Series(str(ds.cases[c]["label"]), *_decimate(t[slices[c]], values[name][slices[c]]), style)
                      for c in shown]
            panels.append(Panel(f"{name} [{ch.unit}]", series))
        section.figures.append(LineFigure(f"Channels {k + 1}–{k + len(panels)}", "t [s]", panels))
    return section


def _span(cases: list[int]) -> str:
    if not cases:
        return ""
    return str(cases[0]) if len(cases) == 1 else f"{cases[0]}–{cases[-1]}"


def _map_note(cmap: dict | None) -> str:
    if not cmap:
        return "No channel map: columns mapped by name, in the units the files state."
    return f"Channel map {cmap['path']} (sha256 {cmap['sha256']})."


def _gap_text(gaps: dict, max_gap) -> str:
    if not gaps:
        return "No sample was missing."
    n = sum(g["samples"] for g in gaps.values())
    return (f"{n} missing samples in {sum(g['gaps'] for g in gaps.values())} gaps of at most {max_gap} samples were "
            f"filled: linearly in time, or with the previous value for hold channels.")
