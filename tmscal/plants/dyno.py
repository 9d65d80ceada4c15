"""The engine-dynamometer TMS plant of Vermillion, Sun and Butts (IEEE TCST 2009), corrected, with the
rig effects the paper's model leaves out.

Layout (Fig. 1), for each loop ``l`` in ``c`` (coolant, 50 % glycol) and ``o`` (oil)::

    engine outlet ── supply pipe ──┬── heater (share γ) ───────────┬── mixing valve ── return pipe ── engine inlet
                                   └── heat exchanger (share 1−γ) ─┘        (1)
                                        └ cooling water (T_cw_in, W_cw_l) ┘

**The grey-box model** (:func:`greybox_model`; the paper's (1)–(13), 12 states) with the three
printed errors corrected:

* advection carries heat *in*: the engine-outlet equations (9), (10) read
  ``m·dT_out/dt = W·(T_in − T_out) + (H/C)·(T_eng − T_out)`` (the paper prints
  ``W·(T_out − T_in)``, and so do its steady-state forms (48), (49));
* the heater transfer-function coefficients follow from (6)–(8) as
  ``d0 = W_ht·H/(m_fluid·mC_ht)``, ``b0 = H/(C_fluid·m_fluid·mC_ht)``, ``c1 = W_ht/m_fluid``,
  ``d1 = W_ht/m_fluid + H/mC_ht + H/(m_fluid·C_fluid)`` with ``H = hA·W_ht^0.8 + kA``
  (:func:`heater_tf`, checked against the linearised ``f`` in the tests);
* only ``UA/C`` enters the exchanger, heater and engine-fluid equations, so ``C`` of each fluid
  is a property (:mod:`tmscal.plants.fluids`), never a fitted parameter.

States: ``T_eng_out_c, T_eng_out_o, T_eng1, T_eng2`` (engine, (9)–(12)), per loop
``T_hex_l, T_cw_out_l`` (exchanger outlets, (2)–(3)), ``T_ht_l, T_coil_l`` (heater fluid outlet and
coil, (6)–(7)). The exchanger is counter-flow with the LMTD (5) and the flow-dependent ``UA`` (4);
:func:`lmtd` uses the limit where the two end differences meet (no 0/0). Heat rejection (13):
``Q_i = a0_i + a1_i·N + a2_i·L + a3_i·N·L`` (kW, ``N`` in rpm, ``L`` in N·m). Flows follow the
engine speed: ``W_l = k_W_l·N`` (kg/s).

**The rig** (:func:`dyno_model` with :class:`Effects`, on by default) adds what the real rig had
and the paper's model does not: heat loss of the supply and return pipes to a room at ``T_room``
(A6), a transport delay through them (each pipe a chain of ``pipe_nodes`` well-mixed volumes, a
delay of ``m_pipe/W``: seconds), a first-order mixing-valve lag (A5) and first-order
thermocouple lags (``tau_tc`` ≈ 3 s) on every logged temperature. ``Effects.none()`` is the
grey-box model itself (``datasets make dyno --ideal``).

Units as the paper's: temperatures degC, flows kg/s, heat kW, ``hA`` kW/K/(kg/s)^0.8, ``kA``
kW/K, masses kg, ``mC`` kJ/K, ``C`` kJ/(kg K), speed rpm, load N·m. Parameter values
(:data:`PARAMS`) are for a 2 L four-cylinder engine on a test-cell unit of the paper's size; the
table says where each comes from.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from tmscal.errors import ConfigError, SolverError
from tmscal.models.protocol import Model, Signal, signals
from tmscal.plants import fluids
from tmscal.plants import parameters as PA

LOOPS = ("c", "o")
INPUTS = ["gamma_c", "gamma_o", "Q_ht_c", "Q_ht_o"]
DISTURBANCES = ["N", "L", "T_cw_in", "W_cw_c", "W_cw_o"]
TEMPERATURES = ["T_eng_out_c", "T_eng_out_o", "T_eng_in_c", "T_eng_in_o", "T_hex_c", "T_hex_o",
                "T_ht_c", "T_ht_o", "T_cw_out_c", "T_cw_out_o"]
FLOWS = ["W_c", "W_o"]
OUTPUTS = TEMPERATURES + FLOWS
"""What Fig. 1 measures (with ``T_cw_in``, a disturbance): fluid temperatures at the engine,
exchanger, heater and cooling-water ports, and the two loop flows. Never the engine block,
the heater coil or the split of the flow between heater and exchanger."""
CORE_STATES = ["T_eng_out_c", "T_eng_out_o", "T_eng1", "T_eng2",
               "T_hex_c", "T_cw_out_c", "T_ht_c", "T_coil_c",
               "T_hex_o", "T_cw_out_o", "T_ht_o", "T_coil_o"]
RANGES = {
    "gamma": (0.0, 1.0), "Q_ht": (0.0, 4.5), "N": (0.0, 6000.0), "L": (0.0, 200.0),
    "T_cw_in": (10.0, 30.0), "W_cw": (0.0, 2.0),
}
"""Table II: bypass ratio, heater power (kW), engine speed (rpm), load (N·m), cooling water
temperature (degC) and flow (kg/s)."""
FLUID_OF = {"c": "meg50", "o": "engine_oil", "w": "water"}
T_REF = {"c": 90.0, "o": 100.0, "w": 20.0}
"""Temperatures (degC) at which each fluid's specific heat is taken (A1: constant properties)."""
W_EPS = 1e-6
"""kg/s added to a flow inside ``W^0.8`` only, so that its derivative stays finite at zero flow."""
LMTD_FLOOR = 1e-3
"""K: the LMTD's end differences are floored here (a temperature cross gives ~0 duty, not NaN)."""
LMTD_SERIES = 1e-4
"""Below this ``|ΔT_a/ΔT_b − 1|`` the LMTD is its Taylor series about equal end differences."""
DT = 1.0
SUBSTEPS = 4
"""RK4 sub-steps per 1 s sample: stable with margin at the fastest point (6000 rpm, the whole
flow through the exchanger or the heater), see :func:`fastest_eigenvalue`."""


