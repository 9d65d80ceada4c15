"""The HETV TMS plant: component relations against ht and hand values, energy conservation, the capacity pins."""

import casadi as ca
import numpy as np
import pytest

from tmscal.models.simulate import choose_substeps, eigenvalues, simulate
from tmscal.plants import hetv
from tmscal.plants import components as C
from tmscal.plants import hetv_bench as HB
from tmscal.plants import hetv_powertrain as HP
from tmscal.plants.cycles import load_cycle_table

ht = pytest.importorskip("ht")


@pytest.mark.parametrize("C_cool, C_air", [(30_000.0, 16_000.0), (9_000.0, 22_000.0)])
def test_radiator_is_crossflow_eps_ntu_of_ht_and_heats_the_air(C_cool, C_air):
    UA = 9_000.0
    c_min, c_max = min(C_cool, C_air), max(C_cool, C_air)
    eps = ht.effectiveness_from_NTU(UA / c_min, c_min / c_max, subtype="crossflow approximate")
    Q, T_air_out = C.radiator(C_cool, C_air, UA, 105.0, 45.0)
    assert Q == pytest.approx(eps * c_min * 60.0, rel=1e-9)
    assert T_air_out == pytest.approx(45.0 + Q / C_air, rel=1e-12)
    # the HT core downstream sees the warmed air: less heat than with fresh air
    Q_ht, _ = C.radiator(C_cool, C_air, UA, 105.0, T_air_out)
    assert Q_ht < Q
    # symbolic form: the same numbers
    a = ca.SX.sym("a")
    f = ca.Function("q", [a], [C.radiator(C_cool, C_air, a, 105.0, 45.0)[0]])
    assert float(f(UA)) == pytest.approx(Q, rel=1e-12)


def test_film_conductance_is_two_films_in_series():
    UA = C.film_UA(250.0, 11.0, 32_000.0, 500.0, 0.8, 8_500.0, 22.0, 0.55)
    hc, ha = 32_000.0 * 0.5**0.8, 8_500.0 * 0.5**0.55
    assert UA == pytest.approx(hc * ha / (hc + ha), rel=1e-12)


def test_pump_curve_flow_meets_the_loop():
    n, dp0, a1, a2, R = 3000.0, 200.0, 0.05, 4e-4, 5e-4
    Q = C.pump_curve_flow(n, 4000.0, dp0, a1, a2, R)
    s = n / 4000.0
    assert dp0 * s**2 + a1 * s * Q - a2 * Q**2 == pytest.approx(R * Q**2, rel=1e-10)
    assert C.pump_curve_flow(2 * n / 3, 4000.0, dp0, a1, a2, R) == pytest.approx(2 * Q / 3, rel=1e-12)  # affinity


def test_fan_and_pump_power_are_S11_to_S14():
    # (S11)-(S12) by hand: 16 kg/s through a 1.0 kPa rise at 60 degC inlet, 101.3 kPa, eta 0.6
    m, T_in, dp, p, eta = 16.0, 60.0, 1000.0, 101325.0, 0.6
    dh = 1006.0 * (T_in + 273.15) * (((p + dp) / p) ** (0.4 / 1.4) - 1)
    assert C.fan_isentropic_power(m, T_in, dp, p, eta) == pytest.approx(m * dh / eta, rel=1e-12)
    assert m * dh / eta == pytest.approx(m * dp / 1.06 / eta, rel=0.01)  # ≈ V·Δp/η at a small pressure ratio
    # (S13)-(S14): 8 kg/s, 130 kPa, rho 1050, eta 0.65 -> 1.524 kW
    assert C.pump_shaft_power(8.0, 130.0, 1050.0, 0.65) == pytest.approx(8.0 * 130e3 / 1050.0 / 0.65, rel=1e-12)


def test_a_windmilling_fan_draws_no_power_and_a_driven_one_its_s11_power():
    """Ram air through a stopped or slow fan turns (S11)-(S12) negative (the pressure rise is
    negative): the fan drive gives nothing back, so the plant's P_fan is 0 there, never below."""
    model = hetv.hetv_model()
    d = np.array([25.0, 101.325, 60.0, 900.0, 1500.0, 5.0, 5.0, 10.0, 10.0])
    P = {}
    for n_fan in (0.0, 300.0, 3000.0):
        u = np.array([n_fan, 3000.0, 3000.0])
        y = dict(zip(model.output_names, model.output(hetv.initial_state(model, 25.0, u), u, d)))
        assert y["n_fan"] == n_fan and y["m_air"] > 2.0  # ram air flows through the cores either way
        P[n_fan] = y["P_fan"]
    assert P[0.0] == 0.0 and P[300.0] == 0.0
    # the same point by (S11)-(S12) is negative: that is what is clipped
    assert C.fan_isentropic_power(2.5, 25.0, -40.0, 101325.0, 0.3) < 0
    assert P[3000.0] > 3.0


def test_resistances_fit_their_pressure_drop_tables():
    rows = hetv.PRESSURE_DROP_TABLES["blk"]
    R = C.quadratic_resistance(*zip(*rows))
    q, dp = np.array(rows, dtype=float).T
    assert R == pytest.approx(np.sum(q**2 * dp) / np.sum(q**4), rel=1e-12)
    assert np.max(np.abs(R * q**2 / dp - 1)) < 0.05  # the tables are nearly quadratic
    R_par, shares = C.parallel(1e-3, 4e-3)
    assert shares[0] == pytest.approx(2 / 3) and R_par == pytest.approx(1 / (1 / np.sqrt(1e-3) + 1 / np.sqrt(4e-3)) ** 2)


