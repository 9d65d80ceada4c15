"""Document figures drawn with matplotlib and returned as inline SVG.

Figures are built on :class:`matplotlib.figure.Figure` directly, never through ``pyplot``:
no GUI backend is ever chosen, and no figure is kept in pyplot's registry, so there is
nothing to close and nothing leaks across a long quickstart. The SVG is reproducible (fixed
``svg.hashsalt``, no date or creator metadata), carries no URL at all (the XML prolog and
namespace declarations are dropped; an HTML parser puts ``<svg>`` in its namespace anyway),
and its ids are prefixed so that several figures can share one HTML page.

Every string on a figure is data (a channel name, a label), so ``$`` is drawn as a dollar
sign, never parsed as mathtext.
"""

from __future__ import annotations

import html
import io
import re
import warnings

import numpy as np
from cycler import cycler
from matplotlib import colormaps, rc_context
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.ticker import LogFormatter

from tmscal.document import BarFigure, HeatmapFigure, LineFigure
from tmscal.errors import ArtifactError
from tmscal.report.format import format_number

#: Width of a full-column figure (in): an A4 page's text width, a little generous.
FULL_WIDTH = 7.0
#: Colour-blind-safe qualitative palette (Okabe & Ito), ordered for contrast on white.
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#4D4D4D", "#A08A00")
BAND_COLOUR = "#2E7D32"
SERIES_STYLES = ("line", "step", "scatter", "dashed")

STYLE = {
    "svg.hashsalt": "tmscal-report",
    "svg.fonttype": "path",  # glyphs as paths: the figure looks the same wherever it is opened
    "font.family": "DejaVu Sans",
    "font.size": 8.5,
    "axes.labelsize": 8.5,
    "axes.titlesize": 9,
    "axes.titleweight": "semibold",
    "axes.titlelocation": "left",
    "axes.prop_cycle": cycler(color=PALETTE),
    "axes.edgecolor": "#5B6473",
    "axes.labelcolor": "#1D2330",
    "axes.linewidth": 0.7,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "axes.axisbelow": True,
    "axes.xmargin": 0.0,
    "axes.formatter.useoffset": False,  # "+1.234e3" offsets confuse readers of temperatures in K
    "axes.formatter.limits": (-4, 5),
    "grid.color": "#DDE1E7",
    "grid.linewidth": 0.6,
    "xtick.color": "#5B6473",
    "ytick.color": "#5B6473",
    "xtick.labelcolor": "#1D2330",
    "ytick.labelcolor": "#1D2330",
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "xtick.major.size": 3,
    "ytick.major.size": 3,
    "legend.frameon": False,
    "legend.fontsize": 8,
    "legend.handlelength": 1.8,
    "lines.linewidth": 1.3,
    "lines.markersize": 2.5,
    "patch.linewidth": 0.0,
    "figure.facecolor": "white",
    "savefig.facecolor": "white",
    "path.simplify": True,
}
_NO_METADATA = {"Creator": None, "Date": None, "Format": None, "Type": None}


def figure_svg(fig, id_prefix: str = "fig-") -> str:
    """Render one document figure to an inline SVG string.

    Parameters
    ----------
    fig : LineFigure, BarFigure or HeatmapFigure
    id_prefix : str
        Prefixed to every id in the SVG (and every reference to it); give each figure on a
        page its own.

    Returns
    -------
    str
        ``<svg …>…</svg>``, sized relative to a full-column figure.
    """
    draw = {LineFigure: _draw_lines, BarFigure: _draw_bars, HeatmapFigure: _draw_heatmap}.get(type(fig))
    if draw is None:
        raise ArtifactError(f"cannot draw {type(fig).__name__}: not a LineFigure, BarFigure or HeatmapFigure")
    with rc_context(STYLE), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # overflow in matplotlib's own arithmetic: refused below
        try:
            mpl_fig = draw(fig)
            buf = io.StringIO()
            mpl_fig.savefig(buf, format="svg", metadata=_NO_METADATA)
        except (ValueError, OverflowError, FloatingPointError) as exc:  # e.g. values near 1e308: no axis spans them
            raise ArtifactError(f"figure {fig.title!r} cannot be drawn ({type(exc).__name__}: {exc})") from None
    width_in = mpl_fig.get_figwidth()
    return _inline(buf.getvalue(), id_prefix, width_percent=100.0 * width_in / FULL_WIDTH, label=fig.title)


def _plain(text) -> str:
    return str(text).replace("$", r"\$")


