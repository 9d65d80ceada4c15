"""The BEV TMS plant: components against ht, conservation, the flow split, a hand-calculated steady state."""

import casadi as ca
import numpy as np
import pytest

from tmscal.errors import ConfigError
from tmscal.models.simulate import simulate
from tmscal.plants import bev, coolant
from tmscal.plants import components as C
from tmscal.plants.cycles import load_cycle
from tmscal.plants.vehicle import drive_loads, nominal_vehicle

ht = pytest.importorskip("ht")


def test_wltc_class3b_is_the_shipped_trace():
    t, v = load_cycle("wltc_class3b")
    assert v.sum() == pytest.approx(83758.6, abs=1e-6)  # the checksum in tmscal/plants/data/README.md
    assert (len(t), t[-1], v.max(), v[0], v[-1]) == (1801, 1800.0, 131.3, 0.0, 0.0)


@pytest.mark.parametrize("arrangement", ["counterflow", "crossflow approximate"])
def test_effectiveness_matches_ht(arrangement):
    for ntu in (0.05, 0.3, 1.0, 2.5, 6.0):
        for cr in (0.05, 0.3, 0.7, 0.95, 0.999999):
            expected = ht.effectiveness_from_NTU(ntu, cr, subtype=arrangement)
            assert C.effectiveness(ntu, cr, arrangement) == pytest.approx(expected, rel=1e-6), (ntu, cr)
    if arrangement == "counterflow":  # the Cr = 1 limit NTU / (1 + NTU)
        assert C.effectiveness(2.0, 1.0, arrangement) == pytest.approx(ht.effectiveness_from_NTU(2.0, 1.0), rel=1e-6)


def test_boiler_effectiveness_matches_ht():
    for ntu in (0.01, 0.5, 2.0, 8.0):
        assert C.effectiveness(ntu, 0.0, "boiler") == pytest.approx(ht.effectiveness_from_NTU(ntu, 0, "boiler"), rel=1e-12)


def test_exchanger_heat_is_eps_cmin_dT_whichever_side_is_cmin():
    UA, T_h, T_c = 900.0, 60.0, 20.0
    for C_hot, C_cold in ((400.0, 1500.0), (1500.0, 400.0)):
        c_min, c_max = min(C_hot, C_cold), max(C_hot, C_cold)
        eps = ht.effectiveness_from_NTU(UA / c_min, c_min / c_max, subtype="crossflow approximate")
        Q = C.exchanger_heat(C_hot, C_cold, UA, T_h, T_c, "crossflow approximate")
        assert Q == pytest.approx(eps * c_min * (T_h - T_c), rel=1e-9)
        assert Q == pytest.approx(13_272.0, rel=1e-4)  # the same both ways: Cmin = 400 W/K, ε ≈ 0.83
    # reversed temperatures reverse the heat
    assert C.exchanger_heat(400.0, 1500.0, UA, 20.0, 60.0, "counterflow") == pytest.approx(
        -C.exchanger_heat(400.0, 1500.0, UA, 60.0, 20.0, "counterflow"))
    # and the same relations evaluate on CasADi symbols
    a = ca.SX.sym("a")
    f = ca.Function("q", [a], [C.exchanger_heat(a, 1500.0, UA, T_h, T_c, "counterflow")])
    assert float(f(400.0)) == pytest.approx(
        ht.effectiveness_from_NTU(UA / 400, 400 / 1500, "counterflow") * 400 * 40, rel=1e-9)


def test_vehicle_road_load_at_constant_speed():
    veh, plant = nominal_vehicle(), bev.nominal_params()
    loads = drive_loads(np.full(50, 100.0), veh, plant, P_aux=1.0)
    v = 100 / 3.6
    P_wheel = (veh["c_rr"] * veh["mass"] * 9.81 + 0.5 * veh["rho_air"] * veh["CdA"] * v**2) * v / 1000
    assert P_wheel == pytest.approx(12.88, abs=0.01)
    np.testing.assert_allclose(loads["P_wheel"], P_wheel, rtol=1e-12)
    np.testing.assert_allclose(loads["P_trac"], P_wheel / veh["eta_gear"], rtol=1e-12)
    I, R = loads["I_bat"], plant["R25_bat"]
    np.testing.assert_allclose((veh["OCV"] - R * I) * I, loads["P_dc"] * 1000, rtol=1e-10)
    assert I[0] == pytest.approx(1000 * loads["P_dc"][0] / veh["OCV"], rel=0.01)  # a 0.09 Ohm pack sags little


def test_vehicle_regenerates_when_braking_and_never_beyond_its_limit():
    _, v = load_cycle("wltc_class3b")
    loads = drive_loads(v, nominal_vehicle(), bev.nominal_params(), P_aux=1.0)
    braking = loads["P_wheel"] < -1
    assert braking.sum() > 200 and np.all(loads["P_trac"][braking] < 0)
    assert loads["P_trac"].min() >= -80.0 and np.all(loads["P_trac"][braking] > loads["P_wheel"][braking])
    assert 3.0 < loads["P_trac"].mean() < 10.0 and loads["P_trac"].max() < 150.0


