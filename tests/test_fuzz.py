"""Property-based tests (hypothesis) of everything that reads a user's file: the readers, the
channel-map and recipe loaders, the artifact, dataset and run loaders.

Each generated input either loads correctly or fails with a :class:`~tmscal.errors.TmscalError`
(exit 2): never another exception, never a partial dataset or a leftover temporary. Short runs
in every session; ``python -m pytest -m fuzz`` runs each property over many more examples.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import scipy.io
from hypothesis import strategies as st

from _fuzz import fuzzed
from tmscal.cli.main import run
from tmscal.data import channelmap, store
from tmscal.data.ingest import ingest_to_store
from tmscal.data.readers import read_source
from tmscal.errors import TmscalError
from tmscal.paths import repo_root
from tmscal.recipes import load_recipe
from tmscal.text import one_line

ROOT = Path(tempfile.mkdtemp(prefix="tmscal-fuzz-"))
RECIPES = repo_root() / "recipes"


@contextlib.contextmanager
def scratch():
    d = Path(tempfile.mkdtemp(dir=ROOT))
    try:
        yield d
    finally:
        shutil.rmtree(d, ignore_errors=True)


def leftovers(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.endswith((".tmp", ".lock")) or "~" in p.name]


def loads_or_refuses(fn, *args, **kwargs):
    """``fn(...)``'s result, or None when it raised a TmscalError with a one-line message."""
    try:
        return fn(*args, **kwargs)
    except TmscalError as exc:
        text = str(exc)
        assert text and "\n" not in one_line(text) and "https://" not in text, text
        return None


def ingest_file(d: Path, path: Path, **options):
    """Ingest ``path`` into ``d/store``: the dataset, or None with nothing written."""
    result = loads_or_refuses(ingest_to_store, [path], name="fz", store=d / "store", **options)
    assert not leftovers(d), leftovers(d)
    if result is None:
        assert store.locate("fz", d / "store") is None
        return None
    ds, _ = result
    back = store.load("fz", d / "store")
    assert back.content_sha256() == ds.content_sha256()
    values = back.table.drop(columns=["case"]).to_numpy(dtype=float)
    assert np.all(np.isfinite(values)), "a stored dataset holds a non-finite value"
    return back


# -- strategies -----------------------------------------------------------------------------------

HOSTILE = ["T-out", "T out", "[/]x", "[bold]y", "<script>", "ünïcödé", 'q"uote', "case", "t", "", " ",
           "z [nonsense]", "time", "\u202e", "emoji🔥", "semi;colon", "a,b", "x [degC]"]
plain_names = st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,7}", fullmatch=True)
names = st.one_of(plain_names, plain_names, plain_names, st.sampled_from(HOSTILE),
                  st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), min_size=1, max_size=8))
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
numbers = st.one_of(finite, st.sampled_from([0.0, -0.0, 1e308, -1.7e308, 5e-324, 1e150, 2e150]),
                    st.integers(-10**20, 10**20))
WEIRD = ["", "nan", "inf", "-inf", "1.500", "20,5", "1e400", "0x10", " 3.5 ", "N/A", "1_000", "-", "1.2.3", "١٢"]
UNITS = ["degC", "K", "%", "", "l/min", "kW", "rpm", "1", "?"]


def number_text(value, decimal: str) -> str:
    text = repr(float(value)) if isinstance(value, float) else str(value)
    return text.replace(".", decimal) if decimal != "." else text


@st.composite
def csv_texts(draw):
    """CSV-like text, mostly well formed: hostile headers, unit rows or bracket units, ``,`` ``;``
    or tab separators and either decimal mark; now and then a defect (a weird cell, a ragged row,
    a blank line, time going backwards, a cell in the other decimal mark)."""
    sep = draw(st.sampled_from([",", ";", "\t"]))
    decimal = draw(st.sampled_from([".", ","])) if sep != "," else "."
    n_cols = draw(st.integers(1, 4))
    chosen = draw(st.lists(names, min_size=n_cols, max_size=n_cols, unique=True))
    unit_row = draw(st.booleans())
    headers = ["t"] + [n if unit_row or draw(st.integers(0, 4)) == 4 else f"{n} [{draw(st.sampled_from(UNITS))}]"
                       for n in chosen]
    lines = [sep.join(headers)]
    if unit_row:
        lines.append(sep.join(["s"] + [draw(st.sampled_from(UNITS)) for _ in chosen]))
    rare = lambda: draw(st.integers(0, 19)) == 19  # noqa: E731  (hypothesis favours 0: make 0 the common case)
    t = 0.0
    for _ in range(draw(st.integers(0, 12)) if rare() else draw(st.integers(1, 12))):
        t += -1.0 if rare() else draw(st.sampled_from([1.0, 0.5, 2.0]))
        row = [number_text(t, decimal)]
        for _ in range(n_cols + (draw(st.sampled_from([-1, 1])) if rare() else 0)):
            if rare():
                other = number_text(draw(numbers), "." if decimal == "," else ",")
                row.append(draw(st.sampled_from([*WEIRD, other, number_text(draw(numbers), decimal)])))
            else:
                row.append(number_text(draw(st.floats(-1e4, 1e4, allow_nan=False)), decimal))
        lines.append(sep.join(row))
        if rare():
            lines.append("")
    return "\n".join(lines) + draw(st.sampled_from(["\n", "", "\r\n"]))


