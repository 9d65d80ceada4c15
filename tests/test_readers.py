"""The readers: formats, separators, decimal marks, unit rows, brackets, MATLAB and MDF4 files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import scipy.io

from tmscal.data.readers import read_source, split_unit
from tmscal.errors import ConfigError, DataError


def write(path, text, encoding="utf-8"):
    path.write_bytes(text.encode(encoding))
    return path


def write_mat73(path, variables):
    """A MATLAB 7.3 file as MATLAB writes it: HDF5 behind a 512-byte MAT header, vectors (1, n)."""
    import h5py

    with h5py.File(path, "w", userblock_size=512) as f:
        for name, v in variables.items():
            if isinstance(v, str):
                d = f.create_dataset(name, data=np.frombuffer(v.encode("utf-16-le"), dtype=np.uint16).reshape(-1, 1))
                d.attrs["MATLAB_class"] = np.bytes_("char")
            else:
                d = f.create_dataset(name, data=np.asarray(v, dtype=float).reshape(1, -1))
                d.attrs["MATLAB_class"] = np.bytes_("double")
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    with open(path, "r+b") as fh:
        fh.write((header.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM").ljust(512, b"\0"))
    return path


# -- CSV --------------------------------------------------------------------------------------


def test_split_unit_takes_the_unit_out_of_brackets():
    assert split_unit("T_out [degC]") == ("T_out", "degC")
    assert split_unit(" n_fan[rpm] ") == ("n_fan", "rpm")
    assert split_unit("plain") == ("plain", None)
    assert split_unit("empty []") == ("empty", None)


def test_comma_separated_with_units_in_brackets(tmp_path):
    raw = read_source(write(tmp_path / "a.csv", "t [s],T_out [degC],P [kW]\n0,20.5,1.25\n1,21.0,1.5\n"))
    assert raw.names == ["t", "T_out", "P"]
    assert raw.units == {"t": "s", "T_out": "degC", "P": "kW"}
    np.testing.assert_array_equal(raw.columns["T_out"], [20.5, 21.0])
    assert raw.first_row == 2
    assert raw.options["sep"] == "," and raw.options["decimal"] == "." and not raw.options["unit_row"]


def test_european_csv_semicolons_and_decimal_commas_with_a_unit_row(tmp_path):
    path = write(tmp_path / "eu.csv", "t;T_out;P\ns;degC;kW\n0,5;20,25;1,5\n1,5;-3,75;2\n", encoding="cp1252")
    raw = read_source(path)
    assert raw.options == {"sep": ";", "decimal": ",", "unit_row": True, "encoding": "utf-8-sig"}
    assert raw.units == {"t": "s", "T_out": "degC", "P": "kW"}
    np.testing.assert_array_equal(raw.columns["t"], [0.5, 1.5])
    np.testing.assert_array_equal(raw.columns["T_out"], [20.25, -3.75])
    np.testing.assert_array_equal(raw.columns["P"], [1.5, 2.0])
    assert raw.first_row == 3


def test_tab_separated_and_windows_1252_text(tmp_path):
    path = write(tmp_path / "tab.txt", "t\tT [degC]\tnote°\n0\t1.5\t2\n1\t2.5\t3\n", encoding="cp1252")
    raw = read_source(path)
    assert raw.options["sep"] == "\t" and raw.options["encoding"] == "cp1252"
    assert raw.names == ["t", "T", "note°"]
    np.testing.assert_array_equal(raw.columns["T"], [1.5, 2.5])


def test_separator_and_decimal_overrides(tmp_path):
    # ';' separated with '.' decimals, but a comma inside a field: detection alone would be right,
    # the overrides must agree with it, and a wrong override is refused.
    path = write(tmp_path / "o.csv", "t;x\n0;1.5\n1;2.5\n")
    raw = read_source(path, sep=";", decimal=".")
    np.testing.assert_array_equal(raw.columns["x"], [1.5, 2.5])
    with pytest.raises(ConfigError, match="separator"):
        read_source(path, sep="|")
    with pytest.raises(ConfigError, match="decimal"):
        read_source(path, decimal=";")


def test_decimal_override_reads_commas_the_detection_cannot_see(tmp_path):
    # integers only in the sample: detection says '.', the override makes '1,5' a number
    path = write(tmp_path / "d.csv", "t;x\n0;1\n1;2\n")
    assert read_source(path).options["decimal"] == "."
    assert read_source(path, decimal=",").options["decimal"] == ","


def test_padded_numbers_fall_back_to_text_conversion(tmp_path):
    raw = read_source(write(tmp_path / "p.csv", "t; x\n 0; 1,5\n 1; 2,5\n"))
    np.testing.assert_array_equal(raw.columns["x"], [1.5, 2.5])
    np.testing.assert_array_equal(raw.columns["t"], [0.0, 1.0])


def test_only_requested_columns_are_read_and_missing_names_are_skipped(tmp_path):
    raw = read_source(write(tmp_path / "c.csv", "t,a,b\n0,1,2\n"), columns=["b", "zz"])
    assert list(raw.columns) == ["b"] and raw.names == ["t", "a", "b"]


def test_empty_cells_and_nan_are_missing(tmp_path):
    raw = read_source(write(tmp_path / "n.csv", "t,x\n0,1\n1,\n2,NaN\n3,4\n"))
    np.testing.assert_array_equal(np.isnan(raw.columns["x"]), [False, True, True, False])


def test_text_columns_stay_text(tmp_path):
    path = write(tmp_path / "iso.csv", "time,x\n2024-03-01T12:00:00Z,1\n2024-03-01T12:00:01Z,2\n")
    raw = read_source(path, text_columns={"time"})
    assert list(raw.columns["time"]) == ["2024-03-01T12:00:00Z", "2024-03-01T12:00:01Z"]


def test_a_header_and_unit_conflict_is_an_error(tmp_path):
    with pytest.raises(DataError, match=r"column 'T'.*\[degC\].*'K'"):
        read_source(write(tmp_path / "u.csv", "t,T [degC]\ns,K\n0,1\n"))


# -- parquet, .mat, MDF4, .dat --------------------------------------------------------------


def test_parquet_with_bracket_units_and_timestamps(tmp_path):
    path = tmp_path / "p.parquet"
    pd.DataFrame({
        "time": pd.date_range("2024-01-01", periods=3, freq="500ms"),
        "T [K]": [300.0, 301.0, 302.0],
        "n": np.array([1, 2, 3], dtype=np.int32),
    }).to_parquet(path)
    raw = read_source(path, text_columns={"time"})
    assert raw.names == ["time", "T", "n"] and raw.units == {"T": "K"}
    assert raw.columns["time"].dtype.kind == "M"
    np.testing.assert_array_equal(raw.columns["n"], [1.0, 2.0, 3.0])
    assert raw.columns["n"].dtype == np.float64


def test_mat_v5_one_variable_per_channel(tmp_path):
    path = tmp_path / "run.mat"
    scipy.io.savemat(path, {"t": np.arange(4.0), "T_out": np.array([[1.0], [2.0], [3.0], [4.0]]), "meta": "bench 3",
                            "gain": 2.0})
    raw = read_source(path)
    assert set(raw.columns) == {"t", "T_out"}
    np.testing.assert_array_equal(raw.columns["T_out"], [1.0, 2.0, 3.0, 4.0])
    assert raw.options["mat_version"] == "5"
    with pytest.raises(DataError, match="variable is a scalar"):
        read_source(path, columns=["gain"])


def test_mat_v73_through_h5py(tmp_path):
    path = write_mat73(tmp_path / "run73.mat", {"t": [0.0, 0.5, 1.0], "q": [0.1, 0.2, 0.4], "who": "rig 2"})
    raw = read_source(path)
    assert raw.options["mat_version"] == "7.3"
    assert set(raw.columns) == {"t", "q"}
    np.testing.assert_array_equal(raw.columns["q"], [0.1, 0.2, 0.4])
    with pytest.raises(DataError, match="column 'who'.*not numeric"):
        read_source(path, columns=["who"])


def test_mat_vectors_of_different_lengths_are_refused(tmp_path):
    path = tmp_path / "bad.mat"
    scipy.io.savemat(path, {"t": np.arange(4.0), "x": np.arange(3.0)})
    with pytest.raises(DataError, match="has 3 samples but 't' has 4"):
        read_source(path, columns=["t", "x"])


def test_mdf4_two_groups_at_different_rates(tmp_path):
    from asammdf import MDF, Signal

    path = tmp_path / "bench.mf4"
    fast, slow = np.arange(0, 5, 0.1), np.arange(0, 5, 1.0)
    mdf = MDF(version="4.10")
    mdf.append([Signal(20 + fast, fast, name="T_cool", unit="degC"), Signal(1000 + fast, fast, name="n_fan", unit="rpm")])
    mdf.append([Signal(slow * 2, slow, name="U_pump", unit="V")])
    mdf.save(path, overwrite=True)
    mdf.close()
    raw = read_source(path)
    assert raw.names == ["T_cool", "n_fan", "U_pump"]
    assert raw.groups == {"T_cool": 0, "n_fan": 0, "U_pump": 1}
    assert raw.units == {"T_cool": "degC", "n_fan": "rpm", "U_pump": "V"}
    t, v = raw.signals["U_pump"]
    np.testing.assert_allclose(t, slow)
    np.testing.assert_allclose(v, slow * 2)
    assert len(raw.signals["T_cool"][0]) == 50


def test_dat_columns_come_from_the_caller(tmp_path):
    path = write(tmp_path / "d.dat", "  1.0e+000\t 3.0e-001\t 9.8e+001\t\n  2.0e+000\t 4.0e-001\t 9.9e+001\t\n")
    raw = read_source(path, dat_columns=["k", "q", "th"])
    np.testing.assert_array_equal(raw.columns["q"], [0.3, 0.4])
    np.testing.assert_array_equal(raw.columns["th"], [98.0, 99.0])
    with pytest.raises(ConfigError, match="no header"):
        read_source(path)
    with pytest.raises(DataError, match="has 3 columns but the channel map names 2"):
        read_source(path, dat_columns=["a", "b"])


def test_unknown_suffix_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match=r"unknown file type '\.xlsx'"):
        read_source(write(tmp_path / "x.xlsx", "t\n"))