def _C(fluid_key: str) -> float:
    return fluids.heat_capacity(FLUID_OF[fluid_key], T_REF[fluid_key])


PARAMS = {
    # name: (nominal value, unit, description and source); the order is the order of the parameter vector
    "k_W_c": (5.0 / 3000.0, "kg/s/rpm", "coolant flow per engine speed (water pump): 5 kg/s at 3000 rpm (paper §III)"),
    "k_W_o": (0.5 / 3000.0, "kg/s/rpm", "oil flow per engine speed (oil pump): 0.5 kg/s at 3000 rpm (paper §III)"),
    # coolant-to-water plate exchanger
    "hA_hot_c": (0.30, "kW/K/(kg/s)^0.8", "coolant exchanger, coolant-side convection"),
    "kA_hot_c": (0.03, "kW/K", "coolant exchanger, coolant-side conduction"),
    "hA_cold_c": (1.5, "kW/K/(kg/s)^0.8", "coolant exchanger, water-side convection"),
    "kA_cold_c": (0.15, "kW/K", "coolant exchanger, water-side conduction"),
    "m_hot_c": (2.0, "kg", "coolant held in the exchanger"),
    "m_cold_c": (2.0, "kg", "water held in the coolant exchanger"),
    # oil-to-water exchanger (oil-side film dominates)
    "hA_hot_o": (0.25, "kW/K/(kg/s)^0.8", "oil exchanger, oil-side convection"),
    "kA_hot_o": (0.02, "kW/K", "oil exchanger, oil-side conduction"),
    "hA_cold_o": (0.60, "kW/K/(kg/s)^0.8", "oil exchanger, water-side convection"),
    "kA_cold_o": (0.06, "kW/K", "oil exchanger, water-side conduction"),
    "m_hot_o": (1.5, "kg", "oil held in the exchanger"),
    "m_cold_o": (1.5, "kg", "water held in the oil exchanger"),
    # 4.5 kW immersion heaters
    "hA_ht_c": (0.25, "kW/K/(kg/s)^0.8", "coolant heater, coil-to-fluid convection"),
    "kA_ht_c": (0.05, "kW/K", "coolant heater, conduction"),
    "m_fluid_c": (3.0, "kg", "coolant held in the heater"),
    "mC_ht_c": (15.0, "kJ/K", "coolant heater coil, sheaths and vessel wall (about 30 kg of steel)"),
    "hA_ht_o": (0.40, "kW/K/(kg/s)^0.8", "oil heater, coil-to-fluid convection (low watt density for oil)"),
    "kA_ht_o": (0.05, "kW/K", "oil heater, conduction"),
    "m_fluid_o": (2.0, "kg", "oil held in the heater"),
    "mC_ht_o": (5.0, "kJ/K", "oil heater coil and sheaths"),
    # engine block (two temperature states, Fig. 3)
    "hA_eng_c": (1.0, "kW/K/(kg/s)^0.8", "block-to-coolant convection (water jacket)"),
    "kA_eng_c": (0.50, "kW/K", "block-to-coolant conduction"),
    "hA_eng_o": (0.50, "kW/K/(kg/s)^0.8", "block-to-oil convection (galleries, sump)"),
    "kA_eng_o": (0.10, "kW/K", "block-to-oil conduction"),
    "kA_cp": (0.08, "kW/K", "conduction between the coolant-side and oil-side block regions"),
    "a0_1": (1.0, "kW", "heat to coolant: parasitic"),
    "a1_1": (4.0e-4, "kW/rpm", "heat to coolant: per speed (friction)"),
    "a2_1": (1.0e-2, "kW/(N*m)", "heat to coolant: per load"),
    "a3_1": (6.0e-5, "kW/(rpm*N*m)", "heat to coolant: per N·L (0.57 of brake power N·L·2π/60000)"),
    "a0_2": (0.40, "kW", "heat to oil: parasitic"),
    "a1_2": (2.0e-4, "kW/rpm", "heat to oil: per speed (bearing friction)"),
    "a2_2": (4.0e-3, "kW/(N*m)", "heat to oil: per load"),
    "a3_2": (1.5e-5, "kW/(rpm*N*m)", "heat to oil: per N·L (0.14 of brake power: bearings, piston cooling jets)"),
    "m_eng_c": (4.0, "kg", "coolant in the water jacket"),
    "m_eng_o": (3.0, "kg", "oil in the galleries and sump"),
    "mC_eng1": (40.0, "kJ/K", "block region on the coolant side (about 45 kg of cast iron and aluminium)"),
    "mC_eng2": (20.0, "kJ/K", "block region on the oil side (crank case, bearings)"),
    # fluid properties (A1: constant), not perturbed, never fitted
    "C_c": (_C("c"), "kJ/(kg*K)", f"coolant specific heat: 50 % glycol (CoolProp INCOMP::MEG[0.5]) at {T_REF['c']:g} degC"),
    "C_o": (_C("o"), "kJ/(kg*K)", f"oil specific heat: engine oil (Incropera Table A.5) at {T_REF['o']:g} degC"),
    "C_w": (_C("w"), "kJ/(kg*K)", f"cooling water specific heat (CoolProp Water) at {T_REF['w']:g} degC"),
}
PROPERTIES = ("C_c", "C_o", "C_w")
"""Fluid properties in the parameter vector: fixed, neither perturbed nor identified."""
GREYBOX_PARAMS = list(PARAMS)