def damaged(data: bytes, draw) -> bytes:
    """``data`` truncated, with bytes overwritten, or with random bytes appended."""
    how = draw(st.sampled_from(["same", "truncate", "overwrite", "append"]))
    if how == "truncate" and data:
        return data[: draw(st.integers(0, len(data) - 1))]
    if how == "overwrite" and data:
        at = draw(st.integers(0, len(data) - 1))
        junk = draw(st.binary(min_size=1, max_size=16))
        return data[:at] + junk + data[at + len(junk):]
    if how == "append":
        return data + draw(st.binary(max_size=64))
    return data


# -- readers ----------------------------------------------------------------------------------------


@fuzzed(csv_texts(), st.sampled_from(["utf-8", "utf-16", "cp1252", "utf-8-sig"]), st.data())
def test_csv_text_ingests_or_is_refused(text, encoding, data):
    try:
        raw = text.encode(encoding)
    except UnicodeEncodeError:
        raw = text.encode("utf-8")
    raw = damaged(raw, data.draw) if data.draw(st.integers(0, 4)) == 0 else raw
    with scratch() as d:
        path = d / "log.csv"
        path.write_bytes(raw)
        ingest_file(d, path, decimal=data.draw(st.sampled_from([None, None, ".", ","])))


@st.composite
def tables(draw):
    """A valid table: distinct plain names, increasing time, finite values of moderate size."""
    n_rows = draw(st.integers(1, 15))
    n_cols = draw(st.integers(1, 4))
    col_names = draw(st.lists(st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,6}", fullmatch=True), min_size=n_cols,
                              max_size=n_cols, unique_by=str.lower).filter(lambda ns: not {"t", "case", "time", "timestamp", "datetime"} & {n.lower() for n in ns}))
    values = draw(st.lists(st.lists(st.floats(-1e6, 1e6, allow_nan=False).map(lambda v: round(v, 3)),
                                    min_size=n_cols, max_size=n_cols), min_size=n_rows, max_size=n_rows))
    return col_names, np.array(values, dtype=float).reshape(n_rows, n_cols)


@fuzzed(tables(), st.sampled_from([(",", "."), (";", ","), (";", "."), ("\t", "."), ("\t", ",")]))
def test_a_valid_csv_round_trips_exactly(table, sep_decimal):
    col_names, values = table
    sep, decimal = sep_decimal
    header = sep.join(["t"] + [f"{n} [degC]" for n in col_names])
    rows = [sep.join([str(i)] + [repr(float(v)).replace(".", decimal) for v in row]) for i, row in enumerate(values)]
    with scratch() as d:
        path = d / "ok.csv"
        path.write_text(header + "\n" + "\n".join(rows) + "\n")
        ds = ingest_file(d, path, decimal=decimal)
        assert ds is not None
        np.testing.assert_array_equal(ds.table[col_names].to_numpy(), values)


@st.composite
def dat_rows(draw):
    """Whitespace rows of three numbers (time, input, output); now and then a short or long row,
    a weird cell or a blank line."""
    rare = lambda: draw(st.integers(0, 19)) == 19  # noqa: E731
    rows = []
    for k in range(draw(st.integers(1, 10))):
        n = 3 + (draw(st.sampled_from([-1, 1, -2])) if rare() else 0)
        cells = [repr(float(k))] + [draw(st.sampled_from(WEIRD)) if rare() else repr(draw(finite)) for _ in range(n - 1)]
        rows.append(draw(st.sampled_from([" ", "\t", "  "])).join(cells[:n]))
        if rare():
            rows.append("")
    return "\n".join(rows) + "\n"


