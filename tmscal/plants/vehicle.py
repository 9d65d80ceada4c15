"""Longitudinal vehicle model: from a speed trace to traction power and battery current.

The drive cycle's loads are the BEV plant's measured disturbances, computed once per case
and logged as a vehicle bus would carry them:

- road load ``F = k_rot·m·a + c_rr·m·g + ½·ρ·CdA·v²`` (rolling resistance only while moving);
- wheel power ``P_wheel = F·v``; shaft power ``P_trac = P_wheel / η_gear`` when driving;
  when braking, regeneration recovers ``η_gear·share·P_wheel`` (fading out below
  ``v_regen_fade``, limited to ``P_regen_max``), friction brakes take the rest;
- battery power ``P_dc = P_trac + motor loss + inverter loss + P_aux`` with the loss maps of
  :mod:`tmscal.plants.components` (the same the plant heats its components with);
- battery current from ``P_dc = (OCV − R·I)·I``: ``I = (OCV − √(OCV² − 4·R·P_dc)) / (2R)``
  at the pack's 25 °C resistance.
"""

from __future__ import annotations

import numpy as np

from tmscal.plants import components as C

G = 9.81

VEHICLE = {
    # name: (value, unit, description)
    "mass": (2000.0, "kg", "vehicle test mass"),
    "k_rot": (1.05, "1", "rotating-mass factor"),
    "c_rr": (0.009, "1", "rolling-resistance coefficient"),
    "CdA": (0.62, "m2", "drag coefficient times frontal area"),
    "rho_air": (1.2, "kg/m3", "air density for aerodynamic drag"),
    "eta_gear": (0.96, "1", "gearbox and final-drive efficiency"),
    "regen_share": (0.85, "1", "share of braking power the brake blending gives to regeneration"),
    "P_regen_max": (80.0, "kW", "regenerative shaft power limit"),
    "v_regen_fade": (10.0, "km/h", "speed below which regeneration fades out linearly"),
    "OCV": (400.0, "V", "pack open-circuit voltage"),
}


def nominal_vehicle() -> dict[str, float]:
    """Nominal vehicle parameters by name (units in :data:`VEHICLE`)."""
    return {k: v[0] for k, v in VEHICLE.items()}


def drive_loads(v_kmh, vehicle: dict, plant: dict, P_aux: float, dt: float = 1.0) -> dict[str, np.ndarray]:
    """Traction power and battery current over a speed trace.

    Parameters
    ----------
    v_kmh : array_like, shape (n_t,)
        Vehicle speed, km/h, sampled every ``dt`` s.
    vehicle : dict
        Vehicle parameters (:data:`VEHICLE`).
    plant : dict
        BEV plant parameters; the loss maps and pack resistance are taken from it.
    P_aux : float
        Auxiliary electrical load (HVAC, 12 V net, TMS actuators), kW.

    Returns
    -------
    dict of ndarray, shape (n_t,) each
        ``P_wheel`` and ``P_trac`` (kW), ``P_dc`` (kW), ``I_bat`` (A, positive discharging).
    """
    v_kmh = np.asarray(v_kmh, dtype=float)
    v = v_kmh / 3.6
    a = np.gradient(v, dt)
    force = (
        vehicle["k_rot"] * vehicle["mass"] * a
        + vehicle["c_rr"] * vehicle["mass"] * G * (v > 0)
        + 0.5 * vehicle["rho_air"] * vehicle["CdA"] * v**2
    )
    P_wheel = force * v / 1000.0
    fade = np.clip(v_kmh / vehicle["v_regen_fade"], 0.0, 1.0)
    regen = np.maximum(P_wheel * vehicle["eta_gear"] * vehicle["regen_share"] * fade, -vehicle["P_regen_max"])
    P_trac = np.where(P_wheel >= 0, P_wheel / vehicle["eta_gear"], regen)
    P_dc = (
        P_trac
        + C.motor_loss(P_trac, v_kmh, plant["mot_c0"], plant["mot_cv"], plant["mot_cP"])
        + C.inverter_loss(P_trac, plant["inv_e0"], plant["inv_eP"])
        + P_aux
    )
    R, ocv = plant["R25_bat"], vehicle["OCV"]
    I_bat = (ocv - np.sqrt(ocv**2 - 4 * R * P_dc * 1000.0)) / (2 * R)
    return {"P_wheel": P_wheel, "P_trac": P_trac, "P_dc": P_dc, "I_bat": I_bat}