EFFECT_PARAMS = {
    "m_pipe_c": (6.0, "kg", "coolant in each of the supply and return pipes (about 6 m of DN32 hose)"),
    "m_pipe_o": (1.5, "kg", "oil in each of the supply and return pipes (about 3 m of DN20 hose)"),
    "UA_pipe_c": (0.004, "kW/K", "heat loss of each coolant pipe to the room (lagged hose, about 0.7 W/(m K))"),
    "UA_pipe_o": (0.0015, "kW/K", "heat loss of each oil pipe to the room (lagged hose, about 0.5 W/(m K))"),
    "T_room": (25.0, "degC", "test-cell room temperature"),
    "tau_valve": (4.0, "s", "mixing-valve actuator lag"),
    "tau_tc": (3.0, "s", "thermocouple lag"),
}


@dataclass(frozen=True)
class Effects:
    """What the rig has beyond the paper's model.

    Attributes
    ----------
    pipes : bool
        Supply and return pipes with heat loss to the room and transport delay.
    pipe_nodes : int
        Well-mixed volumes per pipe (the delay's shape: more nodes, closer to plug flow).
    valve_lag, thermocouple_lag : bool
    """

    pipes: bool = True
    pipe_nodes: int = 3
    valve_lag: bool = True
    thermocouple_lag: bool = True

    @classmethod
    def none(cls) -> "Effects":
        return cls(pipes=False, valve_lag=False, thermocouple_lag=False)

    @property
    def any(self) -> bool:
        return self.pipes or self.valve_lag or self.thermocouple_lag

    def to_dict(self) -> dict:
        return {"pipes": self.pipes, "pipe_nodes": self.pipe_nodes, "valve_lag": self.valve_lag,
                "thermocouple_lag": self.thermocouple_lag}


def nominal_params(effects: Effects | None = None) -> dict[str, float]:
    """The nominal parameters by name: the grey-box model's, plus the rig's when ``effects`` has any."""
    out = {k: v[0] for k, v in PARAMS.items()}
    if effects is None or effects.any:
        out.update({k: v[0] for k, v in EFFECT_PARAMS.items()})
    return out


def param_units() -> dict[str, str]:
    return {k: v[1] for k, v in {**PARAMS, **EFFECT_PARAMS}.items()}