@fuzzed(dat_rows(), st.data())
def test_dat_tables_ingest_or_are_refused(text, data):
    with scratch() as d:
        path, cmap = d / "log.dat", d / "map.toml"
        path.write_bytes(damaged(text.encode(), data.draw))
        cmap.write_text('[source]\ncolumns = ["k", "u", "y"]\ndt = 1.0\n[channels.u]\nrole = "input"\nunit = "V"\n'
                        '[channels.y]\nrole = "output"\nunit = "degC"\n')
        ingest_file(d, path, channel_map=cmap)


arrays = st.one_of(
    st.lists(finite, min_size=0, max_size=6).map(np.array),
    st.sampled_from([np.zeros((0, 3)), np.zeros((2, 2)), np.array([[1.0]]), np.arange(3).reshape(1, 3), np.array(["a", "b"]),
                     np.array([1 + 2j, 3j]), np.array([True, False]), np.array([np.inf, 1.0]), np.zeros((1, 0))]),
)


@fuzzed(st.dictionaries(st.from_regex(r"[A-Za-z][A-Za-z0-9_]{0,5}", fullmatch=True), arrays, max_size=4), st.data())
def test_mat_files_ingest_or_are_refused(variables, data):
    with scratch() as d:
        path = d / "log.mat"
        buf = io.BytesIO()
        scipy.io.savemat(buf, variables)
        path.write_bytes(damaged(buf.getvalue(), data.draw))
        ingest_file(d, path)


@pytest.fixture(scope="module")
def mdf_bytes():
    from asammdf import MDF, Signal

    path = ROOT / "good.mf4"
    t = np.arange(0, 2, 0.1)
    mdf = MDF(version="4.10")
    mdf.append([Signal(20 + t, t, name="T", unit="degC"), Signal(t * 100, t, name="n", unit="rpm")])
    mdf.save(path, overwrite=True)
    mdf.close()
    return path.read_bytes()


@fuzzed(data=st.data(), ci=8)
def test_damaged_mdf4_is_refused_quietly(mdf_bytes, capfd, data):
    with scratch() as d:
        path = d / "log.mf4"
        path.write_bytes(damaged(mdf_bytes, data.draw))
        ingest_file(d, path)
    assert "Exception ignored" not in capfd.readouterr().err


@pytest.fixture(scope="module")
def parquet_bytes():
    import pyarrow as pa
    import pyarrow.parquet as pq

    buf = io.BytesIO()
    pq.write_table(pa.table({"t [s]": np.arange(5.0), "x [degC]": np.linspace(0, 1, 5), "label": list("abcde")}), buf)
    return buf.getvalue()


@fuzzed(data=st.data())
def test_damaged_parquet_is_refused(parquet_bytes, data):
    with scratch() as d:
        path = d / "log.parquet"
        path.write_bytes(damaged(parquet_bytes, data.draw))
        ingest_file(d, path)


@fuzzed(st.binary(max_size=300), st.sampled_from([".csv", ".txt", ".dat", ".mat", ".mf4", ".parquet"]))
def test_random_bytes_are_refused(blob, suffix):
    with scratch() as d:
        path = d / f"log{suffix}"
        path.write_bytes(blob)
        try:
            read_source(path, dat_columns=["t", "x"])
        except TmscalError:
            pass


# -- channel maps and recipes -------------------------------------------------------------------------

json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(-5, 10**6), finite, st.text(max_size=8),
              st.sampled_from(["time", "input", "output", "degC", "hold", "K", "%", "s"])),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=12,
)
map_keys = st.sampled_from(["role", "unit", "source", "source_unit", "difference", "interpolation", "bogus"])


@fuzzed(st.dictionaries(st.sampled_from(["source", "channels", "cases", "extra"]),
                        st.one_of(json_values, st.dictionaries(names, st.dictionaries(map_keys, json_values, max_size=4),
                                                               max_size=3)), max_size=3))
def test_channel_maps_load_or_are_refused(data):
    cmap = loads_or_refuses(channelmap.from_dict, data, path="map.toml")
    if cmap is not None:
        assert all(spec.role in channelmap.ROLES for spec in cmap.channels.values())


@fuzzed(st.text(max_size=200))
def test_channel_map_text_loads_or_is_refused(text):
    with scratch() as d:
        (d / "m.toml").write_text(text)
        loads_or_refuses(channelmap.load, d / "m.toml")


RECIPE_KEYS = ["seed", "dataset", "kind", "description", "channels.states", "filter.kind", "filter.window",
               "derivatives.method", "library.degree", "optimizer.method", "optimizer.thresholds", "split.by",
               "split.fractions", "refine.enabled", "compare", "acceptance", "bogus", "models.candidates",
               "controller.kp", "plant.name", "cycle.references.T", "stability.margin"]


