"""The hybrid electric tracked vehicle's thermal-management plant (seed §S1.3).

Layout (temperatures are coolant outlet temperatures of each lumped node, degC)::

    high-temperature (HT) circuit, pump n_pump_ht
      pump ─┬─ engine block (T_blk) ──────────────┬─ hoses (T_high_in) ─ HT radiator (T_high_out) ─ pump
            ├─ first-stage intercooler (T_ic1) ───┤
            └─ inter-stage intercooler (T_ici) ───┘
    low-temperature (LT) circuit, pump n_pump_lt
      pump ─ second-stage intercooler (T_ic2) ─┬─ left motor (T_mL) ──┬─ oil cooler and hoses ─ LT radiator ─ pump
                                               ├─ right motor (T_mR) ─┤   (T_low_in)            (T_low_out)
                                               ├─ generator (T_gen) ──┤
                                               └─ controllers (T_ctl) ┘
    air: ambient ─ LT radiator ─ HT radiator ─ two fans (n_fan), which suck it through both cores

Every branch is open (the seed's proportional valves stay open in hybrid operation), so each
circuit's flow splits by fixed branch resistances; the flow itself solves the pump's head
curve against the loop resistance in closed form (:func:`~tmscal.plants.components.pump_curve_flow`),
and the fans' air flow their curve against the two cores and the ram pressure. Resistances
are fitted to per-branch pressure-drop tables (:data:`PRESSURE_DROP_TABLES`). Fan power by
(S11)–(S12), pump power by (S13)–(S14), each with an efficiency map around its
best-efficiency point. The radiators are crossflow ε-NTU exchangers whose coolant- and
air-side films both depend on their flows; the HT radiator sees the air the LT radiator
warmed.

Heat sources: the engine block, the three intercoolers and the oil cooler from the engine's
bench map (:mod:`tmscal.plants.hetv_bench`), each at its own coolant outlet temperature (or
from a fitted GRNN in its place, :func:`hetv_model` ``heat_map=``); the motors, generator and
controllers from the powertrain's look-up tables, fed in as measured disturbances
(:mod:`tmscal.plants.hetv_powertrain`). Heat is carried as enthalpy of 50 % glycol
(:mod:`tmscal.plants.coolant`), so each circuit conserves energy exactly.

Signals
-------
states
    ``T_blk T_ic1 T_ici T_high_in T_high_out T_ic2 T_mL T_mR T_gen T_ctl T_low_in T_low_out``
    (degC) and the actuators' speeds ``n_fan n_pump_ht n_pump_lt`` (r/min), each a first-order
    lag of its command.
inputs
    ``fan`` (0–5000 r/min, both fans), ``pump_ht``, ``pump_lt`` (0–4000 r/min).
disturbances
    ``T_amb`` (degC), ``p_amb`` (kPa), ``v`` (km/h), ``T_eng`` (N·m), ``n_eng`` (r/min),
    ``Q_mL Q_mR Q_gen Q_ctl`` (kW to coolant).
outputs
    the twelve temperatures; ``Q_blk Q_ic1 Q_ici Q_ic2 Q_oil`` (kW, the map's), ``Q_high``,
    ``Q_low`` (heat into each circuit), ``Q_rad_ht``, ``Q_rad_lt`` (kW to the air);
    ``V_ht``, ``V_lt`` (l/min), ``m_air`` (kg/s), ``T_air_mid``, ``T_air_out`` (degC);
    ``P_fan``, ``P_pump_ht``, ``P_pump_lt`` (kW shaft power; the fans' is never negative: ram air
    turning a slow or stopped fan gives no power back to its drive); ``n_fan n_pump_ht n_pump_lt``.

Integration
-----------
The fastest modes are the intercoolers' small coolant volumes at full flow (a few seconds)
and the actuator lags (1–2 s); the engine block's is about half a minute and the radiators'
tens of seconds, so the plant is not stiff: fixed-step RK4 with :data:`SUBSTEPS` sub-steps per
1 s sample is stable at the fastest operating point (full pumps and fans,
:func:`fastest_eigenvalue`), which a test checks.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from tmscal.errors import ConfigError, NotFoundError
from tmscal.models.protocol import Model, Signal, signals
from tmscal.plants import coolant
from tmscal.plants import components as C
from tmscal.plants import hetv_bench as HB
from tmscal.plants import parameters as PA

N_FAN_MAX = 5000.0
N_PUMP_MAX = 4000.0
FLOW_FLOOR = 1e-2
"""l/min added to each circuit's flow in the heat relations only (a stopped pump gives no 0/0)."""
AIR_FLOOR = 0.6
"""kg/s of natural draught through the cores with the fans stopped at standstill."""
FILL_T = 20.0
"""degC at which the coolant volumes are filled."""
C_AIR = 1006.0
SUBSTEPS = 2