def perturb(params: dict[str, float], F: float, rng: np.random.Generator) -> dict[str, float]:
    """Every parameter but the fluid properties and the room temperature scaled by its own factor in ``[1 − F, 1 + F]``."""
    return PA.perturbed(params, F, rng, fixed={*PROPERTIES, "T_room"})


# --- component relations (floats, numpy arrays or CasADi symbols) ----------------------------
def film(hA, kA, W):
    """A side's conductance ``hA·W^0.8 + kA`` (kW/K), the flow-dependent form of (4), (6), (48)."""
    return hA * (ca.fmax(W, 0.0) + W_EPS) ** 0.8 + kA


def overall_ua(hA_hot, kA_hot, W_hot, hA_cold, kA_cold, W_cold):
    """(4): the two sides' conductances in series, kW/K."""
    h, c = film(hA_hot, kA_hot, W_hot), film(hA_cold, kA_cold, W_cold)
    return h * c / (h + c)


def lmtd(dT_a, dT_b):
    """(5): the logarithmic mean of the end temperature differences ``dT_a``, ``dT_b`` (K).

    ``(a − b)/ln(a/b) = b·x/ln(1 + x)`` with ``x = a/b − 1``; where the two differences meet
    (``|x| < LMTD_SERIES``) the Taylor series ``b·(1 + x/2 − x²/12 + x³/24)`` replaces the
    0/0 (its truncation error is below 1e-16 relative). Differences below :data:`LMTD_FLOOR`
    (a temperature cross) are floored there.
    """
    a, b = ca.fmax(dT_a, LMTD_FLOOR), ca.fmax(dT_b, LMTD_FLOOR)
    x = a / b - 1
    small = ca.fabs(x) < LMTD_SERIES
    xs = ca.if_else(small, 1.0, x)
    exact = xs / ca.log1p(xs)
    series = 1 + x * (0.5 + x * (-1.0 / 12 + x / 24))
    return b * ca.if_else(small, series, exact)


def lmtd_np(dT_a, dT_b) -> np.ndarray:
    """:func:`lmtd` for numpy arrays (same floors and series)."""
    a = np.maximum(np.asarray(dT_a, dtype=float), LMTD_FLOOR)
    b = np.maximum(np.asarray(dT_b, dtype=float), LMTD_FLOOR)
    x = a / b - 1
    small = np.abs(x) < LMTD_SERIES
    xs = np.where(small, 1.0, x)
    return b * np.where(small, 1 + x * (0.5 + x * (-1.0 / 12 + x / 24)), xs / np.log1p(xs))


def heat_rejection(a0, a1, a2, a3, N, L):
    """(13): heat rejected to one block region, kW."""
    return a0 + a1 * N + a2 * L + a3 * N * L


def heater_tf(hA, kA, m_fluid, mC_ht, C_fluid, W_ht) -> dict[str, float]:
    """The heater's transfer function (20) at heater flow ``W_ht``, corrected from (6)–(8).

    ``Y = b0/(s² + d1 s + d0)·Q_ht + (c1 s + d0)/(s² + d1 s + d0)·T_in``.

    Returns
    -------
    dict
        ``d0, d1, b0, c1``.
    """
    H = float(film(hA, kA, W_ht))
    return {
        "d0": W_ht * H / (m_fluid * mC_ht),
        "d1": W_ht / m_fluid + H / mC_ht + H / (m_fluid * C_fluid),
        "b0": H / (C_fluid * m_fluid * mC_ht),
        "c1": W_ht / m_fluid,
    }


# --- the model -----------------------------------------------------------------------------------
def _state_names(effects: Effects) -> list[str]:
    names = list(CORE_STATES)
    if effects.pipes:
        for l in LOOPS:
            names += [f"T_sup_{l}{k}" for k in range(1, effects.pipe_nodes + 1)]
            names += [f"T_ret_{l}{k}" for k in range(1, effects.pipe_nodes + 1)]
    if effects.valve_lag:
        names += ["gamma_c_pos", "gamma_o_pos"]
    if effects.thermocouple_lag:
        names += [f"{t}_tc" for t in TEMPERATURES]
    return names


def _pipe(T_in, nodes, W, m_pipe, UA_pipe, C, T_room):
    """Derivatives of a pipe's well-mixed nodes and its outlet temperature."""
    n = len(nodes)
    m, UA = m_pipe / n, UA_pipe / n
    out, prev = [], T_in
    for T in nodes:
        out.append((W * (prev - T) - UA / C * (T - T_room)) / m)
        prev = T
    return out, nodes[-1]


