"""``tmscal quickstart``: tiers, ordering by ``run = "<recipe>"`` references, the generic ingest
steps, and (slow) a wheel installed in a fresh environment running it from another directory."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tmscal.cli.quickstart import ingest_steps, plan
from tmscal.errors import ConfigError
from tmscal.paths import repo_root, shipped_recipes


def write(folder: Path, name: str, text: str) -> None:
    (folder / f"{name}.toml").write_text(textwrap.dedent(text))


def test_tiers_and_run_references_order_the_recipes(tmp_path):
    write(tmp_path, "a-ocp", 'kind = "x"\n[model]\nrun = "m-quick"\n')
    write(tmp_path, "m-quick", 'kind = "x"\n')
    write(tmp_path, "m-full", 'kind = "x"\nquickstart = "full"\n')
    write(tmp_path, "z-check", 'kind = "x"\n[[steps]]\nrun = "m-full"\n')  # pulls a full-tier recipe in
    write(tmp_path, "hidden", 'kind = "x"\nquickstart = "skip"\n')
    write(tmp_path, "b-free", 'kind = "x"\nrun = "not-a-recipe"\n')
    assert [p.stem for p in plan(tmp_path)] == ["m-quick", "a-ocp", "b-free", "m-full", "z-check"]
    assert [p.stem for p in plan(tmp_path, full=True)] == ["m-quick", "a-ocp", "b-free", "m-full", "z-check"]
    write(tmp_path, "z-check", 'kind = "x"\n')
    assert "m-full" not in [p.stem for p in plan(tmp_path)] and "m-full" in [p.stem for p in plan(tmp_path, full=True)]


def test_a_cycle_or_a_bad_tier_is_a_config_error(tmp_path):
    write(tmp_path, "a", 'kind = "x"\nrun = "b"\n')
    write(tmp_path, "b", 'kind = "x"\n[x]\nrun = "a"\n')
    with pytest.raises(ConfigError, match="cycle: a -> b -> a"):
        plan(tmp_path)
    write(tmp_path, "b", 'kind = "x"\nquickstart = "sometimes"\n')
    with pytest.raises(ConfigError, match="quickstart = 'sometimes'; expected one of default, full, skip"):
        plan(tmp_path)


def test_the_shipped_default_tier_leaves_the_thesis_scale_recipes_to_full():
    default = [p.stem for p in plan(shipped_recipes())]
    full = [p.stem for p in plan(shipped_recipes(), full=True)]
    assert "bev-sindy-quick" in default and "bev-sindy" not in default and "bev-sindy-poly2" not in default
    assert {"bev-sindy", "bev-sindy-poly2"} <= set(full)
    assert {"dyno-greybox-quick", "daisy-exchanger-greybox"} <= set(default) and "dyno-greybox" not in default
    assert "dyno-greybox" in full and default.index("dyno-greybox-quick") < default.index("dyno-calibrate-quick")


def test_every_shipped_ingested_dataset_is_a_quickstart_step(tmp_path):
    names = {s["name"] for s in ingest_steps(tmp_path)}
    assert {"ingest-daisy-heating", "ingest-daisy-exchanger", "ingest-daisy-dryer"} <= names


@pytest.mark.slow
def test_a_wheel_in_a_fresh_environment_runs_quickstart_from_elsewhere(tmp_path):
    wheels = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(repo_root()), "--no-deps", "-w", str(wheels), "-q"], check=True)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv), "--system-site-packages"], check=True)
    pip = venv / "bin" / "pip"
    subprocess.run([str(pip), "install", "-q", "--no-deps", str(next(wheels.glob("*.whl")))], check=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "TMSCAL_STORE")}
    done = subprocess.run([str(venv / "bin" / "tmscal"), "quickstart", "--quiet", "--jobs", "2"], cwd=elsewhere, env=env,
                          capture_output=True, text=True)
    assert done.returncode in (0, 1), done.stderr[-2000:]  # 1: a recipe's own acceptance, not a crash
    assert (elsewhere / "reports" / "quickstart" / "index.html").is_file()
    for name in ("bev-sindy-quick", "daisy-heating-sindy", "template-sindy", "demo-pi"):
        assert (elsewhere / "reports" / name / "latest" / "summary.json").is_file(), name