def test_table2d_is_bilinear_and_clamped():
    t = C.Table2D([0.0, 1.0, 3.0], [0.0, 2.0], [[0.0, 2.0], [1.0, 5.0], [3.0, 9.0]])
    assert t(1.0, 2.0) == pytest.approx(5.0)
    assert t(0.5, 1.0) == pytest.approx(0.25 * (0 + 2 + 1 + 5))
    assert t(2.0, 0.0) == pytest.approx(2.0)  # linear between x = 1 and 3
    assert t(10.0, -5.0) == pytest.approx(3.0)  # clamped to the corner
    tab = C.Table2D.sample(lambda x, y: 2 * x + 3 * y + 1, np.linspace(0, 4, 5), np.linspace(0, 2, 3))
    np.testing.assert_allclose(tab(np.array([0.3, 3.7]), np.array([1.9, 0.2])), [2 * 0.3 + 3 * 1.9 + 1, 2 * 3.7 + 0.6 + 1])


def _cycle_run(T_amb, frac, energy=False, cycle="hetv_tracked", n=None):
    c = load_cycle_table(cycle)
    loads = HP.drive_loads(c.columns, HP.nominal_vehicle(), HB.nominal_bench(), T_amb)
    t = c.t if n is None else c.t[:n]
    d = hetv.disturbances(loads, T_amb, 101.325, c["v_kmh"])[: t.size]
    model = hetv.hetv_model(energy=energy)
    u = np.tile([frac * hetv.N_FAN_MAX, frac * hetv.N_PUMP_MAX, frac * hetv.N_PUMP_MAX], (t.size, 1))
    res = simulate(model, t, hetv.initial_state(model, T_amb, u[0]), u, d, method="rk4", substeps=hetv.SUBSTEPS)
    assert res.success, res.message
    return model, res, dict(zip(model.output_names, res.y.T))


def test_capacity_pins_at_45C_full_cooling_holds_below_115_and_half_crosses_120():
    _, _, full = _cycle_run(45.0, 1.0)
    _, _, half = _cycle_run(45.0, 0.5)
    assert full["T_high_in"].max() < 115.0
    assert half["T_high_in"].max() > 120.0
    assert 100.0 < full["T_high_in"].max()  # not so much capacity that control would not matter
    assert full["T_low_out"].max() < 75.0 < half["T_low_out"].max()


def test_energy_is_conserved_over_the_cycle():
    model, res, y = _cycle_run(25.0, 0.8, energy=True, n=900)
    E_gen, E_out = res.x[-1, model.state_names.index("E_gen")], res.x[-1, model.state_names.index("E_out")]
    stored = y["E_stored"][-1] - y["E_stored"][0]
    assert E_gen > 1e5  # kJ: the cycle's first 900 s generate heat
    assert E_gen - E_out == pytest.approx(stored, rel=2e-3)


def test_rk4_substeps_are_stable_at_the_fastest_point():
    model = hetv.hetv_model()
    lam = hetv.fastest_eigenvalue(model)
    assert 0.5 < lam < 2.0
    x0 = np.r_[np.full(5, 100.0), np.full(7, 60.0), hetv.N_FAN_MAX, hetv.N_PUMP_MAX, hetv.N_PUMP_MAX]
    d0 = np.array([25.0, 101.325, 60.0, 1900.0, 3800.0, 15.0, 15.0, 25.0, 30.0])
    assert choose_substeps(eigenvalues(model, x0, x0[12:], d0), 1.0) <= hetv.SUBSTEPS


def test_heat_map_outputs_are_the_bench_map_at_each_outlet():
    model = hetv.hetv_model()
    x = np.r_[92.0, 96.0, 97.0, 95.0, 88.0, 55.0, 58.0, 58.5, 60.0, 57.0, 62.0, 50.0, 4000.0, 3000.0, 3000.0]
    d = np.array([45.0, 95.0, 50.0, 1700.0, 3800.0, 10.0, 11.0, 20.0, 25.0])
    y = dict(zip(model.output_names, model.output(x, x[12:], d)))
    outlets = [92.0, 96.0, 97.0, 55.0, 62.0]
    expected = HB.heat([1700.0, 3800.0, outlets, 45.0, 95.0], HB.nominal_bench())
    np.testing.assert_allclose([y[k] for k in HB.OUTPUTS], expected, rtol=1e-12)
    assert y["Q_high"] == pytest.approx(sum(expected[:3]))
    assert y["Q_low"] == pytest.approx(expected[3] + expected[4] + 10 + 11 + 20 + 25)


def test_linearised_plant_is_stable_and_cooling_lowers_the_radiator_temperatures():
    from tmscal.models.linearise import equilibrium, linearise

    model = hetv.hetv_model()
    u = np.array([3500.0, 3000.0, 3000.0])
    d = np.array([45.0, 101.325, 40.0, 1500.0, 3800.0, 12.0, 12.0, 20.0, 25.0])
    x_guess = hetv.initial_state(model, 45.0, u)
    x0 = equilibrium(model, x_guess, list(range(model.nx)), u, d)
    assert np.max(np.abs(model.rhs(x0, u, d))) < 1e-6
    lin = linearise(model, x0, u, d)
    assert np.max(np.linalg.eigvals(lin.A).real) < 0
    G = lin.D - lin.C @ np.linalg.solve(lin.A, lin.B)  # steady-state gains, outputs x inputs
    i_hin, i_lout, i_fan = (model.output_names.index(k) for k in ("T_high_in", "T_low_out", "P_fan"))
    assert G[i_hin, 0] < 0 and G[i_lout, 0] < 0  # more fan: cooler radiators
    assert G[i_hin, 1] < 0 and G[i_lout, 2] < 0  # more coolant flow: cooler radiator inlet and LT outlet
    assert G[i_fan, 0] > 0 and abs(G[i_fan, 1]) < 1e-3 * G[i_fan, 0]  # the pump only warms the fans' inlet air