def _equations(x, u, d, p, effects: Effects):
    names = GREYBOX_PARAMS + (list(EFFECT_PARAMS) if effects.any else [])
    P = {k: p[i] for i, k in enumerate(names)}
    S = {k: x[i] for i, k in enumerate(_state_names(effects))}
    N, L, T_cw, W_cw = d[0], d[1], d[2], {"c": d[3], "o": d[4]}
    gamma_cmd = {"c": u[0], "o": u[1]}
    Q_ht = {"c": u[2], "o": u[3]}
    gamma = {l: S[f"gamma_{l}_pos"] if effects.valve_lag else gamma_cmd[l] for l in LOOPS}
    W = {l: P[f"k_W_{l}"] * N for l in LOOPS}
    C = {"c": P["C_c"], "o": P["C_o"]}
    C_w = P["C_w"]
    dx = {}
    T_eng_in, T_true = {}, {}
    for l in LOOPS:
        T_out = S[f"T_eng_out_{l}"]
        if effects.pipes:
            nodes = [S[f"T_sup_{l}{k}"] for k in range(1, effects.pipe_nodes + 1)]
            der, T_tmu = _pipe(T_out, nodes, W[l], P[f"m_pipe_{l}"], P[f"UA_pipe_{l}"], C[l], P["T_room"])
            dx.update({f"T_sup_{l}{k + 1}": v for k, v in enumerate(der)})
        else:
            T_tmu = T_out
        # heat exchanger (2)-(5)
        T_hex, T_cwo = S[f"T_hex_{l}"], S[f"T_cw_out_{l}"]
        W_hot = (1 - gamma[l]) * W[l]
        UA = overall_ua(P[f"hA_hot_{l}"], P[f"kA_hot_{l}"], W_hot, P[f"hA_cold_{l}"], P[f"kA_cold_{l}"], W_cw[l])
        duty = UA * lmtd(T_tmu - T_cwo, T_hex - T_cw)
        dx[f"T_hex_{l}"] = (W_hot * (T_tmu - T_hex) - duty / C[l]) / P[f"m_hot_{l}"]
        dx[f"T_cw_out_{l}"] = (W_cw[l] * (T_cw - T_cwo) + duty / C_w) / P[f"m_cold_{l}"]
        # heater (6)-(8)
        T_ht, T_coil = S[f"T_ht_{l}"], S[f"T_coil_{l}"]
        W_ht = gamma[l] * W[l]
        H = film(P[f"hA_ht_{l}"], P[f"kA_ht_{l}"], W_ht)
        dx[f"T_ht_{l}"] = (W_ht * (T_tmu - T_ht) + H / C[l] * (T_coil - T_ht)) / P[f"m_fluid_{l}"]
        dx[f"T_coil_{l}"] = (Q_ht[l] - H * (T_coil - T_ht)) / P[f"mC_ht_{l}"]
        # mixing valve (1), return pipe
        T_mv = gamma[l] * T_ht + (1 - gamma[l]) * T_hex
        if effects.pipes:
            nodes = [S[f"T_ret_{l}{k}"] for k in range(1, effects.pipe_nodes + 1)]
            der, T_eng_in[l] = _pipe(T_mv, nodes, W[l], P[f"m_pipe_{l}"], P[f"UA_pipe_{l}"], C[l], P["T_room"])
            dx.update({f"T_ret_{l}{k + 1}": v for k, v in enumerate(der)})
        else:
            T_eng_in[l] = T_mv
        if effects.valve_lag:
            dx[f"gamma_{l}_pos"] = (gamma_cmd[l] - gamma[l]) / P["tau_valve"]
        T_true.update({f"T_eng_in_{l}": T_eng_in[l], f"T_hex_{l}": T_hex, f"T_ht_{l}": T_ht, f"T_cw_out_{l}": T_cwo})
    # engine (9)-(13), advection corrected
    T1, T2 = S["T_eng1"], S["T_eng2"]
    b2 = film(P["hA_eng_c"], P["kA_eng_c"], W["c"])
    b3 = film(P["hA_eng_o"], P["kA_eng_o"], W["o"])
    Q1 = heat_rejection(P["a0_1"], P["a1_1"], P["a2_1"], P["a3_1"], N, L)
    Q2 = heat_rejection(P["a0_2"], P["a1_2"], P["a2_2"], P["a3_2"], N, L)
    Tc, To = S["T_eng_out_c"], S["T_eng_out_o"]
    dx["T_eng_out_c"] = (W["c"] * (T_eng_in["c"] - Tc) + b2 / C["c"] * (T1 - Tc)) / P["m_eng_c"]
    dx["T_eng_out_o"] = (W["o"] * (T_eng_in["o"] - To) + b3 / C["o"] * (T2 - To)) / P["m_eng_o"]
    dx["T_eng1"] = (Q1 - b2 * (T1 - Tc) + P["kA_cp"] * (T2 - T1)) / P["mC_eng1"]
    dx["T_eng2"] = (Q2 - b3 * (T2 - To) + P["kA_cp"] * (T1 - T2)) / P["mC_eng2"]
    T_true.update({"T_eng_out_c": Tc, "T_eng_out_o": To})
    if effects.thermocouple_lag:
        for t in TEMPERATURES:
            dx[f"{t}_tc"] = (T_true[t] - S[f"{t}_tc"]) / P["tau_tc"]
        measured = [S[f"{t}_tc"] for t in TEMPERATURES]
    else:
        measured = [T_true[t] for t in TEMPERATURES]
    xdot = ca.vertcat(*(dx[k] for k in _state_names(effects)))
    y = ca.vertcat(*measured, W["c"], W["o"])
    heat = {"Q1": Q1, "Q2": Q2}
    return xdot, y, heat


