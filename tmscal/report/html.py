"""Placeholder renderer, replaced by the real one (Jinja2 + SVG figures)."""

from __future__ import annotations

import html
import json
from pathlib import Path

from tmscal.data.atomic import write_text


def render_run(run_dir: str | Path) -> Path:
    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    out = run_dir / "index.html"
    write_text(out, f"<!doctype html><title>tmscal</title><pre>{html.escape(json.dumps(summary, indent=2))}</pre>")
    return out
