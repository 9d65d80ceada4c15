"""Rendering of run directories to HTML (Jinja2, inline SVG figures).

``report/`` renders result objects; it never recomputes. The library never imports it.
"""

from tmscal.report.html import render_index, render_run

__all__ = ["render_index", "render_run"]