@lru_cache(maxsize=4)
def _functions(effects: Effects):
    names = _state_names(effects)
    n_p = len(GREYBOX_PARAMS) + (len(EFFECT_PARAMS) if effects.any else 0)
    x, u, d, p = ca.SX.sym("x", len(names)), ca.SX.sym("u", 4), ca.SX.sym("d", 5), ca.SX.sym("p", n_p)
    xdot, y, _ = _equations(x, u, d, p, effects)
    return x, u, d, p, xdot, y


def _signals(effects: Effects):
    names = _state_names(effects)
    lower = [0.0 if n.startswith("gamma") else -30.0 for n in names]
    upper = [1.0 if n.startswith("gamma") else (400.0 if n.startswith("T_coil") else 200.0) for n in names]
    units = ["1" if n.startswith("gamma") else "degC" for n in names]
    lower = [-0.05 if n.startswith("gamma") else lo for n, lo in zip(names, lower)]
    upper = [1.05 if n.startswith("gamma") else hi for n, hi in zip(names, upper)]
    states = signals(names, units, lower, upper)
    inputs = signals(INPUTS, ["1", "1", "kW", "kW"], [0.0, 0.0, 0.0, 0.0], [1.0, 1.0, 4.5, 4.5])
    disturbances = signals(DISTURBANCES, ["rpm", "N*m", "degC", "kg/s", "kg/s"], [0, 0, 10, 0, 0], [6000, 200, 30, 2, 2])
    outputs = signals(OUTPUTS, ["degC"] * len(TEMPERATURES) + ["kg/s"] * 2)
    pnames = GREYBOX_PARAMS + (list(EFFECT_PARAMS) if effects.any else [])
    units_p = param_units()
    params = tuple(Signal(k, units_p[k]) for k in pnames)
    return states, inputs, disturbances, outputs, params


def dyno_model(params: dict | None = None, effects: Effects | None = None) -> Model:
    """The dyno TMS as a :class:`~tmscal.models.protocol.Model`.

    Parameters
    ----------
    params : dict, optional
        Values by name overriding :data:`PARAMS` (and :data:`EFFECT_PARAMS` with effects).
    effects : Effects, optional
        The rig effects; default all on. ``Effects.none()`` gives :func:`greybox_model`.

    Returns
    -------
    Model
        States :data:`CORE_STATES` (+ pipe nodes, valve positions, thermocouple states);
        inputs :data:`INPUTS` (bypass ratios γ = heater share of the flow, heater powers, kW);
        disturbances :data:`DISTURBANCES`; outputs :data:`OUTPUTS` (the logged temperatures,
        through the thermocouple lags when on, and the loop flows).
    """
    effects = Effects() if effects is None else effects
    if effects.pipes and effects.pipe_nodes < 1:
        raise ConfigError(f"Effects.pipe_nodes must be >= 1, got {effects.pipe_nodes}")
    values = nominal_params(effects)
    unknown = set(params or {}) - set(values)
    if unknown:
        raise ConfigError(f"unknown dyno parameters {sorted(unknown)}; known: {', '.join(values)}")
    values.update(params or {})
    x, u, d, p, xdot, y = _functions(effects)
    states, inputs, disturbances, outputs, par = _signals(effects)
    return Model.from_expressions(
        "dyno" if effects.any else "dyno_greybox",
        x=x, u=u, d=d, p=p, xdot=xdot, y=y,
        states=states, inputs=inputs, disturbances=disturbances, outputs=outputs, params=par,
        p_value=[values[s.name] for s in par],
        meta={"integrator": "rk4", "substeps": SUBSTEPS, "effects": effects.to_dict(),
              "integrator_reason": "fluid volumes at full flow (time constants of 0.2-0.6 s) are the fastest "
                                   "modes; RK4 with 4 sub-steps per 1 s sample is stable there"},
    )


