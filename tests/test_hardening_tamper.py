"""Issue 11, tampered files: artifacts, run directories and the dataset store are user files too.
Each damage is exit 2 (an ArtifactError) naming the file and what is wrong."""

from __future__ import annotations

import hashlib
import json
import shutil

import numpy as np
import pytest

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.errors import ArtifactError
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.terms import library, polynomial
from tmscal.models.protocol import Signal
from tmscal.paths import repo_root, shipped_datasets

RECIPES = repo_root() / "recipes"


# -- artifacts ----------------------------------------------------------------------------------


@pytest.fixture
def saved(tmp_path):
    lib = library(["x", "u"], polynomial(["x", "u"], 2))
    model = SindyModel(terms=lib, coef=np.linspace(-1, 1, len(lib))[:, None], states=[Signal("x", "degC")],
                       inputs=[Signal("u", "1")], disturbances=[])
    return model.save(tmp_path / "m")


def rewrite(path, edit):
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def test_a_term_that_is_a_string(saved):
    rewrite(saved, lambda d: d["payload"]["library"]["terms"].__setitem__(1, "x"))
    with pytest.raises(ArtifactError, match=r"m\.json.*term 'x': expected an object"):
        SindyModel.load(saved)


@pytest.mark.parametrize("damage", ["not a zip", "truncated"])
def test_an_npz_that_is_not_a_zip_even_with_its_hash_updated(saved, damage):
    npz = saved.with_suffix(".npz")
    data = b"PK\x03\x04 not really" if damage == "not a zip" else npz.read_bytes()[:-40]
    npz.write_bytes(data)
    rewrite(saved, lambda d: d["arrays"].__setitem__("sha256", hashlib.sha256(data).hexdigest()))
    with pytest.raises(ArtifactError, match=r"m\.npz is not a readable \.npz archive"):
        SindyModel.load(saved)


@pytest.mark.parametrize("payload", [[], "x", None, 3])
def test_a_payload_that_is_not_an_object(saved, payload):
    rewrite(saved, lambda d: d.__setitem__("payload", payload))
    with pytest.raises(ArtifactError, match="missing key 'payload'"):
        SindyModel.load(saved)


# -- run directories ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def a_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs")
    assert run(["validate", str(RECIPES / "demo-pi.toml"), "--out", str(out), "--quiet"]) == 0
    return (out / "demo-pi" / "latest").resolve()


def damaged_run(a_run, tmp_path, file, damage):
    copy = tmp_path / "run"
    shutil.copytree(a_run, copy)
    path = copy / file
    if isinstance(damage, bytes):
        path.write_bytes(damage)
    elif path.suffix == ".json":
        path.write_text(json.dumps(damage(json.loads(path.read_text()))))
    else:
        path.write_bytes(damage(path.read_bytes()))
    return copy, path


def _drop_sections(d):
    d.pop("sections")
    return d


def _missing_array(d):
    d["sections"][-1]["figures"][0]["panels"][0]["series"][0]["y"] = "a999"
    return d


def _metrics_string(d):
    d["metrics"] = "good"
    return d


@pytest.mark.parametrize("file, damage, message", [
    ("artifacts/report.json", _drop_sections, "key 'sections' is missing"),
    ("artifacts/report.json", lambda d: [d], "key '(top level)' is list, expected an object"),
    ("artifacts/report.json", _missing_array, "names array 'a999', which figures.npz does not hold"),
    ("artifacts/figures.npz", lambda b: b[: len(b) // 2], "figures.npz: not a readable .npz archive"),
    ("summary.json", _metrics_string, "summary.json: key 'metrics' is str"),
    ("summary.json", lambda d: [d], "summary.json: expected a JSON object, found list"),
    ("summary.json", b"{not json", "summary.json: cannot read the run summary"),
])
def test_report_of_a_damaged_run_is_exit_2(a_run, tmp_path, capsys, file, damage, message):
    copy, path = damaged_run(a_run, tmp_path, file, damage)
    assert run(["report", str(copy)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err


def test_report_of_a_path_that_is_no_run(tmp_path, capsys):
    assert run(["report", str(tmp_path / "nowhere")]) == 2
    assert "no such run directory" in capsys.readouterr().err


# -- the dataset store ----------------------------------------------------------------------------


@pytest.fixture
def tampered(tmp_path):
    root = tmp_path / "store"
    shutil.copytree(shipped_datasets() / "daisy-heating", root / "daisy-heating")
    return root / "daisy-heating"


def edit_meta(ds_dir, edit):
    meta = json.loads((ds_dir / "dataset.json").read_text())
    edit(meta)
    (ds_dir / "dataset.json").write_text(json.dumps(meta))


def _extra_key(m):
    m["channels"][0]["colour"] = "red"


def _channels_not_a_list(m):
    m["channels"] = {"u": "V"}


def _corrupt_parquet(d):
    p = d / "data.parquet"
    p.write_bytes(p.read_bytes()[:100] + b"\0" * 200 + p.read_bytes()[300:])


def _drop_a_column(d):
    import pyarrow.parquet as pq

    t = pq.read_table(d / "data.parquet")
    pq.write_table(t.drop_columns(["y"]), d / "data.parquet")


def _change_a_value(d):
    import pyarrow as pa
    import pyarrow.parquet as pq

    t = pq.read_table(d / "data.parquet")
    y = t.column("y").to_numpy().copy()
    y[5] += 0.5
    pq.write_table(t.set_column(t.schema.get_field_index("y"), "y", pa.array(y)), d / "data.parquet")


@pytest.mark.parametrize("damage, message", [
    (lambda d: edit_meta(d, _extra_key), "key 'channels[0].colour' is unknown"),
    (lambda d: edit_meta(d, _channels_not_a_list), "key 'channels' is dict"),
    (_corrupt_parquet, "data.parquet: not a readable parquet table"),
    (_drop_a_column, "data.parquet: has no column 'y'"),
    (_change_a_value, "does not match the content_sha256 recorded in dataset.json"),
])
@pytest.mark.parametrize("command", ["show", "identify"])
def test_a_damaged_dataset_is_exit_2(tampered, tmp_path, capsys, damage, message, command):
    damage(tampered)
    root = str(tampered.parent)
    argv = (["datasets", "show", "daisy-heating", "--store", root] if command == "show" else
            ["identify", str(RECIPES / "daisy-heating-sindy.toml"), "--store", root, "--out", str(tmp_path / "r"), "--quiet"])
    assert run(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and "daisy-heating" in err, err


def test_data_sha256_is_checked_on_every_load(tmp_path):
    ds = store.load("daisy-heating")
    ds.name = "copy"
    path = store.save(ds, tmp_path)
    meta = json.loads((path / "dataset.json").read_text())
    assert len(meta["data_sha256"]) == 64
    _change_a_value(path)
    with pytest.raises(ArtifactError, match="does not match the data_sha256"):
        store.load("copy", tmp_path, columns=["u"])  # even a partial load