HT_NODES = ["T_blk", "T_ic1", "T_ici", "T_high_in", "T_high_out"]
LT_NODES = ["T_ic2", "T_mL", "T_mR", "T_gen", "T_ctl", "T_low_in", "T_low_out"]
TEMPERATURES = HT_NODES + LT_NODES
ACTUATOR_STATES = ["n_fan", "n_pump_ht", "n_pump_lt"]
ACTUATORS = ["fan", "pump_ht", "pump_lt"]
DISTURBANCES = ["T_amb", "p_amb", "v", "T_eng", "n_eng", "Q_mL", "Q_mR", "Q_gen", "Q_ctl"]
DISTURBANCE_UNITS = ["degC", "kPa", "km/h", "N*m", "rpm", "kW", "kW", "kW", "kW"]
MAP_HEATS = list(HB.OUTPUTS)
OUTPUTS = (TEMPERATURES + MAP_HEATS + ["Q_high", "Q_low", "Q_rad_ht", "Q_rad_lt", "V_ht", "V_lt", "m_air",
                                       "T_air_mid", "T_air_out", "P_fan", "P_pump_ht", "P_pump_lt"] + ACTUATOR_STATES)
OUTPUT_UNITS = (["degC"] * 12 + ["kW"] * 9 + ["l/min", "l/min", "kg/s", "degC", "degC", "kW", "kW", "kW"]
                + ["rpm"] * 3)
DESCRIPTIONS = {
    "T_blk": "engine block coolant outlet", "T_ic1": "first-stage intercooler coolant outlet",
    "T_ici": "inter-stage intercooler coolant outlet", "T_high_in": "HT radiator inlet",
    "T_high_out": "HT radiator outlet", "T_ic2": "second-stage intercooler coolant outlet",
    "T_mL": "left motor coolant outlet", "T_mR": "right motor coolant outlet", "T_gen": "generator coolant outlet",
    "T_ctl": "controllers coolant outlet", "T_low_in": "LT radiator inlet (oil cooler outlet)",
    "T_low_out": "LT radiator outlet",
    "fan": "fan speed command (both fans)", "pump_ht": "HT pump speed command", "pump_lt": "LT pump speed command",
    **{k: HB.DESCRIPTIONS[k] for k in MAP_HEATS},
    "T_amb": "ambient temperature", "p_amb": "ambient pressure", "v": "vehicle speed", "T_eng": "engine torque",
    "n_eng": "engine speed", "Q_mL": "left motor heat to coolant", "Q_mR": "right motor heat to coolant",
    "Q_gen": "generator heat to coolant", "Q_ctl": "controllers' heat to coolant (inverters, rectifier, DC/DC)",
    "Q_high": "heat into the HT circuit", "Q_low": "heat into the LT circuit", "Q_rad_ht": "HT radiator heat to the air",
    "Q_rad_lt": "LT radiator heat to the air", "V_ht": "HT circuit flow", "V_lt": "LT circuit flow",
    "m_air": "air flow through both radiators", "T_air_mid": "air between the radiators",
    "T_air_out": "air after the HT radiator (the fans' inlet)", "P_fan": "both fans' shaft power (S11)-(S12), 0 when windmilling",
    "P_pump_ht": "HT pump shaft power (S13)-(S14)", "P_pump_lt": "LT pump shaft power (S13)-(S14)",
    "n_fan": "fan speed", "n_pump_ht": "HT pump speed", "n_pump_lt": "LT pump speed",
}