def _random_points(rng, n):
    x = np.c_[rng.uniform(-15, 70, (n, 8)), rng.uniform(0, 1, (n, 3)), rng.uniform(0, bev.N_MAX, (n, 2))]
    u = np.c_[rng.uniform(0, 1, (n, 3)), rng.uniform(0, bev.N_MAX, (n, 2))]
    d = np.c_[rng.uniform(-15, 45, n), rng.uniform(0, 130, n), rng.uniform(-150, 300, n), rng.uniform(-60, 120, n)]
    return x, u, d


@pytest.mark.parametrize("F", [0.0, 0.3])
def test_flow_split_is_exact(F):
    rng = np.random.default_rng(3)
    params = bev.perturb(bev.nominal_params(), F, rng) if F else None
    model = bev.bev_model(params)
    i = {n: model.output_names.index(n) for n in bev.FLOWS}
    for x, u, d in zip(*_random_points(rng, 50)):
        y = model.output(x, u, d)
        assert y[i["m_2"]] == pytest.approx(0.48 * y[i["m_1"]], rel=1e-14, abs=1e-14)
        assert y[i["m_2"]] + y[i["m_3"]] == pytest.approx(y[i["m_1"]], rel=1e-14, abs=1e-14)
        assert y[i["m_4"]] + y[i["m_5"]] == pytest.approx(y[i["m_1"]], rel=1e-14, abs=1e-14)


def test_perturb_changes_every_parameter_but_not_the_split():
    nominal = bev.nominal_params()
    a = bev.perturb(nominal, 0.1, np.random.default_rng(7))
    b = bev.perturb(nominal, 0.1, np.random.default_rng(7))
    assert a == b and set(a) == set(nominal)
    ratios = np.array([a[k] / nominal[k] for k in nominal])
    assert np.all(np.abs(ratios - 1) <= 0.1) and np.all(ratios != 1.0) and ratios.std() > 0.03
    model = bev.bev_model(a)
    assert not np.allclose(model.p, bev.bev_model().p)
    x = np.r_[np.full(8, 30.0), 0.5, 0.5, 0.5, 3000, 3000]
    y = dict(zip(model.output_names, model.output(x, x[8:], [30.0, 50.0, 50.0, 10.0])))
    assert y["m_2"] / y["m_1"] == pytest.approx(bev.SPLIT, rel=1e-14) and bev.SPLIT == 0.48


def test_flows_follow_pump_curve_and_closing_valves_raise_resistance():
    model = bev.bev_model()
    idx = {n: model.output_names.index(n) for n in ("m_1", "m_4", "m_7", "m_8", "Pel_ED")}

    def y(V1, V2, nE, nB):
        x = np.r_[np.full(8, 30.0), V1, V2, 0.0, nE, nB]
        return model.output(x, x[8:], [30.0, 0.0, 0.0, 0.0])

    half, full = y(0.8, 0.8, 3000, 3000), y(0.8, 0.8, 6000, 6000)
    assert full[idx["m_1"]] == pytest.approx(2 * half[idx["m_1"]], rel=1e-12)  # affinity law: Q ∝ n
    assert full[idx["Pel_ED"]] > 6 * half[idx["Pel_ED"]]  # hydraulic power ∝ n³
    m4 = [y(v, 0.5, 4000, 4000)[idx["m_4"]] for v in np.linspace(0, 1, 11)]
    assert np.all(np.diff(m4) > 0) and m4[0] < 0.02 * m4[-1]
    m8 = [y(0.5, v, 4000, 4000)[idx["m_8"]] for v in np.linspace(0, 1, 11)]
    assert np.all(np.diff(m8) > 0) and m8[0] < 0.02 * m8[-1]
    # through the chiller (0.05) rather than its bypass (0.01), the battery loop's resistance is higher
    assert y(0.5, 1.0, 4000, 4000)[idx["m_7"]] < y(0.5, 0.0, 4000, 4000)[idx["m_7"]]


def _stored_heat(P, T):
    """Heat in every thermal mass relative to 0 degC (J), written out by hand."""
    E = 1000 * (P["C_bat"] * T[0] + P["C_mot"] * T[3] + P["C_inv"] * T[4] + P["C_chg"] * T[5])
    for i, k in ((1, "2"), (2, "3"), (6, "7"), (7, "8")):
        mass = coolant.density(20.0) * P["vol_" + k] / 1000
        E += mass * coolant.enthalpy(T[i]) + 1000 * P["Cm_" + k] * T[i]
    return E


