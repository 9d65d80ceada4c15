"""Every bad-input class of `tmscal ingest`: exit code 2, a message naming file, column and row,
and nothing written (no dataset, no report, the source untouched)."""

from __future__ import annotations

import hashlib
import textwrap

import numpy as np
import pytest

from tmscal.cli.main import run

MAP = """
[channels.t]
role = "time"
unit = "s"

[channels.x]
role = "output"
unit = "degC"
"""


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def ingest(work, capsys, *sources, extra=()):
    """Run the CLI on ``sources``; return (exit code, stderr)."""
    code = run(["ingest", *map(str, sources), "--dataset", "d", "--store", str(work / "store"),
                "--out", str(work / "reports"), "--quiet", *extra])
    return code, capsys.readouterr().err


def assert_refused(work, capsys, source, *expected, extra=()):
    """Exit 2, every ``expected`` text in the one-line message, nothing written, source untouched."""
    before = hashlib.sha256(source.read_bytes()).hexdigest()
    code, err = ingest(work, capsys, source, extra=extra)
    assert code == 2, err
    assert err.startswith("error: ") and "Traceback" not in err
    for text in expected:
        assert text in err, f"{text!r} not in {err!r}"
    assert not (work / "store").exists() or not any((work / "store").iterdir())
    assert not (work / "reports").exists() or not any((work / "reports").rglob("*"))
    assert hashlib.sha256(source.read_bytes()).hexdigest() == before
    return err


def csv(work, name, text):
    path = work / name
    path.write_text(textwrap.dedent(text).lstrip())
    return path


def channel_map(work, text=MAP):
    path = work / "map.toml"
    path.write_text(text)
    return path


def test_empty_file(work, capsys):
    src = work / "empty.csv"
    src.write_bytes(b"")
    assert_refused(work, capsys, src, f"file {src}", "the file is empty")


def test_header_only(work, capsys):
    src = csv(work, "header.csv", "t,x\n")
    assert_refused(work, capsys, src, f"file {src}", "row 2", "header row but no data rows")


def test_header_and_unit_row_only(work, capsys):
    src = csv(work, "units.csv", "t,x\ns,degC\n")
    assert_refused(work, capsys, src, f"file {src}", "row 3", "a unit row but no data rows")


def test_no_numeric_data(work, capsys):
    src = csv(work, "words.csv", "t,x\nstart,warm\nstop,cold\n")
    assert_refused(work, capsys, src, f"file {src}", "no numeric data")