@fuzzed(st.sampled_from(["daisy-heating-sindy.toml", "demo-pi.toml", "template-sindy.toml"]),
        st.lists(st.tuples(st.sampled_from(RECIPE_KEYS), json_values), max_size=3))
def test_recipes_with_overrides_load_or_are_refused(name, overrides):
    sets = [f"{k}={json.dumps(v)}" for k, v in overrides]
    command = "validate" if name.startswith("demo") else "identify"
    loads_or_refuses(load_recipe, RECIPES / name, command, overrides=sets)


# -- artifacts, datasets, runs --------------------------------------------------------------------------


def mutate(doc, draw):
    """``doc`` (JSON) with one value somewhere replaced, deleted or retyped."""
    doc = copy.deepcopy(doc)
    node, path = doc, []
    while isinstance(node, (dict, list)) and node and draw(st.integers(0, 3)):
        key = draw(st.sampled_from(sorted(node) if isinstance(node, dict) else range(len(node))))
        path.append((node, key))
        node = node[key]
    if not path:
        return draw(json_values)
    parent, key = path[-1]
    if draw(st.booleans()) and isinstance(parent, dict):
        del parent[key]
    else:
        parent[key] = draw(json_values)
    return doc


@pytest.fixture(scope="module")
def sindy_artifact():
    from tmscal.identify.sindy.model import SindyModel
    from tmscal.identify.sindy.terms import library, polynomial
    from tmscal.models.protocol import Signal

    lib = library(["x", "u"], polynomial(["x", "u"], 2))
    model = SindyModel(terms=lib, coef=np.linspace(-1, 1, len(lib))[:, None], states=[Signal("x", "degC")],
                       inputs=[Signal("u", "1")], disturbances=[])
    d = ROOT / "artifact"
    d.mkdir(exist_ok=True)
    return model.save(d / "m"), model.save_model(d / "g", "g")


@fuzzed(data=st.data(), generic=st.booleans())
def test_tampered_model_artifacts_load_or_are_refused(sindy_artifact, data, generic):
    from tmscal.identify.sindy.model import SindyModel
    from tmscal.models.artifacts import load_model

    source = sindy_artifact[1 if generic else 0]
    with scratch() as d:
        target = d / source.name
        target.write_text(json.dumps(mutate(json.loads(source.read_text()), data.draw)))
        npz = source.with_suffix(".npz")
        (d / npz.name).write_bytes(npz.read_bytes() if data.draw(st.booleans()) else damaged(npz.read_bytes(), data.draw))
        loads_or_refuses(load_model if generic else SindyModel.load, target)


@fuzzed(st.data(), st.sampled_from(["meta", "parquet"]))
def test_tampered_datasets_load_or_are_refused(data, what):
    with scratch() as d:
        shutil.copytree(store.locate("daisy-heating"), d / "daisy-heating")
        meta_path, parquet = d / "daisy-heating" / "dataset.json", d / "daisy-heating" / "data.parquet"
        if what == "meta":
            meta_path.write_text(json.dumps(mutate(json.loads(meta_path.read_text()), data.draw)))
        else:
            parquet.write_bytes(damaged(parquet.read_bytes(), data.draw))
        ds = loads_or_refuses(store.load, "daisy-heating", d)
        if ds is not None:
            assert len(ds.case_slices()) == ds.n_cases


@pytest.fixture(scope="module")
def run_dir():
    out = ROOT / "runs"
    assert run(["validate", str(RECIPES / "demo-pi.toml"), "--out", str(out), "--quiet"]) == 0
    return (out / "demo-pi" / "latest").resolve()


@fuzzed(data=st.data(), file=st.sampled_from(["summary.json", "artifacts/report.json", "artifacts/figures.npz"]), ci=8)
def test_tampered_run_directories_render_or_are_refused(run_dir, data, file):
    from tmscal.report import render_run

    with scratch() as d:
        copy_dir = d / "run"
        shutil.copytree(run_dir, copy_dir)
        path = copy_dir / file
        if path.suffix == ".json":
            doc = mutate(json.loads(path.read_text()), data.draw)
            path.write_text(json.dumps(doc, allow_nan=True))
        else:
            path.write_bytes(damaged(path.read_bytes(), data.draw))
        loads_or_refuses(render_run, copy_dir)
        assert not leftovers(d)


def teardown_module():
    shutil.rmtree(ROOT, ignore_errors=True)
