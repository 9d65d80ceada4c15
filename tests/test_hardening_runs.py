"""Issue 11, runs: names that become paths, exit codes, signals at seeded steps (the test hook
``TMSCAL_TEST_SIGNAL``), concurrent runs and writers; nothing partial is ever left."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.errors import ConfigError
from tmscal.paths import check_name, repo_root
from tmscal.runs import OWNER_FILE, start_run

RECIPES = repo_root() / "recipes"


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def leftovers(root) -> list:
    return [p for p in root.rglob("*") if p.name.endswith((".tmp", ".lock")) or "~" in p.name]


def csv(work, name="a.csv", n=20):
    path = work / name
    path.write_text("t,x [degC]\n" + "".join(f"{i},{20 + 0.1 * i}\n" for i in range(n)))
    return path


def digest(directory: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(directory.rglob("*")):
        if p.is_file():
            h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()


# -- names --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["bev", "bev-700", "run_07.b", "Prüfstand+2", "1"])
def test_names_allowed(name):
    assert check_name(name) == name


@pytest.mark.parametrize("name", ["", ".", "..", ".hidden", "a/b", "a\\b", "a b", "-x", "x\n", "a" * 101, "$(rm)", None])
def test_names_refused(name):
    with pytest.raises(ConfigError, match="is not allowed"):
        check_name(name, "dataset name")


@pytest.mark.parametrize("stem", ["..", "."])
def test_a_recipe_named_dots_writes_nothing_outside_out(work, capsys, stem):
    recipe = work / f"{stem}.toml"
    recipe.write_text((RECIPES / "demo-pi.toml").read_text())
    out = work / "sub" / "reports"
    assert run(["validate", str(recipe), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "the recipe's name (its file stem)" in err and "is not allowed" in err
    assert sorted(p.name for p in work.iterdir()) == [recipe.name]


# -- exit codes ---------------------------------------------------------------------------------


def test_an_unexpected_exception_is_an_internal_error_exit_5(work, capsys, monkeypatch):
    import tmscal.data.store as st

    monkeypatch.setattr(st, "list_datasets", lambda *a, **k: 1 / 0)
    assert run(["datasets", "list"]) == 5
    err = capsys.readouterr().err
    assert err.startswith("internal error (a bug in tmscal): ZeroDivisionError") and "--debug" in err


def test_a_full_disk_is_exit_2_not_an_internal_error(work, capsys, monkeypatch):
    import errno

    import tmscal.data.store as st

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(st, "list_datasets", full)
    assert run(["datasets", "list"]) == 2
    assert capsys.readouterr().err == "error: No space left on device\n"


def test_an_out_that_is_a_file_is_exit_2_naming_it(work, capsys):
    (work / "reports").write_text("not a directory")
    assert run(["ingest", str(csv(work)), "--dataset", "d", "--store", str(work / "store"), "--out", "reports", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: reports") and "Not a directory" in err
    assert store.locate("d", work / "store") is None and not leftovers(work)


# -- signals at seeded steps --------------------------------------------------------------------


def interrupted(work, capsys, monkeypatch, signal_at: str, argv: list[str]) -> tuple[int, str]:
    monkeypatch.setenv("TMSCAL_TEST_SIGNAL", signal_at)
    code = run(argv)
    monkeypatch.delenv("TMSCAL_TEST_SIGNAL")
    err = capsys.readouterr().err
    assert not leftovers(work), leftovers(work)
    return code, err


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5])  # start run, reading sources, stage, commit dataset, commit run
@pytest.mark.parametrize("sig, code", [("TERM", 143), ("INT", 130)])
def test_ingest_stopped_at_every_step_leaves_nothing(work, capsys, monkeypatch, k, sig, code):
    argv = ["ingest", str(csv(work)), "--dataset", "d", "--store", str(work / "store"), "--out", str(work / "reports"), "--quiet"]
    got, err = interrupted(work, capsys, monkeypatch, f"{sig}@{k}", argv)
    assert (got, err) == (code, "interrupted\n")
    assert not (work / "store").exists() and not (work / "reports").exists()


@pytest.mark.parametrize("k", [3, 5])  # staged; the dataset committed but not yet its run
def test_datasets_make_over_an_existing_dataset_stopped_keeps_the_old_one(work, capsys, monkeypatch, k):
    base = ["datasets", "make", "bev", "--cases", "1", "--dataset", "b", "--store", str(work / "store"),
            "--out", str(work / "reports"), "--quiet"]
    assert run(base) == 0
    capsys.readouterr()  # the first run's report path (printed also with --quiet)
    before = digest(work / "store" / "b")
    runs_before = sorted((work / "reports" / "datasets-make-b").iterdir())
    got, err = interrupted(work, capsys, monkeypatch, f"TERM@{k}", [*base[:-1], "--seed", "5", "--force", "--quiet"])
    assert (got, err) == (143, "interrupted\n")
    assert digest(work / "store" / "b") == before
    assert sorted((work / "reports" / "datasets-make-b").iterdir()) == runs_before


@pytest.mark.parametrize("at, sig, code", [("TERM@6", "TERM", 143), ("INT@12", "INT", 130)])  # in the λ sweep, in refinement
def test_identify_stopped_mid_run_leaves_no_run_directory(work, capsys, monkeypatch, at, sig, code):
    argv = ["identify", str(RECIPES / "daisy-heating-sindy.toml"), "--out", str(work / "reports"), "--quiet"]
    got, err = interrupted(work, capsys, monkeypatch, at, argv)
    assert (got, err) == (code, "interrupted\n")
    assert not (work / "reports").exists()


def test_a_real_sigterm_in_a_subprocess(work):
    env = {**os.environ, "TMSCAL_TEST_SIGNAL": "TERM@2", "PYTHONPATH": str(repo_root())}
    proc = subprocess.run([sys.executable, "-m", "tmscal", "ingest", str(csv(work)), "--dataset", "d",
                           "--store", "store", "--out", "reports", "--quiet"], env=env, capture_output=True, text=True,
                          timeout=120)
    assert (proc.returncode, proc.stderr) == (143, "interrupted\n")
    assert sorted(p.name for p in work.iterdir()) == ["a.csv"]


# -- collisions ---------------------------------------------------------------------------------


def _one_run(args):
    root, started = args
    r = start_run("x", name="r", out_root=root)
    r.started = started  # every process in the same second
    (r.artifacts / "result.txt").write_text(str(os.getpid()))
    return r.finish("ok").name


def test_runs_of_one_name_in_several_processes_at_once_all_complete(tmp_path):
    import multiprocessing

    started = "20260101T000000Z"
    with multiprocessing.get_context("fork").Pool(4) as pool:
        names = pool.map(_one_run, [(tmp_path, started)] * 8)
    assert sorted(names) == sorted([started] + [f"{started}-{k}" for k in range(1, 8)])
    assert all((tmp_path / "r" / n / "summary.json").is_file() and (tmp_path / "r" / n / "artifacts" / "result.txt").is_file()
               for n in names)
    assert not leftovers(tmp_path) and (tmp_path / "r" / "latest").resolve().name in names


def test_a_second_writer_of_a_dataset_is_refused_naming_the_owner(work, capsys):
    with store.writing("d", work / "store"):
        assert run(["ingest", str(csv(work)), "--dataset", "d", "--store", str(work / "store"), "--out", "reports", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"dataset 'd' is being written by another process (pid {os.getpid()} on" in err
    assert not (work / "reports").exists()
    assert run(["ingest", str(csv(work)), "--dataset", "d", "--store", str(work / "store"), "--out", "reports", "--quiet"]) == 0


def test_stale_locks_and_temporaries_of_a_killed_writer_are_cleared(work):
    root = work / "store"
    root.mkdir()
    (root / ".d.lock").write_text(json.dumps({"pid": 999999, "host": "gone"}))  # its flock died with its process
    (root / ".d~k1ll3d.tmp").mkdir()
    dead = start_run("ingest", name="ingest-d", out_root=work / "reports")
    (dead.tmp_dir / OWNER_FILE).write_text(json.dumps({"host": os.uname().nodename, "pid": 999999}))
    assert run(["ingest", str(csv(work)), "--dataset", "d", "--store", str(root), "--out", "reports", "--quiet"]) == 0
    assert store.load("d", root).table.shape == (20, 3)
    assert not leftovers(work)


def test_runs_of_the_same_second_get_distinct_directories(tmp_path):
    # the timestamp is per second; the temporary name per process and call
    runs = [start_run("x", name="r", out_root=tmp_path) for _ in range(3)]
    assert len({r.tmp_dir for r in runs}) == 3
    for r in runs:
        r.started = runs[0].started
    finals = [r.finish("ok") for r in runs]
    assert [f.name for f in finals] == [runs[0].started, f"{runs[0].started}-1", f"{runs[0].started}-2"]
    assert (tmp_path / "r" / "latest").resolve() == finals[-1].resolve()


# -- channel names that are not identifiers ---------------------------------------------------


def test_channel_names_that_are_not_identifiers_work_from_ingest_to_identify(work, capsys):
    import numpy as np

    rng = np.random.default_rng(0)
    n = 400
    u = np.repeat(rng.uniform(0, 1, n // 20), 20)
    y = np.empty(n)
    y[0] = 20.0
    for k in range(n - 1):
        y[k + 1] = y[k] + 0.05 * (20 + 30 * u[k] - y[k])
    y += rng.normal(0, 0.01, n)
    src = work / "odd.csv"
    src.write_text("t [s],valve pos [1],T-out [degC]\n" + "".join(f"{k},{a},{b}\n" for k, (a, b) in enumerate(zip(u, y))))
    base = ["--store", str(work / "store"), "--out", str(work / "reports"), "--quiet"]
    assert run(["ingest", str(src), "--dataset", "odd", *base]) == 0
    code = run(["identify", str(RECIPES / "template-sindy.toml"), "--dataset", "odd", *base,
                "--set", 'channels.states=["T-out"]', "--set", 'channels.inputs=["valve pos"]',
                "--set", "refine.enabled=false", "--set", "compare=[]", "--set", "optimizer.thresholds=[0.01]"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads((work / "reports" / "template-sindy" / "latest" / "summary.json").read_text())
    assert list(summary["metrics"]["states"]) == ["T-out"]  # the user's name, not the sanitised one
    assert summary["metrics"]["states"]["T-out"]["test_sim_rmse"] < 0.5


def test_casadi_names_are_valid_for_any_model_name():
    import casadi as ca
    import numpy as np

    from tmscal.models.linearise import linearise
    from tmscal.models.protocol import Model, Signal, casadi_name
    from tmscal.models.simulate import simulate

    for name in ["T-out", "T out", "1st", "jac", "__", "Vorlauf/Rücklauf", "a__b", ""]:
        assert ca.Function(casadi_name(name, "f"), [ca.SX.sym("x")], [ca.SX.sym("x") * 0]).name()
    x, u = ca.SX.sym("x"), ca.SX.sym("u")
    m = Model.from_expressions("T-out model", x=x, u=u, d=ca.SX.sym("d", 0), p=ca.SX.sym("p", 0), xdot=-x + u, y=x,
                               states=[Signal("T-out")], inputs=[Signal("valve pos")], disturbances=[], outputs=[Signal("T-out")],
                               params=[], p_value=[])
    t = np.arange(5.0)
    for method in ("rk4", "cvodes"):
        assert simulate(m, t, [1.0], np.zeros((5, 1)), np.zeros((5, 0)), method=method).status == "ok"
    assert linearise(m, [1.0], [0.0], []).A[0, 0] == -1.0