# Pressure-drop tables per branch (flow l/min, pressure drop kPa): the suppliers' data the
# resistances are fitted to (turbulent: nearly quadratic).
PRESSURE_DROP_TABLES = {
    "blk": ((100, 4.5), (200, 17.6), (300, 39.0), (400, 68.5)),
    "ic1": ((40, 5.6), (80, 21.5), (120, 47.5), (160, 83.0)),
    "ici": ((30, 5.9), (60, 22.8), (90, 50.4), (120, 88.1)),
    "ht_series": ((150, 8.2), (300, 32.1), (450, 71.4), (600, 125.8)),
    "ic2": ((100, 1.6), (200, 6.2), (300, 13.8), (400, 24.3)),
    "mot": ((40, 4.9), (80, 19.0), (120, 42.1), (160, 73.8)),
    "gen": ((40, 3.4), (80, 13.2), (120, 29.3), (160, 51.3)),
    "ctl": ((30, 4.3), (60, 16.6), (90, 36.9), (120, 64.6)),
    "lt_series": ((100, 4.4), (200, 17.1), (300, 37.9), (400, 66.6)),
}
"""Branches: the engine block, IC1, ICi (parallel, HT); radiator, hoses and block inlet in series
(HT); IC2 (series, LT); each motor, the generator, the controllers (parallel, LT); oil cooler,
radiator and hoses in series (LT)."""


def _resistances() -> dict[str, tuple[float, str, str]]:
    return {f"R_{k}": (C.quadratic_resistance(*zip(*rows)), "kPa/(l/min)^2", f"{k}: fitted to its pressure-drop table")
            for k, rows in PRESSURE_DROP_TABLES.items()}


PLANT = {
    # name: (nominal value, unit, description); the order is the order of the parameter vector p
    # coolant volumes and metal heat capacities of the nodes
    "vol_blk": (28.0, "l", "engine coolant jacket volume"), "Cm_blk": (140.0, "kJ/K", "engine metal taking part"),
    "vol_ic1": (2.5, "l", "IC1 coolant volume"), "Cm_ic1": (8.0, "kJ/K", "IC1 core"),
    "vol_ici": (2.0, "l", "ICi coolant volume"), "Cm_ici": (6.0, "kJ/K", "ICi core"),
    "vol_hin": (9.0, "l", "HT hoses to the radiator"), "Cm_hin": (6.0, "kJ/K", "HT hoses and tank"),
    "vol_hrad": (22.0, "l", "HT radiator coolant volume"), "Cm_hrad": (32.0, "kJ/K", "HT radiator core"),
    "vol_ic2": (2.5, "l", "IC2 coolant volume"), "Cm_ic2": (8.0, "kJ/K", "IC2 core"),
    "vol_mot": (6.0, "l", "each motor's jacket volume"), "Cm_mot": (35.0, "kJ/K", "each motor's housing and stator"),
    "vol_gen": (8.0, "l", "generator jacket volume"), "Cm_gen": (45.0, "kJ/K", "generator housing and stator"),
    "vol_ctl": (3.0, "l", "controllers' cold plates volume"), "Cm_ctl": (10.0, "kJ/K", "controllers' cold plates"),
    "vol_lin": (10.0, "l", "oil cooler and LT hoses"), "Cm_lin": (12.0, "kJ/K", "oil cooler core and hoses"),
    "vol_lrad": (18.0, "l", "LT radiator coolant volume"), "Cm_lrad": (26.0, "kJ/K", "LT radiator core"),
    # radiators (films in series; coolant side turbulent, air side louvered fins)
    "hA_c_ht": (32000.0, "W/K", "HT radiator coolant film at V_c0_ht"), "V_c0_ht": (500.0, "l/min", "reference HT flow"),
    "hA_a_ht": (8500.0, "W/K", "HT radiator air film at m_a0"),
    "hA_c_lt": (30000.0, "W/K", "LT radiator coolant film at V_c0_lt"), "V_c0_lt": (400.0, "l/min", "reference LT flow"),
    "hA_a_lt": (13000.0, "W/K", "LT radiator air film at m_a0"),
    "m_a0": (22.0, "kg/s", "reference air flow of both air films"),
    "n_cool": (0.8, "1", "exponent of the coolant films in flow"), "n_air": (0.55, "1", "exponent of the air films in flow"),
    # fans (two, in parallel, drawing air through both cores)
    "dpf0": (1500.0, "Pa", "fan shut-off pressure rise at N_FAN_MAX"),
    "af2": (10.0, "Pa/(m3/s)^2", "fan curve droop, per fan"),
    "R_air": (5.0, "Pa/(m3/s)^2", "both cores and the grilles in series, of the total air flow"),
    "k_ram": (0.3, "1", "share of the dynamic pressure of the vehicle speed reaching the cores"),
    "eta_fan": (0.62, "1", "fan peak isentropic efficiency"), "phi_fan": (10.0, "m3/s", "fan best-efficiency flow at N_FAN_MAX"),
    # pumps
    "dp0_ht": (200.0, "kPa", "HT pump shut-off head at N_PUMP_MAX"), "a1_ht": (0.05, "kPa/(l/min)", "HT pump curve slope"),
    "a2_ht": (4.0e-4, "kPa/(l/min)^2", "HT pump curve droop"),
    "eta_ht": (0.65, "1", "HT pump peak efficiency"), "phi_ht": (480.0, "l/min", "HT pump best-efficiency flow at N_PUMP_MAX"),
    "dp0_lt": (180.0, "kPa", "LT pump shut-off head at N_PUMP_MAX"), "a1_lt": (0.05, "kPa/(l/min)", "LT pump curve slope"),
    "a2_lt": (4.5e-4, "kPa/(l/min)^2", "LT pump curve droop"),
    "eta_lt": (0.62, "1", "LT pump peak efficiency"), "phi_lt": (380.0, "l/min", "LT pump best-efficiency flow at N_PUMP_MAX"),
    # actuators
    "tau_fan": (2.0, "s", "fan speed lag"), "tau_ht": (1.0, "s", "HT pump speed lag"), "tau_lt": (1.0, "s", "LT pump speed lag"),
    **_resistances(),
}
PLANT_NAMES = list(PLANT)
PARAMS = {**PLANT, **HB.BENCH}
PARAM_NAMES = list(PARAMS)
HEAT_MAPS = ("bench",)
"""Heat maps of the engine-related parts built in; a fitted GRNN (an artifact path) is the other kind."""