def _new_figure(width: float, height: float) -> Figure:
    return Figure(figsize=(width, height), layout="constrained")


def _legend_right(ax) -> None:
    handles, labels = ax.get_legend_handles_labels()
    if handles:
        ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


# -- line figures ---------------------------------------------------------------------------
def _draw_lines(fig: LineFigure) -> Figure:
    n = max(1, len(fig.panels))
    panel_height = 1.9 if n <= 4 else 1.45
    mpl_fig = _new_figure(FULL_WIDTH, 0.7 + panel_height * n)
    axes = mpl_fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for ax, panel in zip(axes, fig.panels):
        for series in panel.series:
            _plot_series(ax, series)
        if panel.band is not None:
            _shade_band(ax, panel.band)
        ax.set_ylabel(_plain(panel.ylabel))
        _legend_right(ax)
    axes[-1].set_xlabel(_plain(fig.xlabel))
    mpl_fig.align_ylabels(axes)
    return mpl_fig


def _plot_series(ax, series) -> None:
    x = np.asarray(series.x, dtype=float).ravel()
    y = np.asarray(series.y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ArtifactError(f"series {series.label!r}: x has {x.size} values, y has {y.size}")
    label = _plain(series.label)
    if series.style == "line":
        ax.plot(x, y, label=label)
    elif series.style == "dashed":
        ax.plot(x, y, label=label, linestyle=(0, (4, 2)))
    elif series.style == "step":
        ax.step(x, y, where="post", label=label)  # inputs are held over each sample
    elif series.style == "scatter":
        ax.plot(x, y, label=label, linestyle="none", marker="o", alpha=0.75, markeredgewidth=0)
    else:
        raise ArtifactError(f"series {series.label!r}: style {series.style!r} is not one of {', '.join(SERIES_STYLES)}")


def _shade_band(ax, band) -> None:
    lo, hi = band
    y0, y1 = ax.get_ylim()
    lo = y0 if lo is None else float(lo)
    hi = y1 if hi is None else float(hi)
    ax.axhspan(lo, hi, color=BAND_COLOUR, alpha=0.12, zorder=0, label="acceptable range")
    for edge in (lo, hi):
        ax.axhline(edge, color=BAND_COLOUR, alpha=0.5, linewidth=0.6, zorder=0.5)
    ax.set_ylim(min(y0, lo), max(y1, hi))


# -- bar figures ----------------------------------------------------------------------------
def _draw_bars(fig: BarFigure) -> Figure:
    categories = [_plain(c) for c in fig.categories]
    groups = list(fig.groups.items())
    for name, values in groups:
        if len(values) != len(categories):
            raise ArtifactError(f"bar group {name!r}: {len(values)} values for {len(categories)} categories")
    mpl_fig = _new_figure(FULL_WIDTH, 3.0)
    ax = mpl_fig.subplots()
    n_groups = max(1, len(groups))
    width = 0.8 / n_groups
    x = np.arange(len(categories), dtype=float)
    annotate = len(categories) * n_groups <= 24
    for i, (name, values) in enumerate(groups):
        heights = np.array([np.nan if v is None else float(v) for v in values])
        if fig.log:
            heights[heights <= 0] = np.nan  # no bar for a value a log axis cannot show
        bars = ax.bar(x + (i - (n_groups - 1) / 2) * width, heights, width * 0.92, label=_plain(name))
        if annotate:
            ax.bar_label(bars, labels=["" if np.isnan(h) else format_number(h, 3) for h in heights],
                         padding=2, fontsize=7, color="#3B4250")
    if fig.log:
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(_PlainLogFormatter())
        ax.yaxis.set_minor_formatter(_PlainLogFormatter())
    ax.set_xticks(x, categories)
    ax.set_xlim(-0.6, len(categories) - 0.4)
    if max((len(c) for c in categories), default=0) * len(categories) > 70:
        ax.tick_params(axis="x", labelrotation=35)
        for label in ax.get_xticklabels():
            label.set_horizontalalignment("right")
            label.set_rotation_mode("anchor")
    ax.grid(axis="x", visible=False)
    ax.tick_params(axis="x", length=0)
    ax.set_ylabel(_plain(fig.ylabel))
    ax.margins(y=0.12)
    if len(groups) > 1:
        _legend_right(ax)
    return mpl_fig


class _PlainLogFormatter(LogFormatter):
    """Log-axis labels as plain numbers (``0.04``, ``2e-6``) on the ticks matplotlib labels."""

    def __call__(self, x, pos=None):
        return format_number(float(x), 3) if super().__call__(x, pos) else ""


# -- heatmaps -------------------------------------------------------------------------------
def _draw_heatmap(fig: HeatmapFigure) -> Figure:
    values = np.asarray(fig.values, dtype=float)
    n_rows, n_cols = len(fig.row_labels), len(fig.col_labels)
    if values.shape != (n_rows, n_cols):
        raise ArtifactError(f"heatmap {fig.title!r}: values have shape {values.shape}, labels say ({n_rows}, {n_cols})")
    vmin, vmax, cmap = _colour_scale(values, fig.vmin, fig.vmax)
    width = float(np.clip(2.4 + 0.45 * n_cols, 4.0, FULL_WIDTH))
    height = float(np.clip(1.2 + 0.34 * n_rows, 2.4, 9.0))
    mpl_fig = _new_figure(width, height)
    ax = mpl_fig.subplots()
    mesh = ax.pcolormesh(np.ma.masked_invalid(values), cmap=cmap, vmin=vmin, vmax=vmax,
                         edgecolors="white", linewidth=0.5 if n_rows * n_cols <= 400 else 0.0)
    ax.set_xticks(np.arange(n_cols) + 0.5, [_plain(c) for c in fig.col_labels])
    ax.set_yticks(np.arange(n_rows) + 0.5, [_plain(r) for r in fig.row_labels])
    ax.invert_yaxis()  # first row on top, as in a table
    ax.grid(False)
    ax.tick_params(length=0)
    for side in ("left", "bottom"):
        ax.spines[side].set_visible(False)
    if n_cols > 6 or max((len(c) for c in fig.col_labels), default=0) > 6:
        ax.tick_params(axis="x", labelrotation=45)
        for label in ax.get_xticklabels():
            label.set_horizontalalignment("right")
            label.set_rotation_mode("anchor")
    if n_rows * n_cols <= 144:
        _annotate_cells(ax, mesh, values)
    colourbar = mpl_fig.colorbar(mesh, ax=ax, shrink=0.9, pad=0.02, aspect=25)
    colourbar.outline.set_visible(False)
    colourbar.ax.tick_params(length=2)
    return mpl_fig


def _colour_scale(values: np.ndarray, vmin, vmax):
    """Limits and colour map: diverging around zero when the data take both signs."""
    finite = values[np.isfinite(values)]
    lo = float(finite.min()) if vmin is None and finite.size else vmin
    hi = float(finite.max()) if vmax is None and finite.size else vmax
    lo, hi = (0.0 if lo is None else lo), (1.0 if hi is None else hi)
    if lo < 0 < hi:
        if vmin is None and vmax is None:
            lo, hi = -max(-lo, hi), max(-lo, hi)
        cmap = colormaps["RdBu_r"]
    else:
        cmap = colormaps["viridis"]
    return lo, hi, cmap.with_extremes(bad="#E4E7EC")


def _annotate_cells(ax, mesh, values: np.ndarray) -> None:
    colours = mesh.to_rgba(np.ma.masked_invalid(values).ravel()).reshape(values.shape + (4,))
    for (i, j), v in np.ndenumerate(values):
        if not np.isfinite(v):
            continue
        r, g, b = to_rgb(colours[i, j])
        dark = 0.2126 * r + 0.7152 * g + 0.0722 * b < 0.5
        ax.text(j + 0.5, i + 0.5, format_number(float(v), 3), ha="center", va="center", fontsize=7,
                color="white" if dark else "#1D2330")


# -- SVG post-processing --------------------------------------------------------------------
_ID = re.compile(r'\bid="([^"]+)"')
_REF = re.compile(r'(xlink:href="#|href="#|url\(#)')


def _inline(svg: str, id_prefix: str, width_percent: float, label: str) -> str:
    svg = svg[svg.index("<svg"):]
    svg = svg.replace(' xmlns="http://www.w3.org/2000/svg"', "").replace(' xmlns:xlink="http://www.w3.org/1999/xlink"', "")
    root = f'<svg role="img" aria-label="{html.escape(str(label), quote=True)}" width="{min(width_percent, 100.0):.1f}%"'
    svg = re.sub(r'<svg width="[^"]*" height="[^"]*"', lambda m: root, svg, count=1)
    svg = _ID.sub(lambda m: f'id="{id_prefix}{m.group(1)}"', svg)
    svg = _REF.sub(lambda m: f"{m.group(1)}{id_prefix}", svg)
    return svg.strip()
