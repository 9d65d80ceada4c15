"""Issue 11, ingest: bad data is refused with file, column and row (exit 2, nothing left), and
good data that used to crash (wide files, UTF-16, names that are not identifiers) is read."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.data.readers import read_source
from tmscal.errors import DataError


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def leftovers(root) -> list:
    """Anything a failed or interrupted command may leave: temporaries, locks, old copies."""
    return [p for p in root.rglob("*") if p.name.endswith((".tmp", ".lock")) or "~" in p.name]


def ingest(work, capsys, *args):
    code = run(["ingest", *map(str, args), "--store", str(work / "store"), "--out", str(work / "reports"), "--quiet"])
    return code, capsys.readouterr().err


def refused(work, capsys, *args, expect=()):
    code, err = ingest(work, capsys, *args)
    assert code == 2, err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err and "Exception ignored" not in err
    for text in expect:
        assert text in err, f"{text!r} not in {err!r}"
    assert not (work / "store").exists(), "a failed ingest made the store"
    assert not (work / "reports").exists(), "a failed ingest left a run directory"
    assert not leftovers(work)
    return err


def write(path, text, encoding="utf-8"):
    path.write_bytes(text.encode(encoding))
    return path


# -- bad data is refused with its row -----------------------------------------------------------


def test_mixed_decimal_marks_are_refused_at_the_ambiguous_cell(work, capsys):
    rows = "".join(f"{i};2{i},5\n" for i in range(60))  # decimal commas in the sniffed head ...
    src = write(work / "eu.csv", "t;x\n" + rows + "60;1.500\n")  # ... then "1.500": 1.5 or 1500?
    refused(work, capsys, src, "--dataset", "d", expect=(f"file {src}", "column 'x'", "row 62", "ambiguous decimal mark", "'1.500'"))


def test_a_decimal_comma_in_a_point_file_is_refused(work, capsys):
    src = write(work / "pt.csv", "t;x\n" + "".join(f"{i};{i}.5\n" for i in range(60)) + "60;20,5\n")
    refused(work, capsys, src, "--dataset", "d", expect=("row 62", "'20,5'", "--decimal ','"))


@pytest.mark.parametrize("cell", ["inf", "-inf", "1e400", "1.7e308", "-1.7e308"])
def test_infinite_and_absurd_values_are_refused_with_the_row(work, capsys, cell):
    src = write(work / "big.csv", f"t,x [degC]\n0,1\n1,{cell}\n2,3\n")
    refused(work, capsys, src, "--dataset", "d", expect=("column 'x'", "row 3", "not finite or larger than 1e+150"))


def test_a_dat_row_with_a_missing_field_is_refused(work, capsys):
    src = write(work / "d.dat", "0 1.0 20.0\n1 1.0 20.5\n\n2 1.5\n3 1.5 21.0\n")
    cmap = write(work / "m.toml", '[source]\ncolumns = ["t", "u", "y"]\n[channels.t]\nrole = "time"\nunit = "s"\n'
                                  '[channels.u]\nrole = "input"\nunit = "V"\n[channels.y]\nrole = "output"\nunit = "degC"\n')
    refused(work, capsys, src, "--dataset", "d", "--channels", cmap, expect=("row 4", "expected 3 fields, found 2"))


def test_a_huge_line_after_a_valid_head_is_refused_in_bounded_memory(work, capsys):
    head = "".join(f"{i},{i * 0.5}\n" for i in range(2000))
    src = work / "huge.csv"
    with open(src, "w") as fh:
        fh.write("t,x [degC]\n" + head)
        fh.write("9" * (17 << 20))  # one 17 Mi-character field without a line break
    refused(work, capsys, src, "--dataset", "d", expect=("row 2002", "longer than 16 Mi characters"))


def test_channels_option_naming_a_directory(work, capsys):
    src = write(work / "a.csv", "t,x [degC]\n0,1\n1,2\n")
    (work / "maps").mkdir()
    refused(work, capsys, src, "--dataset", "d", "--channels", work / "maps", expect=("is a directory, not a channel map",))
    (work / "maps").rmdir()


def test_mat_with_zero_length_vectors(work, capsys):
    src = work / "empty.mat"
    scipy.io.savemat(src, {"t": np.zeros(0), "x": np.zeros((1, 0))})
    refused(work, capsys, src, "--dataset", "d", expect=("no numeric data", "empty (0 samples)"))


def test_corrupted_mdf4_gives_one_line_and_no_destructor_noise(work, capsys):
    from asammdf import MDF, Signal

    good = work / "good.mf4"
    t = np.arange(0, 5, 0.1)
    mdf = MDF(version="4.10")
    mdf.append([Signal(20 + t, t, name="T", unit="degC")])
    mdf.save(good, overwrite=True)
    mdf.close()
    data = good.read_bytes()
    good.unlink()
    for cut in (64, len(data) // 2, len(data) - 10):
        src = work / f"cut{cut}.mf4"
        src.write_bytes(data[:cut])
        refused(work, capsys, src, "--dataset", "d", expect=("not a readable MDF file",))
        src.unlink()


def test_utf16_without_a_bom_is_refused_naming_the_encoding(work, capsys):
    src = work / "u16.csv"
    src.write_bytes("t,x [degC]\n0,1\n1,2\n".encode("utf-16-le"))
    refused(work, capsys, src, "--dataset", "d", expect=("UTF-16 text without a byte-order mark",))


# -- good data is read ----------------------------------------------------------------------------


@pytest.mark.parametrize("encoding", ["utf-16", "utf-32", "utf-8-sig"])
def test_utf16_and_utf32_with_a_bom_are_read(tmp_path, encoding):
    src = write(tmp_path / "u.csv", "t;T [degC]\n0;20,5\n1;21,5\n", encoding=encoding)
    raw = read_source(src)
    assert raw.names == ["t", "T"] and raw.options["encoding"] == encoding.replace("utf-16", "utf-16")
    np.testing.assert_array_equal(raw.columns["T"], [20.5, 21.5])


@pytest.mark.parametrize("n_columns", [4000, 20000])
def test_wide_csvs_are_sniffed_by_lines(tmp_path, n_columns):
    rng = np.random.default_rng(0)
    values = rng.normal(20, 1, (3, n_columns)).round(3)
    header = "t," + ",".join(f"channel_{j:05d} [degC]" for j in range(n_columns))
    rows = "".join(f"{i}," + ",".join(map(str, v)) + "\n" for i, v in enumerate(values))
    raw = read_source(write(tmp_path / "wide.csv", header + "\n" + rows))
    assert len(raw.names) == n_columns + 1 and raw.units["channel_19999" if n_columns == 20000 else "channel_03999"] == "degC"
    np.testing.assert_array_equal(raw.columns[f"channel_{n_columns - 1:05d}"], values[:, -1])


def test_rows_are_counted_as_lines_with_blank_lines_inside(tmp_path):
    src = write(tmp_path / "b.csv", "t,x\n0,1\n\n1,2\n\n\n2,oops\n")
    with pytest.raises(DataError, match=r"row 7: expected a number, found 'oops'"):
        read_source(src)


def test_a_header_with_markup_shows_in_datasets_show(work, capsys):
    src = write(work / "m.csv", "t,[/]x [degC],[bold]y[/bold] [K]\n0,1,2\n1,2,3\n")
    code, err = ingest(work, capsys, src, "--dataset", "m")
    assert code == 0, err
    assert run(["datasets", "show", "m", "--store", str(work / "store")]) == 0
    out = capsys.readouterr().out
    assert "[/]x" in out and "[bold]y" in out  # shown as written, not taken as markup


def test_ingest_leaves_nothing_when_the_report_fails(work, capsys, monkeypatch):
    import tmscal.cli.common as common

    def broken(run_dir):
        raise RuntimeError("the renderer broke")

    monkeypatch.setattr(common, "render_run", broken)
    src = write(work / "a.csv", "t,x [degC]\n0,1\n1,2\n")
    code, err = ingest(work, capsys, src, "--dataset", "d")
    assert code == 5 and err.startswith("internal error (a bug in tmscal): RuntimeError: the renderer broke")
    assert store.locate("d", work / "store") is None and not leftovers(work)
    assert not (work / "reports").exists()


def test_a_long_row_among_short_ones_is_read(tmp_path):
    src = tmp_path / "long.csv"
    src.write_text("t,note,x\n" + "".join(f"{i},a,{i}\n" for i in range(100)) + "100," + "b" * (5 << 20) + ",5\n101,c,6\n")
    raw = read_source(src, text_columns={"note"})  # a 5 Mi-character cell: larger than a block, read in larger ones
    np.testing.assert_array_equal(raw.columns["x"][-3:], [99, 5, 6])
    assert len(raw.columns["note"][100]) == 5 << 20