def nominal_params() -> dict[str, float]:
    """Nominal plant and bench-map parameters by name (units and meaning in :data:`PARAMS`)."""
    return PA.nominal(PARAMS)


# --- the equations ---------------------------------------------------------------------------
def _node(vol, Cm, T):
    """Mass (kg) and heat capacity (J/K) of a node of ``vol`` litres of coolant and ``Cm`` kJ/K of metal."""
    M = coolant.density(FILL_T) * vol / 1000.0
    return M, M * coolant.heat_capacity(T) + 1000.0 * Cm


def _mix(mdots, temps):
    """Enthalpy (J/kg) and temperature (degC) of merged streams (mass flows kg/s, temperatures degC)."""
    total = sum(mdots)
    h = sum(m * coolant.enthalpy(T) for m, T in zip(mdots, temps)) / total
    cT = sum(m * coolant.heat_capacity(T) * T for m, T in zip(mdots, temps))
    c = sum(m * coolant.heat_capacity(T) for m, T in zip(mdots, temps))
    return h, cT / c


def _pump(n, P, side, V_flow, R_loop):
    """Head (kPa), shaft power (W) of a pump at speed ``n`` delivering ``V_flow`` l/min against ``R_loop``."""
    dp = R_loop * V_flow**2
    s = n / N_PUMP_MAX + 1e-3
    eta = C.bep_efficiency(V_flow / s, P[f"phi_{side}"], P[f"eta_{side}"], 1.2, 0.15)
    rho = coolant.density(60.0)
    return dp, C.pump_shaft_power(rho * V_flow / 60000.0, dp, rho, eta)


