"""``make_bev`` and ``tmscal datasets make bev``: balance, determinism, channels, the shipped datasets."""

import json
import shlex

import numpy as np
import pandas as pd
import pytest

from tmscal.cli.main import run
from tmscal.data import store
from tmscal.data.dataset import table_sha256
from tmscal.paths import shipped_datasets
from tmscal.plants import bev
from tmscal.plants.excitation import BY_NAME, HOLD_S, actuator_settings
from tmscal.plants.make import case_plan, make_bev
from tmscal.plants.make_report import document, metrics


@pytest.fixture(scope="module")
def small():
    """One case per configuration and climate: 8 cases."""
    return make_bev(cases=8, seed=11)


def test_every_heat_balance_closes_within_one_percent(small):
    for c in small.cases:
        b = c["heat_balance"]
        assert b["residual_pct"] <= 1.0, c["label"]
        assert b["residual_pct"] < 1e-5  # in fact to the integrator's error
        assert 1500 < b["gen_kJ"] < 4000  # 0.8-2.2 kW of losses over the WLTC
        assert b["gen_kJ"] == pytest.approx(b["rad_kJ"] + b["chil_kJ"] + b["amb_kJ"] + b["stored_kJ"] + b["residual_kJ"])
    hot_chiller = next(c for c in small.cases if c["configuration"] == "chiller" and c["climate"] == "hot")
    assert hot_chiller["heat_balance"]["chil_kJ"] > 3000 and hot_chiller["heat_balance"]["stored_kJ"] < 0


def test_channels_roles_and_case_attributes(small):
    roles = {c.name: c.role for c in small.channels}
    assert [n for n, r in roles.items() if r == "state"] == bev.TEMPERATURES
    assert [n for n, r in roles.items() if r == "input"] == ["V1", "V2", "V3", "P_ED", "P_Bat"]
    assert [n for n, r in roles.items() if r == "disturbance"] == ["T_amb", "v", "I_bat", "P_trac"]
    assert [n for n, r in roles.items() if r == "output"] == bev.FLOWS + ["Pel_ED", "Pel_Bat"]
    assert {c.name: c.unit for c in small.channels}["m_1"] == "l/min"
    assert list(small.table.columns[:2]) == ["case", "t"] and small.dt == 1.0
    assert len(small.table) == 8 * 1801
    assert [(c["configuration"], c["climate"], c["T_amb"]) for c in small.cases[:3]] == [
        ("radiator", "hot", 35.0), ("radiator", "cold", -15.0), ("chiller", "hot", 35.0)]
    for i, c in enumerate(small.cases):
        frame = small.table[small.table["case"] == i]
        assert np.all(frame["T_amb"] == c["T_amb"])
        assert np.all(np.abs(frame[bev.TEMPERATURES].iloc[0] - c["T_amb"]) < 0.5)  # starts at ambient (+ noise)
        assert c["split_max_abs_error"] < 1e-12
        lo, hi = BY_NAME[c["configuration"]].levels()
        u = frame[["V1", "V2", "V3", "P_ED", "P_Bat"]].to_numpy()
        assert np.all(u >= lo) and np.all(u <= hi)


def test_sensor_noise_has_the_stated_size():
    clean = make_bev(cases=2, seed=4, noise=0.0, jitter=0.0)
    noisy = make_bev(cases=2, seed=4, jitter=0.0)
    dT = (noisy.table["T_1"] - clean.table["T_1"]).to_numpy()
    assert dT.std() == pytest.approx(0.1, rel=0.05)
    rel = (noisy.table["m_1"] / clean.table["m_1"] - 1).to_numpy()
    assert rel.std() == pytest.approx(0.01, rel=0.05)
    rippled = make_bev(cases=2, seed=4, noise=0.0)
    ripple = (rippled.table["T_5"] - clean.table["T_5"]).to_numpy()
    assert np.abs(ripple).max() == pytest.approx(0.05, abs=0.005)
    spectrum = np.abs(np.fft.rfft(ripple[:1801]))
    assert np.argmax(spectrum) / 1801 > 0.09  # high-frequency: its peak lies above 0.09 Hz
    assert np.array_equal(clean.table["V1"], noisy.table["V1"])


def test_excitation_holds_between_30_and_300_s():
    u = actuator_settings(BY_NAME["heat_pumping"], 20_000, np.random.default_rng(0))
    for col in u.T:
        jumps = np.flatnonzero(np.diff(col)) + 1
        holds = np.diff(jumps)
        assert holds.min() >= HOLD_S[0] and holds.max() <= HOLD_S[1] and len(holds) > 50


def test_configurations_and_ambients_are_spread_evenly():
    plan = case_plan(48, (35.0, -15.0))
    counts = pd.Series([f"{c}/{a:g}" for c, a in plan]).value_counts()
    assert len(counts) == 8 and set(counts) == {6}
    plan = case_plan(12, (10.0, 45.0))
    assert sum(a == 10.0 for _, a in plan) == 6 and len({c for c, _ in plan}) == 4