def test_closed_adiabatic_circuit_stores_the_heat_generated():
    P = bev.nominal_params()
    # no radiator, no chiller, no housing losses; constant pack resistance
    P.update(UA_chil=1e-9, hA_air0=1e-9, UA_bat_amb=0.0, UA_mot_amb=0.0, alpha_R=0.0)
    model = bev.bev_model(P)
    n = 1201
    t = np.arange(n, dtype=float)
    u = np.tile([0.5, 0.7, 0.6, 4000.0, 3000.0], (n, 1))
    u[300:, 3], u[600:, 2] = 2000.0, 0.2  # pumps and valves moving: heat moves between the circuits
    d = np.tile([20.0, 80.0, 120.0, 30.0], (n, 1))
    res = simulate(model, t, np.r_[np.full(8, 20.0), u[0]], u, d, method="rk4", substeps=bev.SUBSTEPS)
    assert res.success
    Q_in = (P["R25_bat"] * 120**2 + 1000 * (P["mot_c0"] + P["mot_cv"] * 80 + P["mot_cP"] * 30**2)
            + 1000 * (P["inv_e0"] + P["inv_eP"] * 30**2) + 1000 * P["Q_chg"])
    assert Q_in == pytest.approx(3496.0, abs=1e-9)
    stored = _stored_heat(P, res.x[-1, :8]) - _stored_heat(P, res.x[0, :8])
    assert stored == pytest.approx(Q_in * 1200.0, rel=1e-8)
    assert res.x[-1, 0] - 20.0 > 5.0 and res.x[-1, 3] - 20.0 > 15.0  # it did heat up


def test_energy_model_balance_closes():
    model = bev.bev_energy_model()
    n = 601
    rng = np.random.default_rng(0)
    u = np.repeat(np.c_[rng.uniform(0, 1, (6, 3)), rng.uniform(1000, 6000, (6, 2))], 100, axis=0)[:n]
    u = np.vstack([u, u[-1:]])[:n]
    d = np.c_[np.full(n, -15.0), np.full(n, 70.0), rng.uniform(-50, 200, n), rng.uniform(-20, 60, n)]
    res = simulate(model, np.arange(n, dtype=float), np.r_[np.full(8, -15.0), u[0], np.zeros(4)], u, d,
                   method="rk4", substeps=bev.SUBSTEPS)
    E = dict(zip(model.state_names, res.x[-1]))
    stored = res.y[-1, model.output_names.index("E_stored")] - res.y[0, model.output_names.index("E_stored")]
    assert E["E_gen"] > 500.0 and E["E_rad"] > 100.0
    assert E["E_gen"] - E["E_rad"] - E["E_chil"] - E["E_amb"] == pytest.approx(stored, rel=1e-8)
    x = res.x[0, :8]
    assert res.y[0, model.output_names.index("E_stored")] == pytest.approx(_stored_heat(bev.nominal_params(), x) / 1000, rel=1e-12)


def test_battery_circuit_steady_state_matches_hand_calculation():
    """Configuration "chiller" with the circuits apart, constant 150 A, at 35 degC ambient.

    By hand: pump curve against the loop resistance gives m_7, the valve conductances the
    chiller share s; with ε_c = 1 − exp(−UA_chil/C_8), ε_b = 1 − exp(−UA_bat/C) (C the
    battery flow's capacity rate, properties at T_2) the mixed battery inlet is
    T_in = T_2 − s·ε_c·(T_2 − T_evap), the battery outlet T_2 = T_in + ε_b·(T_1 − T_in), and the
    pack's balance R(T_1)·I² = C·s·ε_c·(T_2 − T_evap) + UA_amb·(T_1 − T_amb): two linear equations.
    """
    P = bev.nominal_params()
    P["leak"] = 1e-9  # a tight coupling valve: the circuits are apart
    model = bev.bev_model(P)
    V2, nB, I, T_amb = 0.6, 4000.0, 150.0, 35.0
    u = np.array([0.7, V2, 0.0, 3000.0, nB])
    d = np.array([T_amb, 60.0, I, 20.0])
    x = ca.SX.sym("x", model.nx)
    solve = ca.rootfinder("ss", "newton", ca.Function("g", [x], [model.f(x, u, d, model.p)]))
    xs = np.asarray(solve(np.r_[np.full(8, T_amb), u])).ravel()
    assert np.max(np.abs(model.rhs(xs, u, d))) < 1e-9
    y = dict(zip(model.output_names, model.output(xs, u, d)))

    def K(R, k):
        return 1 / np.sqrt(R + 1 / k**2)

    port = lambda v: P["kvs"] * (P["leak"] + (1 - P["leak"]) * v)  # noqa: E731
    Ka, Kb = K(P["R_chil"], port(V2)), K(P["R_chil_bp"], port(1 - V2))
    s = Ka / (Ka + Kb)
    m7 = nB / 6000 * np.sqrt(P["dp0_Bat"] / (P["a2_Bat"] + P["R_Bat"] + 1 / (Ka + Kb) ** 2))
    assert y["m_7"] == pytest.approx(m7, rel=1e-12)
    assert y["m_8"] == pytest.approx(s * m7, rel=1e-12)
    assert m7 == pytest.approx(15.93, abs=0.01)

    Te = P["Tevap_0"] + P["Tevap_amb"] * T_amb
    R25, a, UA = P["R25_bat"], P["alpha_R"], P["UA_bat_amb"]
    T1 = T2 = T_amb
    for _ in range(5):  # properties at T_2, iterated
        Cb = coolant.density(T2) * m7 / 60000 * coolant.heat_capacity(T2)
        ec, eb = 1 - np.exp(-P["UA_chil"] / (s * Cb)), 1 - np.exp(-P["UA_bat"] / Cb)
        k = s * ec
        A = np.array([[-eb, k + eb * (1 - k)], [R25 * a * I**2 + UA, Cb * k]])
        b = np.array([k * Te * (1 - eb), R25 * (1 + 25 * a) * I**2 + Cb * k * Te + UA * T_amb])
        T1, T2 = np.linalg.solve(A, b)
    T3 = T2 - ec * (T2 - Te)
    assert (T1, T2, T3) == pytest.approx((21.94, 16.75, 11.70), abs=0.01)
    # the plant integrates enthalpy with cp(T); by hand cp is taken at T_2: 0.02 K apart across the chiller
    assert xs[:3] == pytest.approx([T1, T2, T3], abs=0.03)