def _equations(x, u, d, p, heat_map):
    """Symbolic ``xdot`` and outputs; ``heat_map(E_list) -> five heats (kW)`` gives the engine-related heat."""
    P = {k: p[i] for i, k in enumerate(PARAM_NAMES)}
    T = dict(zip(TEMPERATURES, (x[i] for i in range(12))))
    n_fan, n_ht, n_lt = x[12], x[13], x[14]
    T_amb, p_amb, v, T_eng, n_eng, Q_mL, Q_mR, Q_gen, Q_ctl = (d[i] for i in range(9))

    # hydraulics: closed-form flows (l/min)
    R_par_ht, (s_blk, s_ic1, s_ici) = C.parallel(P["R_blk"], P["R_ic1"], P["R_ici"])
    R_ht = R_par_ht + P["R_ht_series"]
    R_par_lt, (s_mL, s_mR, s_gen, s_ctl) = C.parallel(P["R_mot"], P["R_mot"], P["R_gen"], P["R_ctl"])
    R_lt = R_par_lt + P["R_ic2"] + P["R_lt_series"]
    V_ht = C.pump_curve_flow(n_ht, N_PUMP_MAX, P["dp0_ht"], P["a1_ht"], P["a2_ht"], R_ht)
    V_lt = C.pump_curve_flow(n_lt, N_PUMP_MAX, P["dp0_lt"], P["a1_lt"], P["a2_lt"], R_lt)
    _, W_ht = _pump(n_ht, P, "ht", V_ht, R_ht)
    _, W_lt = _pump(n_lt, P, "lt", V_lt, R_lt)

    # air: two fans against both cores and the ram pressure
    rho_air = p_amb * 1000.0 / (287.05 * (T_amb + 273.15))
    p_ram = P["k_ram"] * 0.5 * rho_air * (v / 3.6) ** 2
    s_f = n_fan / N_FAN_MAX
    V_fan = ca.sqrt((P["dpf0"] * s_f**2 + p_ram) / (P["af2"] + 4 * P["R_air"]))  # per fan, m3/s
    m_fan = 2 * rho_air * V_fan
    m_air = ca.sqrt(m_fan**2 + AIR_FLOOR**2)
    dp_fan = P["dpf0"] * s_f**2 - P["af2"] * V_fan**2
    eta_f = C.bep_efficiency(V_fan / (s_f + 1e-3), P["phi_fan"], P["eta_fan"], 1.2, 0.15)

    # coolant mass flows (kg/s) and the engine-related heat (kW) at each part's outlet temperature
    mdot_ht = coolant.density(T["T_high_out"]) * (V_ht + FLOW_FLOOR) / 60000.0
    mdot_lt = coolant.density(T["T_low_out"]) * (V_lt + FLOW_FLOOR) / 60000.0
    Q_map = heat_map([T_eng, n_eng, [T["T_blk"], T["T_ic1"], T["T_ici"], T["T_ic2"], T["T_low_in"]], T_amb, p_amb], P)
    Qb, Q1, Qi, Q2, Qo = (1000.0 * q for q in Q_map)

    h = coolant.enthalpy
    xdot = {}

    def node(name, vol, Cm, mdot, h_in, Q=0.0):
        _, Cn = _node(P[vol], P[Cm], T[name])
        xdot[name] = (mdot * (h_in - h(T[name])) + Q) / Cn

    # HT: radiator outlet -> pump -> engine | IC1 | ICi -> hoses -> radiator
    h_hout = h(T["T_high_out"])
    node("T_blk", "vol_blk", "Cm_blk", s_blk * mdot_ht, h_hout, Qb)
    node("T_ic1", "vol_ic1", "Cm_ic1", s_ic1 * mdot_ht, h_hout, Q1)
    node("T_ici", "vol_ici", "Cm_ici", s_ici * mdot_ht, h_hout, Qi)
    h_hmix, _ = _mix([s_blk * mdot_ht, s_ic1 * mdot_ht, s_ici * mdot_ht], [T["T_blk"], T["T_ic1"], T["T_ici"]])
    node("T_high_in", "vol_hin", "Cm_hin", mdot_ht, h_hmix)
    # LT: radiator outlet -> pump -> IC2 -> motors | generator | controllers -> oil cooler -> radiator
    node("T_ic2", "vol_ic2", "Cm_ic2", mdot_lt, h(T["T_low_out"]), Q2)
    h_ic2 = h(T["T_ic2"])
    for name, share, Q, vol, Cm in (("T_mL", s_mL, Q_mL, "vol_mot", "Cm_mot"), ("T_mR", s_mR, Q_mR, "vol_mot", "Cm_mot"),
                                    ("T_gen", s_gen, Q_gen, "vol_gen", "Cm_gen"), ("T_ctl", s_ctl, Q_ctl, "vol_ctl", "Cm_ctl")):
        node(name, vol, Cm, share * mdot_lt, h_ic2, 1000.0 * Q)
    h_lmix, _ = _mix([s_mL * mdot_lt, s_mR * mdot_lt, s_gen * mdot_lt, s_ctl * mdot_lt],
                     [T["T_mL"], T["T_mR"], T["T_gen"], T["T_ctl"]])
    node("T_low_in", "vol_lin", "Cm_lin", mdot_lt, h_lmix, Qo)

    # radiators: air through the LT core, then the HT core
    C_air = m_air * C_AIR
    UA_lt = C.film_UA(V_lt + FLOW_FLOOR, m_air, P["hA_c_lt"], P["V_c0_lt"], P["n_cool"], P["hA_a_lt"], P["m_a0"], P["n_air"])
    UA_ht = C.film_UA(V_ht + FLOW_FLOOR, m_air, P["hA_c_ht"], P["V_c0_ht"], P["n_cool"], P["hA_a_ht"], P["m_a0"], P["n_air"])
    Q_rad_lt, T_air_mid = C.radiator(mdot_lt * coolant.heat_capacity(T["T_low_in"]), C_air, UA_lt, T["T_low_in"], T_amb)
    Q_rad_ht, T_air_out = C.radiator(mdot_ht * coolant.heat_capacity(T["T_high_in"]), C_air, UA_ht, T["T_high_in"], T_air_mid)
    node("T_high_out", "vol_hrad", "Cm_hrad", mdot_ht, h(T["T_high_in"]), -Q_rad_ht)
    node("T_low_out", "vol_lrad", "Cm_lrad", mdot_lt, h(T["T_low_in"]), -Q_rad_lt)

    # (S11)-(S12) turn negative when the ram pressure exceeds the fan's rise (dp_fan < 0, the rotor
    # windmilling); the fan drive does not regenerate, so it then draws nothing
    W_fan = ca.fmax(C.fan_isentropic_power(m_fan, T_air_out, dp_fan, p_amb * 1000.0, eta_f, C_AIR), 0.0)
    rhs = ca.vertcat(*(xdot[k] for k in TEMPERATURES),
                     (u[0] - n_fan) / P["tau_fan"], (u[1] - n_ht) / P["tau_ht"], (u[2] - n_lt) / P["tau_lt"])
    Q_high = Q_map[0] + Q_map[1] + Q_map[2]
    Q_low = Q_map[3] + Q_map[4] + Q_mL + Q_mR + Q_gen + Q_ctl
    y = ca.vertcat(
        *(T[k] for k in TEMPERATURES), *Q_map, Q_high, Q_low, Q_rad_ht / 1000.0, Q_rad_lt / 1000.0,
        V_ht, V_lt, m_air, T_air_mid, T_air_out, W_fan / 1000.0, W_ht / 1000.0, W_lt / 1000.0, n_fan, n_ht, n_lt,
    )
    stored = sum(_node(P[vol], P[Cm], T[k])[0] * h(T[k]) + 1000.0 * P[Cm] * T[k]
                 for k, vol, Cm in zip(TEMPERATURES, _VOLS, _CMS))
    return rhs, y, stored, {"Q_gen": 1000.0 * (Q_high + Q_low), "Q_out": Q_rad_ht + Q_rad_lt}