def test_two_cases_regenerate_identically_whatever_the_jobs():
    a = make_bev(cases=2, seed=123, perturb=0.1)
    b = make_bev(cases=2, seed=123, perturb=0.1)
    c = make_bev(cases=2, seed=123, perturb=0.1, jobs=2)
    assert a.content_sha256() == b.content_sha256() == c.content_sha256()
    assert make_bev(cases=2, seed=124, perturb=0.1).content_sha256() != a.content_sha256()


def test_perturbed_plant_keeps_the_split_and_records_its_parameters():
    ds = make_bev(cases=1, seed=5, perturb=0.1)
    params = {k: v["value"] for k, v in ds.provenance["plant_params"].items()}
    nominal = bev.nominal_params()
    assert all(abs(params[k] / nominal[k] - 1) <= 0.1 for k in nominal)
    assert sum(params[k] != nominal[k] for k in nominal) == len(nominal)
    assert ds.cases[0]["split_max_abs_error"] < 1e-12 and ds.provenance["split"] == 0.48


def test_report_document_and_metrics(small):
    doc = document(small)
    titles = [s.title for s in doc.sections]
    assert titles[0] == "Dataset" and "Heat balance" in titles and "Flow split" in titles
    assert all(f"Configuration {k}" in titles for k in BY_NAME)
    balance = next(s for s in doc.sections if s.title == "Heat balance").tables[0]
    assert len(balance.rows) == 8 and all(r[-1] == "yes" for r in balance.rows)
    m = metrics(small)
    assert m["heat_balance_ok"] and m["split_max_abs_error_l_min"] < 1e-12
    assert m["split_ratio_logged"] == pytest.approx(0.48, abs=0.002)
    assert m["split_closure_logged_rms_pct"] == pytest.approx(1.4, abs=0.3)  # three 1 % meters


def _cli(*args):
    return run(["datasets", "make", *args])


def test_cli_makes_records_and_refuses_to_overwrite(tmp_path):
    st, out = tmp_path / "store", tmp_path / "reports"
    code = _cli("bev", "--cases", "2", "--seed", "3", "--ambients", "10,45", "--dataset", "mini",
                "--store", str(st), "--out", str(out), "--quiet")
    assert code == 0
    meta = json.loads((st / "mini" / "dataset.json").read_text())
    assert meta["provenance"]["command_line"] == (
        "tmscal datasets make bev --cases 2 --seed 3 --perturb 0 --ambients=10,45 --dataset mini")
    assert [c["climate"] for c in meta["cases"]] == ["mild", "hot"]
    summary = json.loads((out / "datasets-make-mini" / "latest" / "summary.json").read_text())
    assert summary["command"] == "datasets make" and summary["status"] == "ok"
    assert summary["dataset"]["sha256"] == meta["content_sha256"]
    assert summary["metrics"]["heat_balance_max_residual_pct"] < 1.0
    assert (out / "datasets-make-mini" / "latest" / "index.html").is_file()
    # again without --force: refused before anything is simulated or written
    assert _cli("bev", "--cases", "2", "--dataset", "mini", "--store", str(st), "--out", str(out), "--quiet") == 2
    assert json.loads((st / "mini" / "dataset.json").read_text())["content_sha256"] == meta["content_sha256"]


@pytest.mark.parametrize("args", [["bev", "--ambients", "10,warm"], ["nosuch"], ["bev", "--ambients", "80"]])
def test_cli_bad_options_exit_2_and_write_nothing(tmp_path, args, capsys):
    code = _cli(*args, "--store", str(tmp_path / "s"), "--out", str(tmp_path / "r"), "--quiet")
    assert code == 2
    assert "error:" in capsys.readouterr().err
    assert not (tmp_path / "s").exists() and not (tmp_path / "r").exists()


def _command_args(name):
    meta = json.loads((shipped_datasets() / name / "dataset.json").read_text())
    args = shlex.split(meta["provenance"]["command_line"])
    assert args[:4] == ["tmscal", "datasets", "make", "bev"]
    return meta, args[3:]


@pytest.mark.parametrize("name", ["bev", "bev-ambients"])
def test_shipped_dataset_reproduces_from_its_recorded_command(tmp_path, name):
    """The recorded command with ``--cases 2`` gives the shipped first two cases, bit for bit."""
    meta, args = _command_args(name)
    i = args.index("--cases")
    args[i + 1] = "2"
    assert _cli(*args, "--store", str(tmp_path), "--out", str(tmp_path / "r"), "--quiet") == 0
    mine = store.load(name, tmp_path).table
    shipped = store.load(name).table
    first_two = shipped[shipped["case"] < 2].reset_index(drop=True)
    assert table_sha256(mine) == table_sha256(first_two)
    assert meta["n_samples"] == len(meta["cases"]) * 1801


@pytest.mark.slow
@pytest.mark.parametrize("name", ["bev", "bev-ambients"])
def test_shipped_dataset_reproduces_in_full(tmp_path, name):
    meta, args = _command_args(name)
    assert _cli(*args, "--store", str(tmp_path), "--out", str(tmp_path / "r"), "--quiet", "--jobs", "2") == 0
    assert json.loads((tmp_path / name / "dataset.json").read_text())["content_sha256"] == meta["content_sha256"]
