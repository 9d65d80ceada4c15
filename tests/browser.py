"""Open an HTML report in headless Chromium and check that it renders cleanly.

A helper module for tests, not collected itself: ``from browser import assert_renders_cleanly``.
It drives Debian's ``chromium`` (found with ``shutil.which``) through Playwright for Python;
it never downloads a browser. Without chromium the calling test skips, or fails under
``CI=true``. One browser is started per test session and shared.
"""

from __future__ import annotations

import atexit
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pytest

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update"]

_session: dict = {}


@dataclass
class PageReport:
    """What a page did while it loaded: its visible text and anything that went wrong."""

    text: str
    n_svg: int
    console_errors: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)
    dialogs: list[str] = field(default_factory=list)
    requests: list[str] = field(default_factory=list)
    blank_figures: list[int] = field(default_factory=list)


def _missing(reason: str):
    if os.environ.get("CI") == "true":
        pytest.fail(f"{reason}; CI=true requires the browser test to run (.ci/run installs Debian's chromium)")
    pytest.skip(reason)


def _browser():
    if "browser" in _session:
        return _session["browser"]
    executable = shutil.which("chromium")
    if executable is None:
        _missing("no chromium on PATH (apt-get install chromium chromium-driver)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("playwright for Python is not installed (pip install -e '.[test]')")
    playwright = sync_playwright().start()
    browser = playwright.chromium.launch(executable_path=executable, headless=True, args=CHROMIUM_ARGS)

    def stop():
        browser.close()
        playwright.stop()

    atexit.register(stop)
    _session["browser"] = browser
    return browser


def open_report(path: str | Path, screenshot: str | Path | None = None) -> PageReport:
    """Load ``path`` in headless Chromium and record what happened.

    Parameters
    ----------
    path : path
        An HTML file.
    screenshot : path, optional
        Write a full-page PNG there.
    """
    url = Path(path).resolve().as_uri()
    page = _browser().new_page(viewport={"width": 1280, "height": 900})
    report = PageReport(text="", n_svg=0)
    page.on("console", lambda m: report.console_errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: report.page_errors.append(str(e)))
    page.on("dialog", lambda d: (report.dialogs.append(f"{d.type}: {d.message}"), d.dismiss()))
    page.on("request", lambda r: report.requests.append(r.url) if r.url != url else None)
    try:
        page.goto(url, wait_until="load")
        report.text = page.inner_text("body")
        sizes = page.eval_on_selector_all("svg", "els => els.map(e => [e.getBoundingClientRect().width, e.getBoundingClientRect().height])")
        report.n_svg = len(sizes)
        report.blank_figures = [i for i, (w, h) in enumerate(sizes) if w < 50 or h < 50]
        if screenshot is not None:
            page.screenshot(path=str(screenshot), full_page=True)
    finally:
        page.close()
    return report


def assert_renders_cleanly(path: str | Path, screenshot: str | Path | None = None) -> PageReport:
    """Open ``path`` in headless Chromium; fail on any console error, page error, dialog,
    request for anything but the page itself, or a figure drawn smaller than 50 px.

    Returns
    -------
    PageReport
        The page's visible text (``text``) and figure count, for further checks.
    """
    report = open_report(path, screenshot)
    assert report.console_errors == [], f"{path}: console errors {report.console_errors}"
    assert report.page_errors == [], f"{path}: page errors {report.page_errors}"
    assert report.dialogs == [], f"{path}: dialogs opened {report.dialogs}"
    assert report.requests == [], f"{path}: requested {report.requests}"
    assert report.blank_figures == [], f"{path}: figures {report.blank_figures} rendered (nearly) empty"
    assert report.text.strip(), f"{path}: the page shows no text"
    return report