_VOLS = ["vol_blk", "vol_ic1", "vol_ici", "vol_hin", "vol_hrad", "vol_ic2", "vol_mot", "vol_mot", "vol_gen", "vol_ctl",
         "vol_lin", "vol_lrad"]
_CMS = [v.replace("vol_", "Cm_") for v in _VOLS]


def _signals():
    states = (
        *signals(TEMPERATURES, ["degC"] * 12, [-40.0] * 12, [160.0] * 12),
        *signals(ACTUATOR_STATES, ["rpm"] * 3, [-100.0] * 3, [N_FAN_MAX + 100.0, N_PUMP_MAX + 100.0, N_PUMP_MAX + 100.0]),
    )
    inputs = signals(ACTUATORS, ["rpm"] * 3, [0.0] * 3, [N_FAN_MAX, N_PUMP_MAX, N_PUMP_MAX])
    disturbances = signals(DISTURBANCES, DISTURBANCE_UNITS, [-40, 50, 0, 0, 0, 0, 0, 0, 0],
                           [55, 110, 100, 2500, 4500, 100, 100, 100, 100])
    outputs = signals(OUTPUTS, OUTPUT_UNITS)
    params = tuple(Signal(k, v[1]) for k, v in PARAMS.items())
    return states, inputs, disturbances, outputs, params


