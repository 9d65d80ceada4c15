"""The dataset-maker registry: a plant registered with its own options becomes `datasets make PLANT`."""

import json

import numpy as np
import pandas as pd
import pytest

from tmscal.cli.main import run
from tmscal.data.dataset import Channel, Dataset
from tmscal.document import Document
from tmscal.errors import ConfigError
from tmscal.plants import registry as R


def _toy_make(opts, ctx):
    n = opts["samples"]
    table = pd.DataFrame({"case": np.zeros(n, dtype=np.int64), "t": np.arange(n, dtype=float),
                          "y": np.full(n, opts["level"])})
    ds = Dataset(name=ctx.name, table=table, channels=[Channel("y", "degC", "output")], dt=1.0,
                 cases=[{"label": "c0"}], provenance={"command_line": f"tmscal datasets make toy --samples {n}"})
    return R.MadeDataset(ds, Document("toy"), {"n": n, "ideal": opts["ideal"]},
                         [R.Check("level", opts["level"] < 100, "level too high")])


def _toy_check(opts):
    if opts["mode"] == "b" and opts["ideal"]:
        raise ConfigError("--mode b cannot be --ideal")
    return opts


TOY = R.DatasetMaker(
    plant="toy", summary="A toy plant.", make=_toy_make, check=_toy_check,
    options=(R.MakerOption("samples", int, 5, "Samples.", min=2, max=50),
             R.MakerOption("level", float, 20.0, "Level (degC)."),
             R.MakerOption("mode", str, "a", "Mode.", choices=("a", "b")),
             R.MakerOption("ideal", bool, False, "No effects.")),
    seed_option=None,
)


@pytest.fixture
def toy(monkeypatch):
    monkeypatch.setitem(R._MAKERS, "toy", TOY)
    return TOY


def test_resolve_fills_defaults_validates_and_checks(toy):
    assert toy.resolve({}) == {"samples": 5, "level": 20.0, "mode": "a", "ideal": False}
    assert toy.resolve({"level": 3})["level"] == 3.0 and isinstance(toy.resolve({"level": 3})["level"], float)
    for bad, text in (({"samples": 1}, "--samples: 1 is below its minimum 2"), ({"samples": 2.5}, "whole number"),
                      ({"mode": "c"}, "--mode: 'c' is not one of a, b"), ({"nope": 1}, "unknown option"),
                      ({"mode": "b", "ideal": True}, "cannot be --ideal"), ({"level": float("nan")}, "finite")):
        with pytest.raises(ConfigError, match=text):
            toy.resolve(bad)


def test_reserved_and_duplicate_options_are_refused():
    with pytest.raises(ValueError, match="reserved"):
        R.DatasetMaker("x", "x", (R.MakerOption("force", bool, False, ""),), make=_toy_make)
    with pytest.raises(ValueError, match="twice"):
        R.DatasetMaker("x", "x", (R.MakerOption("a", int, 1, ""), R.MakerOption("a", int, 1, "")), make=_toy_make)
    R.dataset_makers()  # bev registers itself
    with pytest.raises(ValueError, match="registered already"):
        R.register_maker(R.DatasetMaker("bev", "another bev", (), make=_toy_make))


def test_cli_lists_plants_and_their_options(toy, capsys):
    assert run(["datasets", "make", "--help"]) == 0
    out = capsys.readouterr().out
    assert "bev" in out and "toy" in out and "A toy plant." in out
    assert run(["datasets", "make", "toy", "--help"]) == 0
    out = capsys.readouterr().out
    for flag in ("--samples", "--level", "--mode", "--ideal", "--dataset", "--force", "--store", "--out"):
        assert flag in out


def test_cli_runs_a_registered_maker(toy, tmp_path, capsys):
    st, out = tmp_path / "s", tmp_path / "r"
    assert run(["datasets", "make", "toy", "--samples", "7", "--ideal", "--store", str(st), "--out", str(out), "-q"]) == 0
    summary = json.loads((out / "datasets-make-toy" / "latest" / "summary.json").read_text())
    assert summary["metrics"]["n"] == 7 and summary["metrics"]["ideal"] is True and summary["status"] == "ok"
    assert summary["checks"] == [{"name": "level", "passed": True, "message": "level too high"}]
    assert summary["command_line"] == "tmscal datasets make toy --samples 7"
    # a failed check: exit 1, the reason as the message
    assert run(["datasets", "make", "toy", "--level", "120", "--dataset", "hot", "--store", str(st), "--out", str(out), "-q"]) == 1
    summary = json.loads((out / "datasets-make-hot" / "latest" / "summary.json").read_text())
    assert summary["status"] == "acceptance_failed" and summary["message"] == "level too high"
    # options refused by click (range) or by the maker's check: exit 2, nothing written
    assert run(["datasets", "make", "toy", "--samples", "99", "--dataset", "n1", "--store", str(st), "--out", str(out), "-q"]) == 2
    assert run(["datasets", "make", "toy", "--mode", "b", "--ideal", "--dataset", "n2", "--store", str(st), "--out", str(out), "-q"]) == 2
    assert "cannot be --ideal" in capsys.readouterr().err
    assert not (st / "n1").exists() and not (st / "n2").exists() and not (out / "datasets-make-n2").exists()


def test_unknown_plant_names_the_known_ones(capsys):
    assert run(["datasets", "make", "nosuch"]) == 2
    assert "unknown plant 'nosuch'; datasets can be made from: bev, dyno" in capsys.readouterr().err


def test_library_form(toy):
    made = R.make_dataset("toy", name="mine", samples=3)
    assert made.dataset.name == "mine" and len(made.dataset.table) == 3