@pytest.mark.parametrize("suffix, expected", [
    (".csv", "not a text file: binary data at byte"),
    (".dat", "not a text file: binary data at byte"),
    (".parquet", "not a parquet file"),
    (".mat", "not a MATLAB .mat file"),
    (".mf4", "not a readable MDF file"),
])
def test_binary_garbage(work, capsys, suffix, expected):
    src = work / f"garbage{suffix}"
    src.write_bytes(np.random.default_rng(7).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    extra = ["--channels", str(channel_map(work, '[source]\ncolumns = ["t", "x"]\ndt = 1.0\n' + MAP))]
    assert_refused(work, capsys, src, f"file {src}", expected, extra=extra)


def test_mapped_channel_missing(work, capsys):
    src = csv(work, "run.csv", "t,T_in\n0,1\n1,2\n")
    extra = ["--channels", str(channel_map(work, MAP + 'source = "T_out"\n'))]
    assert_refused(work, capsys, src, f"file {src}", "column 'T_out'", "channel 'x' maps to this column",
                   "it has t, T_in", extra=extra)


def test_non_numeric_cell(work, capsys):
    src = csv(work, "run.csv", "t,x [degC]\n0,1.5\n1,2.5\n2,abc\n3,4\n")
    assert_refused(work, capsys, src, f"file {src}", "column 'x'", "row 4", "expected a number, found 'abc'")


def test_non_numeric_cell_in_a_european_file(work, capsys):
    src = csv(work, "eu.csv", "t;x [degC]\n0;1,5\n1;2,5\n2;3,5\n3;n/v\n")
    assert_refused(work, capsys, src, f"file {src}", "column 'x'", "row 5", "found 'n/v'")


def test_timestamps_go_backwards(work, capsys):
    src = csv(work, "run.csv", "t,x [degC]\n0,1\n1,2\n0.5,3\n2,4\n")
    assert_refused(work, capsys, src, f"file {src}", "column 't'", "row 4", "time goes backwards: 0.5 s after 1 s")


def test_timestamps_repeat(work, capsys):
    src = csv(work, "run.csv", "t,x [degC]\n0,1\n1,2\n1,3\n2,4\n")
    assert_refused(work, capsys, src, f"file {src}", "column 't'", "row 4", "time repeats: 1 s again")


def test_iso_timestamps_repeat(work, capsys):
    src = csv(work, "run.csv", "time,x [degC]\n2024-03-01T12:00:00Z,1\n2024-03-01T12:00:01Z,2\n2024-03-01T12:00:01Z,3\n")
    assert_refused(work, capsys, src, f"file {src}", "column 'time'", "row 4", "time repeats")


def test_unreadable_timestamp(work, capsys):
    src = csv(work, "run.csv", "time,x [degC]\n2024-03-01T12:00:00Z,1\nlater,2\n")
    assert_refused(work, capsys, src, f"file {src}", "column 'time'", "row 3", "found 'later'")


def _gappy(work, n_missing):
    rows = [f"{i},{'' if 2 <= i < 2 + n_missing else float(i)}" for i in range(12)]
    return csv(work, "gap.csv", "t,x [degC]\n" + "\n".join(rows) + "\n")


def test_gap_longer_than_max_gap(work, capsys):
    src = _gappy(work, 6)
    assert_refused(work, capsys, src, f"file {src}", "column 'x'", "row 4",
                   "a gap of 6 missing samples (rows 4 to 9) is longer than --max-gap 5")


def test_gap_longer_than_a_smaller_max_gap(work, capsys):
    src = _gappy(work, 3)
    assert_refused(work, capsys, src, "a gap of 3 missing samples", "--max-gap 2", extra=["--max-gap", "2"])


def test_shorter_gap_is_interpolated_and_counted(work, capsys):
    from tmscal.data import store

    src = _gappy(work, 5)
    code, err = ingest(work, capsys, src)
    assert code == 0, err
    ds = store.load("d", work / "store")
    np.testing.assert_allclose(ds.table["x"].to_numpy(), np.arange(12.0))  # linear in t over rows 4..8
    assert ds.provenance["gaps_filled"] == {"x": {"gaps": 1, "samples": 5}}


def test_unknown_unit_in_the_file(work, capsys):
    src = csv(work, "run.csv", "t,x [degR]\n0,1\n1,2\n")
    err = assert_refused(work, capsys, src, f"file {src}", "column 'x'", "unknown unit 'degR'", "allowed units are")
    assert "degC, K, degF" in err


def test_unknown_unit_in_the_channel_map(work, capsys):
    src = csv(work, "run.csv", "t,x\n0,1\n1,2\n")
    cmap = channel_map(work, MAP.replace('unit = "degC"', 'unit = "Celsius"'))
    assert_refused(work, capsys, src, str(cmap), "channel 'x'", "unknown unit 'Celsius'", extra=["--channels", str(cmap)])


def test_unit_of_the_wrong_quantity(work, capsys):
    src = csv(work, "run.csv", "t,x [kW]\n0,1\n1,2\n")
    cmap = channel_map(work)
    assert_refused(work, capsys, src, f"file {src}", "column 'x'", "'kW' measures power",
                   "declared in 'degC' (temperature)", extra=["--channels", str(cmap)])


def test_a_column_without_any_unit(work, capsys):
    src = csv(work, "run.csv", "t,x\n0,1\n1,2\n")
    assert_refused(work, capsys, src, f"file {src}", "column 'x'", "no unit")


def test_unknown_key_in_the_channel_map(work, capsys):
    src = csv(work, "run.csv", "t,x\n0,1\n1,2\n")
    cmap = channel_map(work, MAP + "intrpolation = \"hold\"\n")
    assert_refused(work, capsys, src, str(cmap), "unknown key 'channels.x.intrpolation'", extra=["--channels", str(cmap)])


def test_cases_table_naming_no_source(work, capsys):
    src = csv(work, "run.csv", "t,x\n0,1\n1,2\n")
    cmap = channel_map(work, MAP + '\n[cases.other_run]\nclimate = "cold"\n')
    assert_refused(work, capsys, src, str(cmap), "[cases] names 'other_run'", extra=["--channels", str(cmap)])


def test_mdf4_groups_at_different_rates_need_a_resample_step(work, capsys):
    from asammdf import MDF, Signal

    src = work / "bench.mf4"
    fast, slow = np.arange(0, 3, 0.5), np.arange(0, 3, 1.0)
    mdf = MDF(version="4.10")
    mdf.append([Signal(fast, fast, name="T", unit="degC")])
    mdf.append([Signal(slow, slow, name="U", unit="V")])
    mdf.save(src, overwrite=True)
    mdf.close()
    assert_refused(work, capsys, src, f"file {src}", "recorded at different times", "group 0: 6 samples every 0.5 s",
                   "group 1: 3 samples every 1 s", "--resample")