def greybox_model(params: dict | None = None) -> Model:
    """The paper's model (1)–(13), corrected: 12 states, no rig effects (``datasets make dyno --ideal``)."""
    return dyno_model(params, Effects.none())


def params_of(model: Model) -> dict[str, float]:
    """A model's parameter vector by name."""
    return {s.name: float(v) for s, v in zip(model.params, model.p)}


# --- steady state -------------------------------------------------------------------------------
def initial_guess(model: Model, u, d) -> np.ndarray:
    """A start for the steady-state Newton: fluids at 85 degC, cooling water a little above its inlet."""
    x = np.full(model.nx, 85.0)
    for i, n in enumerate(model.state_names):
        if n.startswith("T_cw_out"):
            x[i] = d[2] + 5.0
        elif n.startswith("T_coil"):
            x[i] = 100.0
        elif n.startswith("T_hex"):
            x[i] = d[2] + 15.0
        elif n == "gamma_c_pos":
            x[i] = u[0]
        elif n == "gamma_o_pos":
            x[i] = u[1]
    return x


@lru_cache(maxsize=8)
def _newton(f: ca.Function, nx: int) -> ca.Function:
    x, q = ca.SX.sym("x", nx), ca.SX.sym("q", 9 + f.size1_in(3))
    g = ca.Function("g", [x, q], [f(x, q[:4], q[4:9], q[9:])])
    return ca.rootfinder("ss", "newton", g, {"abstol": 1e-10, "max_iter": 60, "error_on_fail": False, "show_eval_warnings": False})


def physical(model: Model, x, d, tol: float = 0.5) -> bool:
    """Whether a state is a physical one: finite, every fluid temperature at or above the cooling
    water's inlet (less ``tol`` K) and below 300 degC, each exchanger's water outlet below its hot
    inlet. Rules out the spurious equilibria the LMTD's floors admit."""
    x = np.asarray(x, dtype=float)
    if not np.all(np.isfinite(x)):
        return False
    S = dict(zip(model.state_names, x))
    temps = [v for k, v in S.items() if k.startswith("T_")]
    if min(temps) < d[2] - tol or max(temps) > 300.0:
        return False
    return all(S[f"T_cw_out_{l}"] <= S[f"T_eng_out_{l}"] + tol and S[f"T_hex_{l}"] <= S[f"T_eng_out_{l}"] + tol
               for l in LOOPS)


def steady_state(model: Model, u, d, p=None, x0=None) -> np.ndarray:
    """The equilibrium ``f(x, u, d; p) = 0`` by Newton's method, shape (n_x,).

    Starts from ``x0`` (default :func:`initial_guess`); when Newton does not converge, the model
    is simulated for an hour at the constant inputs and Newton restarts from there.

    Raises
    ------
    SolverError
        No equilibrium found (the residual stays above 1e-6).
    """
    from tmscal.models.simulate import simulate

    u, d = np.asarray(u, dtype=float), np.asarray(d, dtype=float)
    p = model.p if p is None else np.asarray(p, dtype=float)
    q = np.concatenate([u, d, p])
    solver = _newton(model.f, model.nx)
    start = initial_guess(model, u, d) if x0 is None else np.asarray(x0, dtype=float)
    for attempt in range(2):
        x = np.asarray(solver(start, q)).reshape(-1)
        if physical(model, x, d) and np.max(np.abs(model.rhs(x, u, d, p))) < 1e-6:
            return x
        t = np.arange(0.0, 3601.0, 10.0)
        res = simulate(model, t, start, np.tile(u, (t.size, 1)), np.tile(d, (t.size, 1)), p, method="cvodes",
                       check_bounds=False)
        start = res.x[-1]
    raise SolverError(f"dyno steady state: no equilibrium found at u = {u.tolist()}, d = {d.tolist()}")


def fastest_eigenvalue(model: Model, p=None) -> float:
    """Largest ``|λ|`` of ``df/dx`` (1/s) over the fastest corners: 6000 rpm with the whole flow through
    the exchanger (γ = 0) or the heater (γ = 1), full cooling-water flow."""
    from tmscal.models.simulate import eigenvalues

    worst = 0.0
    for g in (0.0, 1.0):
        u = np.array([g, g, 4.5, 4.5])
        d = np.array([6000.0, 200.0, 20.0, 2.0, 2.0])
        x = initial_guess(model, u, d)
        worst = max(worst, float(np.max(np.abs(eigenvalues(model, x, u, d, p)))))
    return worst


