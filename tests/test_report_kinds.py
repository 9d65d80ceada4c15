"""Every report kind without a recipe renders cleanly in headless Chromium: ingest and datasets make.

The recipe-run kinds have their own browser tests (``test_report.py``, ``test_validate_demo.py``).
"""

from __future__ import annotations

import json

import pytest

from browser import assert_renders_cleanly
from tmscal.cli.main import run
from tmscal.paths import repo_root

HEATING = ("daisy-heating", ["data/real/daisy-99-001-heating-system.dat"], "data/real/daisy-heating.toml")


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("report-kinds")


def test_ingest_report_renders(work):
    name, sources, channel_map = HEATING
    out = work / "reports"
    code = run(["ingest", *(str(repo_root() / s) for s in sources), "--dataset", name,
                "--channels", str(repo_root() / channel_map), "--store", str(work / "store"),
                "--out", str(out), "--quiet"])
    assert code == 0
    run_dir = out / f"ingest-{name}" / "latest"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["command"] == "ingest" and summary["recipe"] is None and summary["status"] == "ok"
    assert summary["dataset"]["name"] == name
    page = assert_renders_cleanly(run_dir / "index.html")
    assert page.n_svg >= 1 and name in page.text


def test_datasets_make_report_renders(work):
    out = work / "reports"
    code = run(["datasets", "make", "bev", "--cases", "2", "--dataset", "bev-mini",
                "--store", str(work / "store"), "--out", str(out), "--quiet"])
    assert code == 0
    run_dir = out / "datasets-make-bev-mini" / "latest"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["command"] == "datasets make" and summary["recipe"] is None and summary["status"] == "ok"
    assert summary["dataset"]["name"] == "bev-mini"
    page = assert_renders_cleanly(run_dir / "index.html")
    assert page.n_svg >= 1 and "bev-mini" in page.text