def bench_heat_map(E, P):
    """The plant's own bench map (:func:`tmscal.plants.hetv_bench.heat`) on its parameters."""
    return HB.heat(E, P)


@lru_cache(maxsize=4)
def _functions(cache_key, energy: bool):
    """Symbols and expressions of the plant: all SX with the bench map; with a GRNN, an MX
    function calling the SX plant (the heats as an extra input) and the GRNN's MX function."""
    nx = 15 + (2 if energy else 0)
    x, u, d, p = ca.SX.sym("x", nx), ca.SX.sym("u", 3), ca.SX.sym("d", 9), ca.SX.sym("p", len(PARAM_NAMES))
    if cache_key == "bench":
        rhs, y = _assemble(x, u, d, p, bench_heat_map, energy)
        return x, u, d, p, rhs, y
    q = ca.SX.sym("q", 5)
    rhs, y = _assemble(x, u, d, p, lambda E, P: [q[i] for i in range(5)], energy)
    core = ca.Function("hetv_core", [x, u, d, p, q], [rhs, y])
    grnn = _grnn(cache_key[0]).casadi_function(MAP_HEATS)
    X, U, D, Pm = ca.MX.sym("x", nx), ca.MX.sym("u", 3), ca.MX.sym("d", 9), ca.MX.sym("p", len(PARAM_NAMES))
    outlets = [X[TEMPERATURES.index(k)] for k in ("T_blk", "T_ic1", "T_ici", "T_ic2", "T_low_in")]
    E = ca.horzcat(*(ca.vertcat(D[3], D[4], T_out, D[0], D[1]) for T_out in outlets))
    rhs_mx, y_mx = core(X, U, D, Pm, grnn(E))
    return X, U, D, Pm, rhs_mx, y_mx


def _assemble(x, u, d, p, heat_map, energy):
    rhs, y, stored, heat = _equations(x, u, d, p, heat_map)
    if energy:
        rhs = ca.vertcat(rhs, heat["Q_gen"] / 1000.0, heat["Q_out"] / 1000.0)
        y = ca.vertcat(y, stored / 1000.0)
    return rhs, y


def _grnn(path: str):
    from tmscal.identify.grnn.model import load_grnn

    grnn = load_grnn(path)
    missing = [k for k in MAP_HEATS if k not in grnn.output_names]
    if grnn.input_names != HB.INPUTS or missing:
        raise ConfigError(f"GRNN {path}: the HETV plant needs inputs {HB.INPUTS} and outputs {MAP_HEATS}; "
                          f"it has inputs {grnn.input_names} and outputs {grnn.output_names}")
    return grnn


def hetv_model(params: dict | None = None, heat_map: str = "bench", energy: bool = False) -> Model:
    """The HETV TMS plant as a :class:`~tmscal.models.protocol.Model`.

    Parameters
    ----------
    params : dict, optional
        Parameter values by name overriding the nominal ones (:data:`PARAMS`).
    heat_map : str
        ``"bench"`` (the engine's own map) or the path of a fitted GRNN artifact
        (``artifacts/grnn.json`` of a ``kind = "grnn"`` run) whose inputs are
        :data:`tmscal.plants.hetv_bench.INPUTS` and outputs include the five map heats.
    energy : bool
        Add two states integrating the heat generated and rejected to the air (kJ) and an
        output ``E_stored`` (kJ, the heat in the nodes relative to 0 degC), for the heat balance.

    Returns
    -------
    Model
        Signals as in the module notes; the CasADi functions are shared by every call with the
        same heat map.
    """
    if heat_map in HEAT_MAPS:
        key, cache_key = heat_map, heat_map
    else:
        path = Path(heat_map).expanduser().resolve()
        if not path.is_file():
            raise NotFoundError(f"HETV plant: heat_map {heat_map!r} is neither {' nor '.join(HEAT_MAPS)} nor a GRNN artifact file")
        key, cache_key = str(path), (str(path), path.stat().st_mtime_ns)  # a rewritten artifact is reloaded
    x, u, d, p, rhs, y = _functions(cache_key, bool(energy))
    states, inputs, disturbances, outputs, par = _signals()
    name = "hetv" if key == "bench" else "hetv_grnn"
    if energy:
        states = (*states, *signals(["E_gen", "E_out"], ["kJ", "kJ"]))
        outputs = (*outputs, Signal("E_stored", "kJ"))
        name += "_energy"
    return Model.from_expressions(
        name, x=x, u=u, d=d, p=p, xdot=rhs, y=y,
        states=states, inputs=inputs, disturbances=disturbances, outputs=outputs, params=par,
        p_value=PA.vector(PARAMS, params, "HETV"),
        meta={"integrator": "rk4", "substeps": SUBSTEPS, "heat_map": key, "symbolic": "SX" if key == "bench" else "MX",
              "integrator_reason": "intercooler volumes (seconds) and actuator lags (1-2 s) are the fastest modes; "
              "hydraulics are algebraic, so fixed-step RK4 with 2 sub-steps per 1 s sample is stable and accurate"},
    )


