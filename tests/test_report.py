"""The report renderer: run pages, figures as inline SVG, escaping, provenance, `tmscal report`."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from markupsafe import escape

from browser import assert_renders_cleanly
from tmscal.cli.main import run as run_cli
from tmscal.document import BarFigure, Document, HeatmapFigure, LineFigure, Panel, Series, Table
from tmscal.errors import ArtifactError, NotFoundError
from tmscal.report import render_run
from tmscal.report.figures import figure_svg
from tmscal.report.format import flatten, format_duration, format_number, format_timestamp
from tmscal.report.html import render_index
from tmscal.runs import package_versions, recipe_info, start_run

SCRIPT = "<script>alert(1)</script>"
IMG = "<img src=x onerror=alert(2)>"
RECIPE = f'kind = "pi"\ndataset = "thermal-demo"\nseed = 7\n# {SCRIPT}\n\n[pi]\nkp = 0.8\n'
DATASET_SHA = "0123456789abcdef" * 4


def example_document() -> Document:
    """A document with every figure kind, every series style, a band, a table and code."""
    t = np.linspace(0.0, 600.0, 301)
    setpoint = np.where(t < 300.0, 80.0, 85.0)
    doc = Document("Closed-loop validation of the demo PI")
    tracking = doc.section("Tracking", "The controller tracks a setpoint step.", f"Channel {SCRIPT} is hostile.")
    tracking.figures.append(LineFigure("Temperature and valve", "time [s]", [
        Panel("T [°C]", [
            Series("T_1 measured", t, setpoint - np.exp(-t / 60.0), "scatter"),
            Series("T_1 model", t, setpoint - np.exp(-t / 60.0), "line"),
            Series("setpoint", t, setpoint, "step"),
            Series(SCRIPT, t, setpoint - 2.0, "dashed"),
            Series(r"a $\frac{$ b", t, setpoint + 1.0, "line"),  # not mathtext: plain dollars
        ], band=(79.0, 86.0)),
        Panel("valve [-]", [Series("u_valve", t, 0.5 + 0.4 * np.sin(t / 50.0), "step")]),
    ]))
    tracking.tables.append(Table("Tracking metrics", ["state", "RMSE [K]", "samples", "passed"], [
        ["T_1", 0.4123456, 1_300_000, True],
        [SCRIPT, None, 3, False],
        [IMG, 123456.7, 0, True],
    ], note="RMSE over the whole cycle."))
    model = doc.section("Model")
    model.code.append("dT_1/dt = -0.0321 T_1 + 0.512 u_valve")
    model.figures.append(BarFigure("RMSE per state", "RMSE [K]", ["T_1", SCRIPT], {"train": [0.1, 0.2], "test": [0.15, 0.3]}, log=True))
    model.figures.append(HeatmapFigure("Correlation", ["a", SCRIPT], ["a", "b", "c"],
                                       np.array([[1.0, 0.5, -0.25], [0.5, np.nan, 1.0]])))
    return doc


def finished_run(root: Path, status: str = "acceptance_failed", document: Document | None = None) -> Path:
    recipe = root / "demo-pi.toml"
    recipe.write_text(RECIPE)
    run = start_run("validate", name="demo-pi", out_root=root / "reports", recipe=recipe_info(recipe),
                    dataset={"name": "thermal-demo", "sha256": DATASET_SHA}, seed=7)
    run.document = document
    run.metrics = {"states": {"T_1": {"rmse": 0.4123456, "n": 1_300_000}, SCRIPT: {"rmse": None}}, "energy_kJ": 1234.5678}
    run.extra["acceptance"] = [{"metric": "states.T_1.rmse", "rule": "<= 0.4", "value": 0.4123456, "passed": False}]
    return run.finish(status, "states.T_1.rmse = 0.4123456 fails <= 0.4", render=render_run)


@pytest.fixture(scope="module")
def example_run(tmp_path_factory) -> Path:
    return finished_run(tmp_path_factory.mktemp("report"), document=example_document())


@pytest.fixture(scope="module")
def page(example_run) -> str:
    return (example_run / "index.html").read_text(encoding="utf-8")


class _Ids(HTMLParser):
    def __init__(self):
        super().__init__()
        self.ids, self.links = [], []

    def handle_starttag(self, tag, attrs):
        for name, value in attrs:
            if name == "id":
                self.ids.append(value)
            if name in ("href", "src", "xlink:href", "action", "data"):
                self.links.append(value)


def parsed(html: str) -> _Ids:
    p = _Ids()
    p.feed(html)
    return p


# -- formatting -------------------------------------------------------------------------------
def test_numbers_durations_and_stamps_read_as_stated():
    assert [format_number(v) for v in (0.4123456, 123456.7, 3.0, 1.5e-5, -0.25, 12345, 42, None, float("nan"), True)] == [
        "0.4123", "1.235e5", "3", "1.5e-5", "-0.25", "12\u202f345", "42", "\u2014", "\u2014", "yes"]
    assert [format_duration(s) for s in (0.0254, 61.0, 7384.0, None)] == ["0.0254 s", "1 min 01 s", "2 h 03 min", "\u2014"]
    assert format_timestamp("20250102T030405Z") == "2025-01-02 03:04:05 UTC"
    assert flatten({"states": {"T_1": {"rmse": 0.5}}, "empty": {}, "n": [1, 2]}) == [("states.T_1.rmse", 0.5), ("empty", {}), ("n", [1, 2])]


# -- the run page -----------------------------------------------------------------------------
def test_every_figure_kind_table_and_code_render(page):
    assert page.count("<svg") == 3
    assert all(f"Figure {n}</span>" in page for n in (1, 2, 3))
    assert '<span class="num-label">Table 1</span>Tracking metrics' in page
    assert '<td class="num" title="0.4123456">0.4123</td>' in page
    assert '<td class="num">1\u202f300\u202f000</td>' in page
    assert '<td class="num" title="123456.7">1.235e5</td>' in page
    assert '<td class="missing">\u2014</td>' in page
    assert "<code>dT_1/dt = -0.0321 T_1 + 0.512 u_valve</code>" in page
    assert "RMSE over the whole cycle." in page
    # the metrics overview, flattened with dotted keys
    assert "<dt>states.T_1.rmse</dt><dd title=\"0.4123456\">0.4123</dd>" in page
    assert "<dt>states.T_1.n</dt><dd>1\u202f300\u202f000</dd>" in page
    assert "<dt>energy_kJ</dt><dd title=\"1234.5678\">1235</dd>" in page
    # status badge and message; the acceptance table
    assert '<span class="badge status-acceptance_failed" title="status: acceptance_failed">acceptance failed</span>' in page
    assert "states.T_1.rmse = 0.4123456 fails &lt;= 0.4" in page
    assert '<span class="badge status-error">fail</span>' in page


def test_ids_are_unique_across_figures(page):
    ids = parsed(page).ids
    assert len(ids) > 50  # the figures' own ids are in there
    assert len(ids) == len(set(ids)), sorted(i for i in ids if ids.count(i) > 1)[:5]
    # every in-page reference points at an id that exists
    refs = set(re.findall(r'(?:href="#|url\(#)([^")]+)', page))
    assert refs and refs <= set(ids)


def test_hostile_names_are_escaped(page):
    assert "<script" not in page.lower()
    assert "<img" not in page.lower()
    escaped = "&lt;script&gt;alert(1)&lt;/script&gt;"
    # as a paragraph, a table cell, a metric key, a recipe line (figures draw it as glyphs)
    assert f"Channel {escaped} is hostile." in page
    assert f"<td>{escaped}</td>" in page
    assert f"<dt>states.{escaped}.rmse</dt>" in page
    assert f"# {escaped}" in page
    assert "<td>&lt;img src=x onerror=alert(2)&gt;</td>" in page


def test_no_external_url_anywhere(page):
    assert "http://" not in page and "https://" not in page
    assert "//" not in "".join(parsed(page).links)
    links = parsed(page).links
    assert all(link.startswith(("#", "data:")) or not re.match(r"^[a-z][a-z0-9+.-]*:", link) for link in links), links
    assert "default-src 'none'" in page  # and the page's CSP would block a load that slipped through


def test_provenance_block_on_every_report(example_run, page):
    summary = json.loads((example_run / "summary.json").read_text())
    prov = page[page.index('<section id="provenance">'):]
    assert f'<pre class="recipe">{escape(RECIPE)}</pre>' in prov
    assert summary["recipe"]["sha256"] in prov and len(summary["recipe"]["sha256"]) == 64
    assert f"sha256 {DATASET_SHA}" in prov and "thermal-demo" in prov
    assert "<dt>Seed</dt><dd>7</dd>" in prov
    assert f"<code>{summary['command_line']}</code>" in prov
    assert f"<dt>numpy</dt><dd>{package_versions()['numpy']}</dd>" in prov
    assert f"<dt>tmscal</dt><dd>{summary['tmscal_version']}</dd>" in prov
    assert format_duration(summary["wall_s"]) in prov and format_timestamp(summary["started"]) in prov
    assert '<a href="artifacts/report.json">artifacts/report.json</a>' in prov


def test_a_run_without_document_still_has_metrics_and_provenance(tmp_path):
    final = finished_run(tmp_path, status="error")
    page = (final / "index.html").read_text()
    assert '<span class="badge status-error" title="status: error">error</span>' in page
    assert "<h1>validate \u00b7 demo-pi</h1>" in page
    assert "<svg" not in page and '<section id="provenance">' in page and "<dt>Seed</dt><dd>7</dd>" in page


def test_page_renders_cleanly_in_chromium(example_run):
    shown = assert_renders_cleanly(example_run / "index.html")
    assert shown.n_svg == 3
    assert SCRIPT in shown.text and IMG in shown.text  # visible as text, and no dialog fired


# -- figures ----------------------------------------------------------------------------------
def test_figures_are_reproducible_across_processes():
    fig = BarFigure("RMSE", "K", ["a", "b"], {"x": [1.0, 2.0], "y": [1.5, 0.5]})
    here = figure_svg(fig, id_prefix="f1-")
    code = ("from tmscal.document import BarFigure; from tmscal.report.figures import figure_svg; import sys; "
            "sys.stdout.write(figure_svg(BarFigure('RMSE', 'K', ['a', 'b'], {'x': [1.0, 2.0], 'y': [1.5, 0.5]}), id_prefix='f1-'))")
    there = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                           cwd=Path(__file__).resolve().parent.parent).stdout
    assert here == there
    assert here.startswith('<svg role="img" aria-label="RMSE" width="100.0%" viewBox="0 0 504 216"')
    assert 'id="f1-' in here and not re.search(r'\bid="(?!f1-)', here)


def test_heatmap_is_sized_to_its_cells():
    svg = figure_svg(HeatmapFigure("C", ["a", "b"], ["x", "y"], np.eye(2)))
    assert 'width="57.1%"' in svg  # 4 in of the 7 in full width: drawn to the same scale as the others


@pytest.mark.parametrize("fig, message", [
    (LineFigure("L", "t", [Panel("y", [Series("s", np.arange(3.0), np.arange(3.0), "dotted")])]), "style 'dotted'"),
    (LineFigure("L", "t", [Panel("y", [Series("s", np.arange(3.0), np.arange(4.0))])]), "x has 3 values, y has 4"),
    (BarFigure("B", "y", ["a", "b"], {"g": [1.0]}), "bar group 'g': 1 values for 2 categories"),
    (HeatmapFigure("H", ["a"], ["x", "y"], np.zeros((2, 2))), r"shape \(2, 2\), labels say \(1, 2\)"),
])
def test_malformed_figures_are_artifact_errors(fig, message):
    with pytest.raises(ArtifactError, match=message):
        figure_svg(fig)


# -- tmscal report RUN_DIR --------------------------------------------------------------------
def test_report_command_rerenders_identically(example_run, capsys):
    index = example_run / "index.html"
    before = index.read_bytes()
    index.write_text("stale")
    assert run_cli(["report", str(example_run.parent / "latest")]) == 0
    assert index.read_bytes() == before
    assert capsys.readouterr().out.strip().endswith("index.html")


def test_report_command_without_summary_is_exit_2(tmp_path, capsys):
    assert run_cli(["report", str(tmp_path)]) == 2
    assert "no summary.json" in capsys.readouterr().err
    assert not (tmp_path / "index.html").exists()
    with pytest.raises(NotFoundError):
        render_run(tmp_path / "missing")


def test_unreadable_summary_or_document_is_exit_2(tmp_path, capsys):
    (tmp_path / "summary.json").write_text("{not json")
    assert run_cli(["report", str(tmp_path)]) == 2
    assert "cannot read the run summary" in capsys.readouterr().err
    (tmp_path / "summary.json").write_text("{}")
    (tmp_path / "artifacts").mkdir()
    (tmp_path / "artifacts" / "report.json").write_text('{"schema": "something-else"}')
    np.savez(tmp_path / "artifacts" / "figures.npz")
    assert run_cli(["report", str(tmp_path)]) == 2
    assert "expected 'tmscal.report-document'" in capsys.readouterr().err
    assert not (tmp_path / "index.html").exists()


def test_ragged_table_is_an_artifact_error(tmp_path):
    doc = Document("t")
    doc.section("s").tables.append(Table("bad", ["a", "b"], [[1, 2], [3]]))
    with pytest.raises(ArtifactError, match="table 'bad': row 2 has 1 cells for 2 columns"):
        finished_run(tmp_path, document=doc)


# -- the overview page ------------------------------------------------------------------------
def test_index_links_each_run_relatively(example_run, tmp_path):
    reports = example_run.parent.parent
    out = render_index(reports / "quickstart" / "index.html", [
        {"name": "demo-pi", "command": "validate", "status": "acceptance_failed", "run_dir": example_run, "wall_s": 1.5, "exit_code": 1},
        {"name": SCRIPT, "command": "ingest", "status": "error", "run_dir": None, "note": "exit 2: bad file"},
        {"name": "ingest-daisy", "command": "ingest", "status": "skipped", "href": f"../demo-pi/{example_run.name}/index.html"},
    ])
    page = out.read_text()
    hrefs = [h for h in parsed(page).links if not h.startswith("data:")]
    assert hrefs == [f"../demo-pi/{example_run.name}/index.html"] * 2
    assert (out.parent / hrefs[0]).resolve() == (example_run / "index.html").resolve()
    assert "3 runs" in page and "1 acceptance failed" in page and "1 error" in page and "1 skipped" in page
    assert '<span class="badge status-error">error</span>' in page
    assert "&lt;script&gt;" in page and "<script" not in page
    shown = assert_renders_cleanly(out)
    assert "demo-pi" in shown.text and SCRIPT in shown.text
    with pytest.raises(ValueError, match="not a relative link"):
        render_index(tmp_path / "i.html", [{"name": "x", "status": "ok", "href": "https://example.org/"}])


# -- the browser check itself -----------------------------------------------------------------
def test_browser_check_sees_dialogs_errors_and_requests(tmp_path):
    import browser

    bad = tmp_path / "bad.html"
    bad.write_text("<!doctype html><title>bad</title><p>x</p><script>console.error('boom'); alert(1)</script>"
                   "<img src='https://example.invalid/x.png'>")
    seen = browser.open_report(bad)
    assert seen.dialogs == ["alert: 1"]
    assert any("boom" in m for m in seen.console_errors)
    assert seen.requests == ["https://example.invalid/x.png"]
    with pytest.raises(AssertionError, match="console errors"):
        browser.assert_renders_cleanly(bad)


def test_browser_check_skips_without_chromium_but_fails_under_ci(monkeypatch):
    import browser

    monkeypatch.setattr(browser, "_session", {})
    monkeypatch.setattr(browser.shutil, "which", lambda name: None)
    monkeypatch.delenv("CI", raising=False)
    with pytest.raises(pytest.skip.Exception, match="no chromium"):
        browser.assert_renders_cleanly("unused.html")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="CI=true requires the browser test"):
        browser.assert_renders_cleanly("unused.html")