def test_rk4_with_the_plant_substeps_matches_cvodes():
    model = bev.bev_model()
    n = 301
    rng = np.random.default_rng(1)
    u = np.repeat(np.c_[rng.uniform(0, 1, (4, 3)), rng.uniform(1000, 6000, (4, 2))], 80, axis=0)[:n]
    d = np.c_[np.full(n, 35.0), np.full(n, 90.0), np.full(n, 80.0), np.full(n, 25.0)]
    x0 = np.r_[np.full(8, 35.0), u[0]]
    t = np.arange(n, dtype=float)
    rk4 = simulate(model, t, x0, u, d, method="rk4", substeps=bev.SUBSTEPS)
    ref = simulate(model, t, x0, u, d, method="cvodes")
    assert np.max(np.abs(rk4.y[:, :8] - ref.y[:, :8])) < 1e-3  # K, a hundredth of the thermocouple noise
    assert np.max(np.abs(rk4.y[:, 8:16] / ref.y[:, 8:16] - 1)) < 1e-3
    assert bev.fastest_eigenvalue(model) == pytest.approx(1 / 1.2, rel=1e-6)  # the ED pump lag


def test_chiller_smoothing_rounds_only_the_kink_of_the_prediction_model():
    exact, smooth = bev.bev_model(), bev.bev_model(chiller_smoothing_W=100.0)
    k = exact.output_names.index("Pel_chil")

    def pel(model, T2, T3):  # the battery node T_2 feeds the chiller; V2 = 1: all the battery flow through it
        x = np.r_[30.0, T2, T3, np.full(5, 30.0), 0.5, 1.0, 0.0, 3000.0, 3000.0]
        return model.output(x, x[8:], [30.0, 0.0, 0.0, 0.0])[k]

    # T_evap = -12 + 0.5·30 = 3 degC: a coolant at 30 degC gives kilowatts, one at 3 degC none
    hot, off = pel(exact, 30.0, 30.0), pel(exact, 3.0, 3.0)
    assert hot > 1.0 and off == 0.0
    assert pel(smooth, 30.0, 30.0) == pytest.approx(hot, rel=1e-4)  # ε²/(4Q) of heat at Q of kW
    cop = bev.chiller_cop(3.0, 30.0)
    assert pel(smooth, 3.0, 3.0) == pytest.approx(0.5 * 100.0 / 1000.0 / cop, rel=1e-9)  # ε/2 of heat at Q = 0
    assert smooth.meta["chiller_smoothing_W"] == 100.0 and "chiller_smoothing_W" not in exact.meta
    np.testing.assert_array_equal(exact.rhs(np.r_[np.full(8, 30.0), 0.5, 1.0, 0.0, 3e3, 3e3], [0.5, 1, 0, 3e3, 3e3], [30, 0, 0, 0]),
                                  smooth.rhs(np.r_[np.full(8, 30.0), 0.5, 1.0, 0.0, 3e3, 3e3], [0.5, 1, 0, 3e3, 3e3], [30, 0, 0, 0]))
    for bad in (-1.0, float("nan"), "100", True):  # a recipe's options table may carry any of these
        with pytest.raises(ConfigError, match="chiller_smoothing_W"):
            bev.bev_model(chiller_smoothing_W=bad)
