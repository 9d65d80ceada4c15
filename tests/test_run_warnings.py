"""Run warnings: a degrading warning makes the run ``degraded`` (exit 4), is listed in
summary.json and shown at the top of the report; an informational one keeps ``ok``."""

import json

import pytest

from tmscal.cli.main import run as run_cli
from tmscal.recipes import Recipe, register, runner
from tmscal.document import Document


@register("test-warn", "validate")
class _WarnRecipe(Recipe):
    degrades: bool = True


@runner("test-warn")
def _run_warn(recipe, ctx):
    ctx.warn("step_failed", "the step the recipe asked for failed: <b>x</b>", degrades=recipe.degrades)
    ctx.warn("resampled", "jittered log resampled to 1 s", degrades=False)
    return {"value": 1.0}, Document(title="warn test"), None


@pytest.mark.parametrize("degrades, code, status", [(True, 4, "degraded"), (False, 0, "ok")])
def test_warnings_set_status_exit_code_and_report(tmp_path, degrades, code, status):
    recipe = tmp_path / "w.toml"
    recipe.write_text(f'kind = "test-warn"\ndegrades = {str(degrades).lower()}\n[acceptance]\n"value" = "<= 2"\n')
    assert run_cli(["validate", str(recipe), "--out", str(tmp_path / "out"), "--quiet"]) == code
    run_dir = tmp_path / "out" / "w" / "latest"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == status
    assert summary["n_warnings"] == 2
    assert [w["code"] for w in summary["warnings"]] == ["step_failed", "resampled"]
    assert summary["warnings"][0]["degrades"] is degrades
    html = (run_dir / "index.html").read_text()
    assert 'id="warnings"' in html and "step_failed" in html
    assert "&lt;b&gt;x&lt;/b&gt;" in html  # escaped
    assert html.index('id="warnings"') < html.index('id="metrics"')