@lru_cache(maxsize=8)
def _setpoint_newton(f: ca.Function, h: ca.Function, nx: int) -> ca.Function:
    z, q = ca.SX.sym("z", nx + 2), ca.SX.sym("q", 2 + 2 + 5 + f.size1_in(3))
    x, g = z[:nx], z[nx:]
    T_sp, Q, d, p = q[:2], q[2:4], q[4:9], q[9:]
    u = ca.vertcat(g, Q)
    y = h(x, u, d, p)
    res = ca.vertcat(f(x, u, d, p), y[0] - T_sp[0], y[1] - T_sp[1])
    return ca.rootfinder("sp", "newton", ca.Function("r", [z, q], [res]),
                         {"abstol": 1e-10, "max_iter": 80, "error_on_fail": False, "show_eval_warnings": False})


def bypass_for_setpoints(model: Model, T_sp, Q_ht, d, p=None) -> tuple[np.ndarray, np.ndarray]:
    """The bypass ratios holding both engine outlets at ``T_sp = (coolant, oil)`` at steady state.

    Parameters
    ----------
    model : Model
        :func:`dyno_model` or :func:`greybox_model` (any effects).
    T_sp : (float, float)
        Engine-outlet setpoints, degC.
    Q_ht : (float, float)
        Heater powers, kW.
    d : array_like, shape (5,)
        Disturbances :data:`DISTURBANCES`.

    Returns
    -------
    gamma : ndarray, shape (2,)
        ``(γ_c, γ_o)``; may lie outside [0, 1], where the setpoint cannot be held.
    x : ndarray, shape (n_x,)
        The steady state.

    Raises
    ------
    SolverError
        Newton did not converge.
    """
    d = np.asarray(d, dtype=float)
    p = model.p if p is None else np.asarray(p, dtype=float)
    Q = np.asarray(Q_ht, dtype=float)
    solver = _setpoint_newton(model.f, model.h, model.nx)
    q = np.r_[np.asarray(T_sp, dtype=float), Q, d, p]
    for g0 in (0.5, 0.2, 0.8, 0.95, 0.05):  # Newton from a few valve positions' steady states
        try:
            x0 = steady_state(model, np.r_[g0, g0, Q], d, p)
        except SolverError:
            continue
        z = np.asarray(solver(np.r_[x0, g0, g0], q)).reshape(-1)
        x, g = z[:model.nx], z[model.nx:]
        if physical(model, x, d) and np.max(np.abs(model.rhs(x, np.r_[g, Q], d, p))) < 1e-6:
            return g, x
    return _bypass_by_bisection(model, np.asarray(T_sp, dtype=float), Q, d, p)


def _bypass_by_bisection(model: Model, T_sp, Q, d, p, sweeps: int = 6):
    """Fallback of :func:`bypass_for_setpoints`: each loop's γ by Brent's method on its steady outlet
    (which rises with γ) with the other loop's held, sweeping until both settle. A setpoint outside
    what γ in [0, 1] reaches is an error."""
    from scipy.optimize import brentq

    i_out = [model.output_names.index(f"T_eng_out_{l}") for l in LOOPS]
    g = np.array([0.5, 0.5])

    def outlet(j, gj):
        gg = g.copy()
        gg[j] = gj
        u = np.r_[gg, Q]
        return model.output(steady_state(model, u, d, p), u, d, p)[i_out[j]] - T_sp[j]

    for _ in range(sweeps):
        before = g.copy()
        for j in range(2):
            lo, hi = outlet(j, 0.0), outlet(j, 1.0)
            if lo > 0 or hi < 0:
                raise SolverError(f"dyno: no steady state holding {T_sp.tolist()} degC at Q_ht = {Q.tolist()}, d = "
                                  f"{d.tolist()}: loop {LOOPS[j]} reaches {lo + T_sp[j]:.1f}..{hi + T_sp[j]:.1f} degC over γ in [0, 1]")
            g[j] = brentq(lambda gj: outlet(j, gj), 0.0, 1.0, xtol=1e-10)
        if np.max(np.abs(g - before)) < 1e-8:
            break
    u = np.r_[g, Q]
    return g, steady_state(model, u, d, p)


def model_from_record(record) -> Model:
    """Rebuild a saved dyno model (``save_model(..., kind="dyno", build={"effects": ...})``) from its artifact."""
    effects = Effects(**record.build.get("effects", Effects.none().to_dict()))
    params = dict(zip((s.name for s in record.params), (float(v) for v in record.p)))
    model = dyno_model(params, effects)
    model.meta.update(record.meta)
    return model