def resolve_heat_map(spec, out_root="reports") -> str:
    """A ``heat_map`` plant option as :func:`hetv_model` takes it.

    ``"bench"``; ``{run = "hetv-grnn"}`` (that recipe's latest run under ``out_root``, or a path to a
    run directory: its ``artifacts/grnn.json``); ``{artifact = "path/grnn.json"}``; or a path.
    """
    if isinstance(spec, str):
        return spec
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in ("run", "artifact"):
        raise ConfigError(f"HETV plant option heat_map = {spec!r}: expected \"bench\", {{run = \"...\"}} or {{artifact = \"...\"}}")
    if "artifact" in spec:
        return str(spec["artifact"])
    from tmscal.models.reference import find_run

    try:
        path = find_run(str(spec["run"]), out_root) / "artifacts" / "grnn.json"
    except NotFoundError as exc:
        raise NotFoundError(f"HETV plant option heat_map.run = {spec['run']!r}: {str(exc).split(': ', 1)[-1]} "
                            "(or give the run directory's path)") from None
    if not path.is_file():
        raise NotFoundError(f"HETV plant option heat_map.run = {spec['run']!r}: the run has no artifacts/grnn.json "
                            "(it is not a kind = \"grnn\" run)")
    return str(path)


def hetv_plant(params: dict | None = None, heat_map="bench") -> Model:
    """The plant as the registry builds it (:func:`tmscal.plants.registry.plant_model`): :func:`hetv_model`
    with ``heat_map`` resolved by :func:`resolve_heat_map` (``[plant.options] heat_map = {run = "hetv-grnn"}``)."""
    return hetv_model(params, resolve_heat_map(heat_map))


def fastest_eigenvalue(model: Model, p=None) -> float:
    """Largest ``|λ|`` of ``df/dx`` (1/s) at the fastest operating point: pumps and fans at full speed, hot, full load."""
    from tmscal.models.simulate import eigenvalues

    x0 = np.r_[np.full(5, 100.0), np.full(7, 60.0), N_FAN_MAX, N_PUMP_MAX, N_PUMP_MAX, np.zeros(model.nx - 15)]
    u0 = np.array([N_FAN_MAX, N_PUMP_MAX, N_PUMP_MAX])
    d0 = np.array([25.0, 101.325, 60.0, 1900.0, 3800.0, 15.0, 15.0, 25.0, 30.0])
    return float(np.max(np.abs(eigenvalues(model, x0, u0, d0, p))))


def initial_state(model: Model, T_amb: float, u0, warm: bool = True) -> np.ndarray:
    """A start state: HT nodes at 85 degC and LT at 50 degC when ``warm`` (a vehicle that has run),
    else every node at ambient; actuators at their commands ``u0`` (fan, pump_ht, pump_lt)."""
    T_ht, T_lt = (max(85.0, T_amb), max(50.0, T_amb)) if warm else (T_amb, T_amb)
    return np.r_[np.full(5, T_ht), np.full(7, T_lt), np.asarray(u0, dtype=float), np.zeros(model.nx - 15)]


def disturbances(loads: dict, T_amb: float, p_amb: float, v_kmh) -> np.ndarray:
    """The plant's disturbance matrix, shape (n_t, 9), from :func:`tmscal.plants.hetv_powertrain.drive_loads`."""
    v_kmh = np.asarray(v_kmh, dtype=float)
    n = v_kmh.size
    return np.column_stack([np.full(n, T_amb), np.full(n, p_amb), v_kmh, loads["T_eng"], loads["n_eng"],
                            loads["Q_mL"], loads["Q_mR"], loads["Q_gen"], loads["Q_ctl"]])
