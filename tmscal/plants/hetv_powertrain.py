"""The hybrid electric tracked vehicle's powertrain, seed §S1.1–S1.2: from a drive cycle to heat sources.

Computed once per cycle, before the thermal plant runs (the powertrain does not depend on the
cooling actuators, whose power is in the auxiliary load ``P_ACS``):

- resistances (S1) with a terrain term: ``F = (μ_roll + f_terrain)·M·g·cos α + ½ρ·C_d·A·v²
  + δ·M·dv/dt + M·g·sin α``, split between the tracks with a skid-steer differential
  ``±steer·k_turn·M·g`` that also costs ``c_turn·|steer|·k_turn·M·g`` of extra resistance;
- each track's motor (S2)–(S3): ``ω_m = v·i_final/r``, ``T_m = F_side·r/(i_final·η_dl)`` when
  driving and ``F_side·r·η_dl/i_final`` when braking (the driveline loses in both directions;
  (S3) is written for driving only), limited to the motor's torque and power, the friction
  brakes taking what regeneration cannot;
- motor electrical power (S4) from the drive loss map: ``P_elec = T·ω + L_m(T, ω)``, i.e.
  ``T·ω/η_m`` when motoring and ``T·ω·η_m`` when regenerating;
- bus demand (S8) ``P_bus = P_motor,L + P_motor,R + P_ACS``;
- power following: the generator's electrical target is the bus demand plus a correction that
  returns the state of charge to ``SOC_ref``; the engine runs at constant speed, 1500 r/min
  while the target is low and 3800 r/min under load (hysteresis and a minimum dwell, a speed
  ramp), its torque from (S5) ``P_ICE = T_ICE·n_ICE/9550`` with the generator's losses
  ``P_ICE = P_gen + L_g`` (the seed's (S6) read this way: ``P_gen = η_gen·P_ICE`` is the
  generator's electrical output, ``L_g = (1 − η_gen)·P_ICE`` its copper and iron loss), within the
  full-load curve and a torque slew rate (turbocharger lag);
- DC bus balance (S7), (S10): the converter carries ``P_bus − η_DC/AC·P_gen``; the storage
  unit delivers ``P_batt = that/η_DC/DC`` when discharging and takes ``that·η_DC/DC`` when
  charging (the seed's (S7) divides in both directions, which would create energy while
  charging);
- state of charge (S9): ``dSOC/dt = −P_batt / (V_oc(SOC)·C_b)``.

Heat to coolant from look-up tables with linear interpolation (the seed's calibration tables):
each motor ``share_mot·L_m``, the generator ``share_gen·L_g``, and the controllers (the motor
inverters' share of the drive loss, the rectifier's ``(1 − η_DC/AC)·P_gen`` and the DC/DC
converter's loss). The tables are sampled from the loss models below on fixed grids.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.plants.components import Table2D
from tmscal.plants.hetv_bench import full_load_torque

G = 9.81
R_AIR = 287.05

VEHICLE = {
    # Table S1
    "mass": (25000.0, "kg", "vehicle mass"),
    "A_front": (4.9, "m2", "effective frontal area"),
    "C_d": (0.6, "1", "aerodynamic coefficient"),
    "r_sprocket": (0.31, "m", "sprocket radius"),
    "mu_roll": (0.065, "1", "coefficient of rolling friction (track on road)"),
    "eta_dl": (0.88, "1", "driveline efficiency"),
    "i_final": (4.0, "1", "final drive ratio"),
    "E_batt": (28.0, "kWh", "energy storage unit"),
    "V_bus": (800.0, "V", "nominal DC bus and storage voltage"),
    "P_mot_max": (390.0, "kW", "motor maximum power (each)"),
    "P_ice_max": (790.0, "kW", "ICE-generator maximum power"),
    # ours (the seed does not give them)
    "delta": (1.15, "1", "equivalent coefficient of rotating mass (tracks, sprockets, rotors)"),
    "T_mot_max": (3100.0, "N*m", "motor peak torque"),
    "n_mot_max": (3200.0, "rpm", "motor top speed"),
    "k_turn": (0.25, "1", "skid-steer lateral resistance coefficient"),
    "c_turn": (0.3, "1", "share of the steering differential lost as extra resistance"),
    "P_acs": (22.0, "kW", "auxiliary systems (crew compartment, electronics, a TMS actuator allowance)"),
    "eta_dcac": (0.975, "1", "generator rectifier (DC-AC converter) efficiency"),
    "eta_dcdc": (0.97, "1", "DC/DC converter efficiency"),
    "P_batt_max": (400.0, "kW", "storage unit power limit"),
    "SOC_0": (0.6, "1", "initial state of charge"),
    "SOC_ref": (0.6, "1", "state of charge the power following returns to"),
    "tau_soc": (300.0, "s", "time constant of the state-of-charge correction"),
    "V_oc0": (740.0, "V", "open-circuit voltage at SOC 0"),
    "V_oc1": (120.0, "V", "open-circuit voltage rise from SOC 0 to 1"),
    "n_low": (1500.0, "rpm", "engine speed at light load (start, idle)"),
    "n_high": (3800.0, "rpm", "engine speed under load"),
    "P_up": (180.0, "kW", "generator target above which the engine goes to n_high"),
    "P_down": (80.0, "kW", "generator target below which the engine may return to n_low"),
    "dwell_down": (20.0, "s", "time below P_down before returning to n_low"),
    "n_rate": (1200.0, "rpm/s", "engine speed ramp"),
    "T_rate": (1500.0, "N*m/s", "engine torque slew limit (turbocharger lag)"),
    "share_mot": (0.7, "1", "share of a drive's loss in the motor (the rest in its inverter)"),
    "share_gen": (0.9, "1", "share of the generator's loss to its coolant"),
    # loss models the tables are sampled from (kW; torque N*m, speed rad/s)
    "mot_kcu": (2.6e-6, "kW/(N*m)^2", "motor copper loss coefficient"),
    "mot_kfe": (1.0e-3, "kW/(rad/s)^1.5", "motor iron loss coefficient"),
    "mot_kw": (1.1e-5, "kW/(rad/s)^2", "motor windage and friction coefficient"),
    "mot_k0": (0.5, "kW", "motor and inverter no-load loss"),
    "inv_k1": (0.012, "1", "inverter loss per kW of electrical power"),
    "gen_kcu": (4.6e-6, "kW/(N*m)^2", "generator copper loss coefficient"),
    "gen_kfe": (8.8e-4, "kW/(rad/s)^1.5", "generator iron loss coefficient"),
    "gen_kw": (1.3e-5, "kW/(rad/s)^2", "generator windage coefficient"),
    "gen_k0": (1.0, "kW", "generator no-load loss"),
}


def nominal_vehicle() -> dict[str, float]:
    """The nominal vehicle and powertrain parameters by name (units in :data:`VEHICLE`)."""
    return {k: v[0] for k, v in VEHICLE.items()}


# --- loss models and their tables ------------------------------------------------------------
def drive_loss(T, w, p: dict):
    """Loss (kW) of one motor with its inverter at torque ``T`` (N·m, negative regenerating) and ``w`` rad/s."""
    w = np.abs(w)
    mech = np.abs(T * w) / 1000.0
    return p["mot_kcu"] * T**2 + p["mot_kfe"] * w**1.5 + p["mot_kw"] * w**2 + p["mot_k0"] + p["inv_k1"] * mech


def generator_loss(T, w, p: dict):
    """Loss (kW) of the generator driven at torque ``T`` (N·m, ≥ 0) and ``w`` rad/s."""
    w = np.abs(w)
    return p["gen_kcu"] * T**2 + p["gen_kfe"] * w**1.5 + p["gen_kw"] * w**2 + p["gen_k0"]


@dataclass(frozen=True)
class LossTables:
    """The calibration tables of the electric machines (kW on torque × speed in r/min grids)."""

    drive: Table2D
    generator: Table2D

    @classmethod
    def from_models(cls, p: dict, b: dict) -> "LossTables":
        rpm = np.pi / 30.0
        Tm = np.linspace(-p["T_mot_max"], p["T_mot_max"], 25)
        nm = np.linspace(0.0, p["n_mot_max"], 17)
        Tg = np.linspace(0.0, b["T_peak"], 15)
        ng = np.linspace(1000.0, 4000.0, 13)
        return cls(
            Table2D.sample(lambda T, n: drive_loss(T, n * rpm, p), Tm, nm),
            Table2D.sample(lambda T, n: generator_loss(T, n * rpm, p), Tg, ng),
        )


def efficiency_map(T, n, table: Table2D) -> np.ndarray:
    """Efficiency ``η = P_mech/(P_mech + L)`` (motoring) of a machine from its loss table; for Fig. S1."""
    mech = np.abs(T * n * np.pi / 30.0) / 1000.0
    loss = table(T, n)
    return np.where(mech > 0, mech / (mech + loss), 0.0)


# --- the cycle's loads ---------------------------------------------------------------------------
def _engine_speed(P_target: np.ndarray, p: dict, dt: float) -> np.ndarray:
    """Constant-speed operation: n_low until the target exceeds P_up, n_high until it stays below
    P_down for dwell_down, with a ramp of n_rate between them."""
    n = np.empty_like(P_target)
    mode_high, below, speed = False, 0.0, p["n_low"]
    for k, P in enumerate(P_target):
        if not mode_high and P > p["P_up"]:
            mode_high, below = True, 0.0
        elif mode_high:
            below = below + dt if P < p["P_down"] else 0.0
            if below >= p["dwell_down"]:
                mode_high = False
        target = p["n_high"] if mode_high else p["n_low"]
        step = p["n_rate"] * dt
        speed = speed + np.clip(target - speed, -step, step)
        n[k] = speed
    return n


def drive_loads(cycle, p: dict, b: dict, T_amb: float = 25.0, p_amb: float = 101.325, dt: float = 1.0) -> dict[str, np.ndarray]:
    """Every powertrain signal over a drive cycle.

    Parameters
    ----------
    cycle : mapping of str to array, shape (n_t,) each
        ``v_kmh``; optional ``grade_pct`` (%), ``f_terrain`` (1), ``steer`` (−1..1), else 0.
    p : dict
        Vehicle parameters (:data:`VEHICLE`).
    b : dict
        Engine constants (:data:`tmscal.plants.hetv_bench.BENCH`): the full-load curve.
    T_amb, p_amb : float
        Ambient temperature (degC) and pressure (kPa): the air density of the drag.
    dt : float
        Sample step, s.

    Returns
    -------
    dict of ndarray, shape (n_t,) each
        ``F_trac`` (kN), ``n_mL, n_mR`` (r/min), ``T_mL, T_mR`` (N·m), ``P_mL, P_mR`` (kW
        electrical), ``P_brake`` (kW at the tracks, friction brakes), ``P_bus``, ``P_gen`` (kW
        electrical), ``n_eng`` (r/min), ``T_eng`` (N·m), ``P_ice`` (kW), ``P_batt`` (kW, positive
        discharging), ``SOC``, ``Q_mL, Q_mR, Q_gen, Q_ctl`` (kW to coolant), ``limited`` (1 where
        the storage unit's power limit was reached).
    """
    get = lambda k: np.asarray(cycle[k], dtype=float) if k in cycle else None  # noqa: E731
    v = get("v_kmh") / 3.6
    n_t = v.size
    zeros = np.zeros(n_t)
    grade = get("grade_pct") if get("grade_pct") is not None else zeros
    f_terr = get("f_terrain") if get("f_terrain") is not None else zeros
    steer = get("steer") if get("steer") is not None else zeros
    alpha = np.arctan(grade / 100.0)
    M = p["mass"]
    rho = p_amb * 1000.0 / (R_AIR * (T_amb + 273.15))
    a = np.gradient(v, dt)
    moving = np.clip(v / 0.3, 0.0, 1.0)  # rolling and terrain resistance fade in over the first 0.3 m/s
    F_turn = np.abs(steer) * p["k_turn"] * M * G
    F = ((p["mu_roll"] + f_terr) * M * G * np.cos(alpha) * moving + 0.5 * rho * p["C_d"] * p["A_front"] * v**2
         + p["delta"] * M * a + M * G * np.sin(alpha) + p["c_turn"] * F_turn * moving)
    sides = {"L": F / 2 + np.sign(steer) * F_turn * moving / 2, "R": F / 2 - np.sign(steer) * F_turn * moving / 2}

    tables = LossTables.from_models(p, b)
    w_m = v / p["r_sprocket"] * p["i_final"]  # (S2), rad/s
    n_m = w_m * 30.0 / np.pi
    out = {"F_trac": F / 1000.0}
    P_brake = zeros.copy()
    P_motor, Q_inv = {}, zeros.copy()
    for side, Fs in sides.items():
        T = np.where(Fs >= 0, Fs * p["r_sprocket"] / (p["i_final"] * p["eta_dl"]),  # (S3)
                     Fs * p["r_sprocket"] * p["eta_dl"] / p["i_final"])
        T_lim = np.minimum(p["T_mot_max"], 1000.0 * p["P_mot_max"] / np.maximum(w_m, 1e-6))
        T_cmd = np.clip(T, -T_lim, T_lim)
        # braking beyond what the motor takes goes to the friction brakes (driving beyond its limit is a cycle error)
        P_brake += np.maximum(T_cmd - T, 0.0) * w_m / 1000.0 / p["eta_dl"]
        loss = tables.drive(T_cmd, n_m)
        P_el = T_cmd * w_m / 1000.0 + loss  # (S4) both ways
        P_motor[side] = P_el
        out[f"n_m{side}"], out[f"T_m{side}"], out[f"P_m{side}"] = n_m, T_cmd, P_el
        out[f"Q_m{side}"] = p["share_mot"] * loss
        Q_inv += (1 - p["share_mot"]) * loss
    P_bus = P_motor["L"] + P_motor["R"] + p["P_acs"]  # (S8)

    E_batt = p["E_batt"] * 3.6e6  # J
    C_b = E_batt / p["V_bus"]  # A·s at the nominal voltage
    n_eng = np.empty(n_t)
    T_eng = np.empty(n_t)
    P_gen = np.empty(n_t)
    P_batt = np.empty(n_t)
    soc = np.empty(n_t)
    limited = np.zeros(n_t)
    # the SOC correction needs SOC, which needs the torque: one pass, sample by sample
    s, T_prev = p["SOC_0"], 0.0
    P_target_open = P_bus / p["eta_dcac"]
    n_eng[:] = _engine_speed(P_target_open, p, dt)
    P_gen_max = p["P_ice_max"] * 0.96
    for k in range(n_t):
        soc[k] = s
        corr = (p["SOC_ref"] - s) * E_batt / p["tau_soc"] / 1000.0
        target = float(np.clip(P_bus[k] / p["eta_dcac"] + corr, 0.0, P_gen_max))
        n = n_eng[k]
        P_ice = target
        for _ in range(3):  # P_ICE = P_gen + L_g(T_ICE, n), T_ICE = 9550 P_ICE / n
            P_ice = target + float(tables.generator(9550.0 * P_ice / n, n))
        T_cmd = min(9550.0 * P_ice / n, float(full_load_torque(n, b)))
        T_k = T_prev + np.clip(T_cmd - T_prev, -p["T_rate"] * dt, p["T_rate"] * dt)
        T_k = max(T_k, 0.0)
        P_ice_k = T_k * n / 9550.0  # (S5)
        loss_g = float(tables.generator(T_k, n))
        P_gen[k] = max(P_ice_k - loss_g, 0.0)
        T_eng[k], T_prev = T_k, T_k
        P_conv = P_bus[k] - p["eta_dcac"] * P_gen[k]  # (S7), (S10): what the DC/DC converter carries
        Pb = P_conv / p["eta_dcdc"] if P_conv > 0 else P_conv * p["eta_dcdc"]
        if abs(Pb) > p["P_batt_max"]:
            limited[k] = 1.0
            Pb = float(np.clip(Pb, -p["P_batt_max"], p["P_batt_max"]))
        P_batt[k] = Pb
        V_oc = p["V_oc0"] + p["V_oc1"] * s
        s = s - Pb * 1000.0 * dt / (V_oc * C_b)  # (S9)
    out.update(P_brake=P_brake, P_bus=P_bus, P_gen=P_gen, n_eng=n_eng, T_eng=T_eng,
               P_ice=T_eng * n_eng / 9550.0, P_batt=P_batt, SOC=soc, limited=limited)
    loss_gen = np.maximum(out["P_ice"] - P_gen, 0.0)
    out["Q_gen"] = p["share_gen"] * loss_gen
    P_conv = P_bus - p["eta_dcac"] * P_gen
    out["Q_ctl"] = Q_inv + (1 - p["eta_dcac"]) * P_gen + np.abs(P_conv) * (1 - p["eta_dcdc"])
    return out
