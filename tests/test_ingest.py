"""`tmscal ingest` end to end: the shipped DaISy recordings, cases, units, timestamps,
resampling against hand-computed values, MDF4 and MATLAB sources, safe writes, and
`tmscal datasets list|show`."""

from __future__ import annotations

import hashlib
import json
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.io

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.data.ingest import ingest as ingest_library, sources_match
from tmscal.paths import repo_root

REAL = repo_root() / "data" / "real"
HEATING = REAL / "daisy-99-001-heating-system.dat"
EXCHANGER = REAL / "daisy-97-002-exchanger.dat"
DRYER = REAL / "daisy-96-006-dryer.dat"


@pytest.fixture
def work(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def cli(work, capsys, *args):
    """``tmscal ingest ARGS --store work/store --out work/reports --quiet``; returns the exit code."""
    code = run(["ingest", *map(str, args), "--store", str(work / "store"), "--out", str(work / "reports"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 0, err
    return code


def load(work, name="d"):
    return store.load(name, work / "store")


def write(work, name, text):
    path = work / name
    path.write_text(textwrap.dedent(text).lstrip())
    return path


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- the shipped real recordings ----------------------------------------------------------------


def test_daisy_heating_system(work, capsys):
    cli(work, capsys, HEATING, "--dataset", "daisy-heating", "--channels", REAL / "daisy-heating.toml")
    ds = load(work, "daisy-heating")
    assert ds.dt == 2.0 and len(ds.table) == 801 and ds.n_cases == 1
    assert [(c.name, c.unit, c.role, c.interpolation) for c in ds.channels] == [
        ("u", "V", "input", "hold"), ("y", "degC", "output", "linear")]
    # the file's first and last lines:  0.00 9.000 129.320  /  1600.00 6.000 120.536
    assert ds.table.iloc[0][["t", "u", "y"]].tolist() == [0.0, 9.0, 129.32]
    assert ds.table.iloc[-1][["t", "u", "y"]].tolist() == [1600.0, 6.0, 120.536]
    assert ds.cases[0]["label"] == "daisy-99-001-heating-system" and ds.cases[0]["duration_s"] == 1600.0
    assert ds.cases[0]["steady_state_u_V"] == 6.0
    src = ds.provenance["sources"][0]
    assert src["sha256"] == sha256(HEATING) and src["format"] == "dat"
    assert ds.provenance["channel_map"]["sha256"] == sha256(REAL / "daisy-heating.toml")
    assert "--channels" in ds.provenance["command_line"]


def test_daisy_exchanger(work, capsys):
    cli(work, capsys, EXCHANGER, "--dataset", "daisy-exchanger", "--channels", REAL / "daisy-exchanger.toml")
    ds = load(work, "daisy-exchanger")
    assert ds.dt == 1.0 and len(ds.table) == 4000
    assert [(c.name, c.unit, c.quantity, c.role) for c in ds.channels] == [
        ("q", "1", "dimensionless", "input"), ("th", "degC", "temperature", "output")]
    assert ds.table["t"].iloc[-1] == 3999.0
    assert ds.table.iloc[0][["q", "th"]].tolist() == [0.3, 98.6281]


def test_shipped_datasets_match_their_sources():
    """The datasets shipped at the repo root are the ingest of the shipped recordings."""
    for name, src, cmap in [("daisy-heating", HEATING, "daisy-heating.toml"), ("daisy-exchanger", EXCHANGER, "daisy-exchanger.toml"),
                            ("daisy-dryer", DRYER, "daisy-dryer.toml")]:
        assert sources_match(name, [src], REAL / cmap, store=repo_root() / "datasets"), name
        shipped = store.load(name, repo_root() / "datasets")
        fresh = ingest_library([src], name=name, channel_map=REAL / cmap)
        pd.testing.assert_frame_equal(shipped.table, fresh.table)


# -- cases --------------------------------------------------------------------------------------


def test_case_column_splits_one_file_and_cases_table_adds_attributes(work, capsys):
    src = write(work, "sweep.csv", """
        run,t,T [degC]
        a,10,1
        a,11,2
        b,0,5
        a,12,3
        b,2,6
        b,4,7
        """)
    cmap = write(work, "map.toml", """
        [channels.T]
        role = "output"
        [channels.t]
        role = "time"
        [cases.a]
        climate = "cold"
        [cases.b]
        climate = "hot"
        configuration = "heat pump"
        """)
    cli(work, capsys, src, "--dataset", "d", "--case-column", "run", "--channels", cmap)
    ds = load(work)
    assert ds.table["case"].tolist() == [0, 0, 0, 1, 1, 1]
    assert ds.table["t"].tolist() == [0.0, 1.0, 2.0, 0.0, 2.0, 4.0]
    assert ds.table["T"].tolist() == [1.0, 2.0, 3.0, 5.0, 6.0, 7.0]
    assert [(c["label"], c.get("climate"), c.get("configuration"), c["samples"], c["duration_s"]) for c in ds.cases] == [
        ("a", "cold", None, 3, 2.0), ("b", "hot", "heat pump", 3, 4.0)]
    assert ds.dt is None  # case b steps by 2 s, case a by 1 s


def test_several_files_are_several_cases(work, capsys):
    a = write(work, "run_a.csv", "t,T [K]\n0,300\n1,301\n")
    b = write(work, "run_b.csv", "t,T [degF]\n0,212\n1,32\n2,50\n")
    cmap = write(work, "map.toml", """
        [channels.t]
        role = "time"
        [channels.T]
        role = "state"
        unit = "degC"
        [cases."run_a.csv"]
        configuration = "baseline"
        [cases.run_b]
        configuration = "swapped engine"
        """)
    cli(work, capsys, a, b, "--dataset", "d", "--channels", cmap)
    ds = load(work)
    np.testing.assert_allclose(ds.table["T"], [26.85, 27.85, 100.0, 0.0, 10.0], atol=1e-12)
    assert ds.table["case"].tolist() == [0, 0, 1, 1, 1]
    assert [c["configuration"] for c in ds.cases] == ["baseline", "swapped engine"]
    assert ds.channel("T").source_unit == "K, degF"
    assert [s["cases"] for s in ds.provenance["sources"]] == [[0], [1]]
    assert ds.dt == 1.0


# -- units, timestamps, formats -------------------------------------------------------------------


def test_units_convert_and_the_map_overrides_the_files_unit(work, capsys):
    src = write(work, "eu.csv", """
        Zeit;T_ein;dT;P;Vdot;Ventil
        s;°C;K;W;l/s;%
        0;20,5;5;1500;0,5;40
        1;21,5;6;2500;1;60
        """)
    cmap = write(work, "map.toml", """
        [channels.t]
        source = "Zeit"
        role = "time"
        [channels.T_in]
        source = "T_ein"
        unit = "degC"
        source_unit = "degC"
        role = "disturbance"
        [channels.dT]
        unit = "degC"
        difference = true
        role = "output"
        [channels.P]
        role = "output"
        [channels.Vdot]
        role = "output"
        [channels.valve]
        source = "Ventil"
        role = "input"
        interpolation = "linear"
        """)
    cli(work, capsys, src, "--dataset", "d", "--channels", cmap)
    ds = load(work)
    assert ds.table[["T_in", "dT", "P", "Vdot", "valve"]].to_numpy().tolist() == [
        [20.5, 5.0, 1.5, 30.0, 0.4], [21.5, 6.0, 2.5, 60.0, 0.6]]
    units = {c.name: (c.unit, c.source_unit) for c in ds.channels}
    assert units == {"T_in": ("degC", "degC"), "dT": ("degC", "K"), "P": ("kW", "W"), "Vdot": ("l/min", "l/s"),
                     "valve": ("1", "%")}
    assert ds.channel("valve").interpolation == "linear" and ds.channel("dT").difference
    assert ds.provenance["sources"][0]["sep"] == ";" and ds.provenance["sources"][0]["decimal"] == ","


def test_iso_timestamps_become_seconds_from_the_start(work, capsys):
    src = write(work, "log.csv", """
        timestamp,T [degC]
        2024-03-01T23:59:59.5+01:00,1
        2024-03-02T00:00:00.5+01:00,2
        2024-03-01T23:00:02Z,3
        """)
    cli(work, capsys, src, "--dataset", "d")
    ds = load(work)
    assert ds.table["t"].tolist() == [0.0, 1.0, 2.5]  # 22:59:59.5Z, 23:00:00.5Z, 23:00:02Z


def test_time_in_minutes_is_converted_to_seconds(work, capsys):
    src = write(work, "m.csv", "time [min],T [degC]\n0,1\n0.5,2\n1,3\n")
    cli(work, capsys, src, "--dataset", "d")
    assert load(work).table["t"].tolist() == [0.0, 30.0, 60.0]
    assert load(work).dt == 30.0


def test_jittered_sampling_is_resampled_with_a_note_and_irregular_sampling_is_kept(work, capsys):
    rng = np.random.default_rng(3)
    t = np.r_[0.0, np.cumsum(rng.uniform(0.99, 1.01, 300))]
    rows = "\n".join(f"{a:.4f},{np.sin(a / 30):.5f}" for a in t)
    src = write(work, "j.csv", "time [s],T [degC]\n" + rows + "\n")
    code = run(["ingest", str(src), "--dataset", "d", "--store", str(work / "store"), "--out", str(work / "reports")])
    err = capsys.readouterr().err
    assert code == 0 and "resampled on a 1 s step" in err and "--resample STEP" in err
    ds = load(work)
    assert ds.dt == 1.0 and ds.table["t"].iloc[-1] <= t[-1]
    assert "jitter" in ds.provenance["resampling"]["reason"]
    np.testing.assert_allclose(ds.table["T"], np.sin(ds.table["t"] / 30), atol=2e-4)  # linear interpolation
    # steps of 0.5 and 1.5 s are not jitter: kept as recorded (identify refuses them, naming --resample)
    t2 = np.cumsum(np.r_[0.0, np.tile([0.5, 1.5], 50)])
    src2 = write(work, "u.csv", "time [s],T [degC]\n" + "\n".join(f"{a},{a}" for a in t2) + "\n")
    cli(work, capsys, src2, "--dataset", "u")
    assert load(work, "u").dt is None and load(work, "u").provenance["resampling"] is None


def test_parquet_source(work, capsys):
    src = work / "log.parquet"
    pd.DataFrame({"t": [0.0, 0.5, 1.0], "p [bar]": [1.0, 1.5, 2.0]}).to_parquet(src)
    cli(work, capsys, src, "--dataset", "d")
    ds = load(work)
    assert ds.table["p"].tolist() == [100.0, 150.0, 200.0] and ds.channel("p").unit == "kPa"


@pytest.mark.parametrize("version", ["5", "7.3"])
def test_mat_sources(work, capsys, version):
    from test_readers import write_mat73

    path = work / f"run{version}.mat"
    variables = {"time": [0.0, 1.0, 2.0], "n_eng": [2 * np.pi, 4 * np.pi, 6 * np.pi]}
    if version == "5":
        scipy.io.savemat(path, {k: np.asarray(v) for k, v in variables.items()})
    else:
        write_mat73(path, variables)
    cmap = write(work, "map.toml", """
        [channels.t]
        source = "time"
        role = "time"
        [channels.n]
        source = "n_eng"
        unit = "rpm"
        source_unit = "rad/s"
        role = "disturbance"
        """)
    cli(work, capsys, path, "--dataset", "d", "--channels", cmap)
    ds = load(work)
    np.testing.assert_allclose(ds.table["n"], [60.0, 120.0, 180.0], rtol=1e-12)
    assert ds.provenance["sources"][0]["mat_version"] == version


# -- resampling ----------------------------------------------------------------------------------


def test_upsampling_interpolates_continuous_signals_and_holds_inputs(work, capsys):
    src = write(work, "slow.csv", "t,u [V],y [degC]\n0,9,100\n2,6,104\n4,6,103\n")
    cmap = write(work, "map.toml", '[channels.t]\nrole = "time"\n[channels.u]\nrole = "input"\n[channels.y]\nrole = "output"\n')
    cli(work, capsys, src, "--dataset", "d", "--channels", cmap, "--resample", "1s")
    ds = load(work)
    assert ds.dt == 1.0
    assert ds.table["t"].tolist() == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert ds.table["u"].tolist() == [9.0, 9.0, 6.0, 6.0, 6.0]
    assert ds.table["y"].tolist() == [100.0, 102.0, 104.0, 103.5, 103.0]
    done = ds.provenance["resampling"]["sources"]["slow.csv"]
    assert done == {"u": {"method": "hold", "from_step": 2.0}, "y": {"method": "linear", "from_step": 2.0}}


def test_downsampling_averages_centred_bins(work, capsys):
    t = np.arange(0, 10.25, 0.25)
    rows = "\n".join(f"{a},{a}" for a in t)
    src = write(work, "fast.csv", "t,x [degC]\n" + rows + "\n")
    cli(work, capsys, src, "--dataset", "d", "--resample", "1s")
    ds = load(work)
    assert ds.table["t"].tolist() == [float(k) for k in range(11)]
    # bin k is [k - 0.5, k + 0.5): samples k-0.5, k-0.25, k, k+0.25 -> mean k - 0.125;
    # the first bin holds 0 and 0.25, the last 9.5, 9.75 and 10.
    expected = [0.125] + [k - 0.125 for k in range(1, 10)] + [9.75]
    np.testing.assert_allclose(ds.table["x"], expected, rtol=0, atol=1e-12)
    assert ds.provenance["resampling"]["sources"]["fast.csv"]["x"]["method"] == "bin mean"


def test_mdf4_groups_at_different_rates_aligned_on_one_step(work, capsys):
    from asammdf import MDF, Signal

    src = work / "bench.mf4"
    fast = np.round(np.arange(0, 5, 0.1), 10)
    slow = np.arange(0, 5, 1.0)
    mdf = MDF(version="4.10")
    mdf.append([Signal(20 + fast, fast, name="T_cool", unit="K"), Signal(1000 * fast, fast, name="n_fan", unit="rpm")])
    mdf.append([Signal(2 * slow, slow, name="U_pump", unit="V")])
    mdf.save(src, overwrite=True)
    mdf.close()
    cmap = write(work, "map.toml", """
        [channels.T]
        source = "T_cool"
        unit = "degC"
        role = "state"
        [channels.n_fan]
        role = "input"
        [channels.U_pump]
        role = "input"
        """)
    cli(work, capsys, src, "--dataset", "d", "--channels", cmap, "--resample", "500ms")
    ds = load(work)
    # the groups overlap on [0, 4] s (the slow group ends at 4 s): 9 points
    assert ds.table["t"].tolist() == [0.5 * k for k in range(9)]
    # fast channels are downsampled: bin [t - 0.25, t + 0.25) holds t-0.2 .. t+0.2 (t-0.2 ..
    # t+0.2 clipped at 0 for the first), whose mean is t (0.1 for the first bin: 0, 0.1, 0.2)
    grid = np.array([0.1] + [0.5 * k for k in range(1, 9)])
    np.testing.assert_allclose(ds.table["T"], 20 + grid - 273.15, atol=1e-9)
    np.testing.assert_allclose(ds.table["n_fan"], 1000 * grid, atol=1e-6)
    # the slow input is upsampled by holding the previous value
    assert ds.table["U_pump"].tolist() == [0.0, 0.0, 2.0, 2.0, 4.0, 4.0, 6.0, 6.0, 8.0]


# -- gaps -----------------------------------------------------------------------------------------


def test_gaps_in_inputs_hold_and_gaps_at_a_case_edge_take_the_nearest_value(work, capsys):
    src = write(work, "g.csv", "case,t,u [V],y [degC]\n1,0,,1\n1,1,5,2\n1,2,,\n1,3,7,4\n2,0,1,\n2,1,2,8\n")
    cmap = write(work, "map.toml", '[channels.t]\nrole = "time"\n[channels.u]\nrole = "input"\n[channels.y]\nrole = "output"\n')
    cli(work, capsys, src, "--dataset", "d", "--channels", cmap, "--case-column", "case")
    ds = load(work)
    assert ds.table["u"].tolist() == [5.0, 5.0, 5.0, 7.0, 1.0, 2.0]
    assert ds.table["y"].tolist() == [1.0, 2.0, 3.0, 4.0, 8.0, 8.0]
    assert ds.provenance["gaps_filled"] == {"u": {"gaps": 2, "samples": 2}, "y": {"gaps": 2, "samples": 2}}


# -- safe writes, reports, datasets list/show --------------------------------------------------------


def test_never_overwrites_without_force(work, capsys):
    a = write(work, "a.csv", "t,x [degC]\n0,1\n1,2\n")
    b = write(work, "b.csv", "t,x [degC]\n0,5\n1,6\n2,7\n")
    cli(work, capsys, a, "--dataset", "d")
    parquet = work / "store" / "d" / "data.parquet"
    before = sha256(parquet)
    code = run(["ingest", str(b), "--dataset", "d", "--store", str(work / "store"), "--out", str(work / "reports"), "--quiet"])
    assert code == 2
    assert "dataset 'd' exists" in capsys.readouterr().err and "--force" in capsys.readouterr().err + "--force"
    assert sha256(parquet) == before
    assert len(list((work / "reports" / "ingest-d").glob("2*"))) == 1
    cli(work, capsys, b, "--dataset", "d", "--force")
    assert load(work).table["x"].tolist() == [5.0, 6.0, 7.0]
    assert sorted(p.name for p in (work / "store").iterdir()) == ["d"]  # no temporary left behind


def test_the_run_report_and_summary(work, capsys):
    src = write(work, "a.csv", "t,x [degC]\n0,1\n1,\n2,3\n")
    cli(work, capsys, src, "--dataset", "d")
    run_dir = work / "reports" / "ingest-d" / "latest"
    summary = json.loads((run_dir / "summary.json").read_text())
    meta = json.loads((work / "store" / "d" / "dataset.json").read_text())
    assert summary["command"] == "ingest" and summary["status"] == "ok" and summary["recipe"] is None
    assert summary["dataset"] == {"name": "d", "sha256": meta["content_sha256"]}
    assert summary["metrics"]["samples"] == 3 and summary["metrics"]["samples_filled"] == 1
    assert summary["command_line"].startswith("tmscal ingest ")
    doc = json.loads((run_dir / "artifacts" / "report.json").read_text())
    assert [s["title"] for s in doc["sections"]] == ["Dataset", "Channels", "Cases", "Gaps filled", "Resampling", "Signals"]
    channels = doc["sections"][1]["tables"][0]
    assert channels["rows"][0][:3] == ["x", "output", "degC"] and channels["rows"][0][-1] == 1
    assert (run_dir / "index.html").is_file()


def test_datasets_list_and_show(work, capsys):
    src = write(work, "a.csv", "t,T_out [K],u [V]\n0,300,1\n1,,2\n2,302,3\n")
    cli(work, capsys, src, "--dataset", "mine")
    assert run(["datasets", "list", "--store", str(work / "store")]) == 0
    listing = capsys.readouterr().out
    assert "mine" in listing and "daisy-heating" in listing  # the working store, then the shipped ones
    assert run(["datasets", "show", "mine", "--store", str(work / "store")]) == 0
    shown = capsys.readouterr().out
    for text in ("T_out", "degC", "output", "a.csv", "1 case(s), 3 samples, 2 s in all, every 1 s",
                 "gaps filled: 1 gaps, 1 samples"):
        assert text in shown, text
    assert run(["datasets", "show", "nope", "--store", str(work / "store")]) == 2
    assert "no dataset 'nope'" in capsys.readouterr().err
