"""The tracked vehicle's drive cycle and powertrain: Table S6, the generator, (S1)-(S10) by hand."""

import numpy as np
import pandas as pd
import pytest

from tmscal.errors import DataError
from tmscal.plants import cycles
from tmscal.plants import hetv_bench as HB
from tmscal.plants import hetv_cycle as HC
from tmscal.plants import hetv_powertrain as HP


def test_shipped_cycle_has_the_state_durations_of_table_s6():
    c = cycles.load_cycle_table("hetv_tracked")
    assert c.t.size == 2800 and c.t[-1] == 2799.0
    assert HC.state_durations(c["state"]) == HC.TABLE_S6
    assert sum(HC.TABLE_S6.values()) == 2800
    assert set(c.columns) == {"v_kmh", "grade_pct", "f_terrain", "steer"}


def test_shipped_cycle_is_what_its_seeded_generator_makes():
    shipped = pd.read_csv(HC.DATA)
    again = HC.reference_cycle()
    assert list(shipped.columns) == list(HC.COLUMNS)
    assert (shipped["state"] == again["state"]).all()
    for col in HC.DECIMALS:
        np.testing.assert_allclose(shipped[col], again[col], atol=1e-9, err_msg=col)


def test_cycle_speeds_are_feasible_and_where_the_states_say():
    c = cycles.load_cycle_table("hetv_tracked")
    v, state = c["v_kmh"], c["state"]
    a = np.diff(v) / 3.6
    off = np.flatnonzero(state == "off-road")
    assert v.max() <= HC.V_ROAD + 1e-9 and v[off[10:]].max() <= HC.V_OFFROAD + 1e-9  # after braking into it
    assert a.min() >= -HC.A_BRAKE - 1e-6 and a.max() < 1.5
    assert np.all(v[state == "idling"] == 0.0) and v[0] == 0.0
    assert c["grade_pct"][state == "climbing"].max() > 15.0 and c["grade_pct"][state == "descending"].min() < -10.0
    assert c["f_terrain"][state == "off-road"].min() > 0.0 and np.all(c["f_terrain"][state == "cruising"] == 0.0)
    assert np.abs(c["steer"][state == "off-road"]).max() > 0.1


def test_wltc_users_still_get_time_and_speed():
    t, v = cycles.load_cycle("wltc_class3b")
    assert (len(t), v.sum()) == (1801, pytest.approx(83758.6))
    table = cycles.load_cycle_table("wltc_class3b")
    assert set(table.columns) == {"v_kmh"} and table.column("grade_pct", 0.0).sum() == 0.0


def test_a_cycle_file_with_a_bad_cell_names_it(tmp_path, monkeypatch):
    (tmp_path / "bad.csv").write_text("t_s,v_kmh,grade_pct\n0,0,0\n1,1,x\n")
    monkeypatch.setitem(cycles.CYCLES, "bad", "bad.csv")
    monkeypatch.setattr(cycles, "DATA", tmp_path)
    cycles.load_cycle_table.cache_clear()
    try:
        with pytest.raises(DataError, match=r"column 'grade_pct', row 3"):
            cycles.load_cycle_table("bad")
    finally:
        cycles.load_cycle_table.cache_clear()


def test_training_segments_are_random_and_not_the_reference():
    a, b = HC.training_cycle(1, 1200), HC.training_cycle(2, 1200)
    assert len(a) == len(b) == 1200
    assert not np.allclose(a["v_kmh"], b["v_kmh"])
    np.testing.assert_array_equal(HC.training_cycle(1, 1200)["v_kmh"], a["v_kmh"])
    starting = np.flatnonzero(a["state"].to_numpy() == "starting")
    assert starting.size == 0 or starting.max() < 136  # starting only at the start


def test_resistances_and_motor_operating_point_by_hand():
    p, b = HP.nominal_vehicle(), HB.nominal_bench()
    v_kmh, grade = 20.0, 10.0
    n = 30
    loads = HP.drive_loads({"v_kmh": np.full(n, v_kmh), "grade_pct": np.full(n, grade)}, p, b, T_amb=15.0)
    v, alpha = v_kmh / 3.6, np.arctan(0.1)
    rho = 101325.0 / (287.05 * 288.15)
    F = (0.065 * 25000 * 9.81 * np.cos(alpha) + 0.5 * rho * 0.6 * 4.9 * v**2 + 25000 * 9.81 * np.sin(alpha))  # (S1)
    np.testing.assert_allclose(loads["F_trac"], F / 1000.0, rtol=1e-12)
    w_m = v / 0.31 * 4.0  # (S2)
    T_m = F / 2 * 0.31 / (4.0 * 0.88)  # (S3), one track
    np.testing.assert_allclose(loads["n_mL"], w_m * 30 / np.pi, rtol=1e-12)
    np.testing.assert_allclose(loads["T_mL"], T_m, rtol=1e-12)
    loss = HP.drive_loss(T_m, w_m, p)
    assert loads["P_mL"][0] == pytest.approx(T_m * w_m / 1000 + loss, rel=5e-3)  # (S4) through the bilinear table
    assert loads["Q_mL"][0] == pytest.approx(p["share_mot"] * loss, rel=5e-3)


def test_bus_power_balance_and_state_of_charge():
    c = cycles.load_cycle_table("hetv_tracked")
    p, b = HP.nominal_vehicle(), HB.nominal_bench()
    L = HP.drive_loads(c.columns, p, b)
    assert L["limited"].sum() == 0  # the storage unit's power limit is never reached on the cycle
    bus_side = np.where(L["P_batt"] > 0, p["eta_dcdc"] * L["P_batt"], L["P_batt"] / p["eta_dcdc"])
    np.testing.assert_allclose(p["eta_dcac"] * L["P_gen"] + bus_side, L["P_bus"], rtol=1e-9, atol=1e-9)  # (S10)
    np.testing.assert_allclose(L["P_bus"], L["P_mL"] + L["P_mR"] + p["P_acs"], rtol=1e-12)  # (S8)
    V_oc = p["V_oc0"] + p["V_oc1"] * L["SOC"][:-1]
    C_b = p["E_batt"] * 3.6e6 / p["V_bus"]
    np.testing.assert_allclose(np.diff(L["SOC"]), -L["P_batt"][:-1] * 1000 / (V_oc * C_b), rtol=1e-9, atol=1e-15)  # (S9)
    assert 0.5 < L["SOC"].min() and L["SOC"].max() < 0.7
    np.testing.assert_allclose(L["P_ice"], L["T_eng"] * L["n_eng"] / 9550.0)  # (S5)
    assert set(np.unique(np.round(L["n_eng"]))) >= {1500.0, 3800.0}
    assert np.mean(L["n_eng"] == 3800.0) > 0.7  # "predominantly 3800 r/min"
    assert L["n_eng"][0] == 1500.0 and np.all(L["T_eng"] <= HB.full_load_torque(L["n_eng"], b) + 1e-9)
    assert L["P_ice"].max() > 0.95 * p["P_ice_max"]
