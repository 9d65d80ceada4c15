"""Seeded stand-ins for three kinds of real recordings a new user brings (issue 10).

Each maker writes a CSV log and a channel map into a folder, as a user's logger would give
them, with physics the identified models do not contain (nonlinearity, unmeasured states,
slow drifts), sensor noise and the logger's quantisation:

``rig``
    A two-heater lab rig like the TCLab: two heaters (commands in %) on two small aluminium
    sinks coupled by conduction and radiation, each read by a lagged thermistor (4 states, 2
    measured), ambient drifting slowly; logged at about 1 s with 0.99-1.01 s jitter, ~2000 s.
``building``
    A building heating test: indoor air, interior mass and envelope (3 states, the air
    measured), heater power in W, solar irradiance W/m², ambient temperature, an unmeasured
    internal gain that wanders; 5-minute steps over several days, time in hours.
``wall``
    A wall in a climate chamber: inside and outside air temperatures in, the heat flux at the
    inside surface out (W/m², crossing zero); a 6-node conduction model of a 0.2 m
    uninsulated brick wall behind surface films (a real wall's slow conduction: its memory, about
    a day, is as long as the test window); 10 s steps.

Run ``python benchmarks/own_data.py DIR`` to write all three (``--seed``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

KELVIN = 273.15
SIGMA_SB = 5.67e-8


def _rk4(f, x, u, h):
    k1 = f(x, u)
    k2 = f(x + h / 2 * k1, u)
    k3 = f(x + h / 2 * k2, u)
    k4 = f(x + h * k3, u)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _simulate(f, x0, t, u, h):
    """States at the sample times ``t`` (inputs ``u[k]`` held over ``[t_k, t_k+1)``), RK4 steps ≤ ``h``."""
    x = np.array(x0, dtype=float)
    out = np.empty((len(t), x.size))
    out[0] = x
    for k in range(len(t) - 1):
        dt = t[k + 1] - t[k]
        n = max(1, int(np.ceil(dt / h)))
        for _ in range(n):
            x = _rk4(f, x, u[k], dt / n)
        out[k + 1] = x
    return out


def _steps(rng, n, lo, hi, min_len, max_len):
    """A held random level in [lo, hi] changing after random durations (samples)."""
    out = np.empty(n)
    k = 0
    while k < n:
        m = int(rng.integers(min_len, max_len + 1))
        out[k : k + m] = rng.uniform(lo, hi)
        k += m
    return out


def _quantise(x, q):
    return np.round(x / q) * q


def _write(folder: Path, name: str, header: list[str], cols: list[np.ndarray], fmt: list[str], channel_map: str) -> tuple[Path, Path]:
    folder.mkdir(parents=True, exist_ok=True)
    csv = folder / f"{name}.csv"
    with open(csv, "w") as fh:
        fh.write(",".join(header) + "\n")
        for row in zip(*cols):
            fh.write(",".join(f % v for f, v in zip(fmt, row)) + "\n")
    cmap = folder / f"{name}.toml"
    cmap.write_text(channel_map)
    return csv, cmap


# --- the two-heater rig ------------------------------------------------------------------------
RIG_MAP = """\
# two-heater lab rig: heaters in %, sensor temperatures in degC, time in s (jittered)
[channels.time]
role = "time"
unit = "s"
[channels.T1]
role = "state"
unit = "degC"
[channels.T2]
role = "state"
unit = "degC"
[channels.Q1]
role = "input"
unit = "%"
[channels.Q2]
role = "input"
unit = "%"
"""


def make_rig(folder: Path, seed: int = 0, duration_s: float = 2000.0) -> tuple[Path, Path]:
    rng = np.random.default_rng((seed, 1))
    n = int(duration_s) + 1
    t = np.concatenate([[0.0], np.cumsum(rng.uniform(0.99, 1.01, n - 1))])
    Q1 = _steps(rng, n, 0, 100, 60, 300)
    Q2 = _steps(rng, n, 0, 100, 60, 300)
    Q1[:30] = Q2[:30] = 0
    Ta0 = 23.0 + rng.normal(0, 0.5)
    drift = 0.6 * np.sin(2 * np.pi * t / 5000.0 + rng.uniform(0, 2 * np.pi))  # the room warms and cools
    p = dict(m=0.004 * rng.uniform(0.95, 1.05), cp=500.0, U=10.0 * rng.uniform(0.9, 1.1), A=1.2e-3, As=2e-4, eps=0.9,
             a1=0.0100, a2=0.0075, Us=18.0, tau_s=[12.0 * rng.uniform(0.8, 1.2), 16.0 * rng.uniform(0.8, 1.2)])

    def f(x, u):
        q1, q2, ta = u
        TH1, TH2, TC1, TC2 = x
        Ta, H1, H2 = ta + KELVIN, TH1 + KELVIN, TH2 + KELVIN
        q12 = p["Us"] * p["As"] * (TH2 - TH1) + p["eps"] * SIGMA_SB * p["As"] * (H2**4 - H1**4)
        mc = p["m"] * p["cp"]
        d1 = (p["U"] * p["A"] * (ta - TH1) + p["eps"] * SIGMA_SB * p["A"] * (Ta**4 - H1**4) + q12 + p["a1"] * q1) / mc
        d2 = (p["U"] * p["A"] * (ta - TH2) + p["eps"] * SIGMA_SB * p["A"] * (Ta**4 - H2**4) - q12 + p["a2"] * q2) / mc
        return np.array([d1, d2, (TH1 - TC1) / p["tau_s"][0], (TH2 - TC2) / p["tau_s"][1]])

    u = np.column_stack([Q1, Q2, Ta0 + drift])
    x = _simulate(f, [Ta0] * 4, t, u, 0.5)
    T1 = _quantise(x[:, 2] + rng.normal(0, 0.1, n), 0.01)
    T2 = _quantise(x[:, 3] + rng.normal(0, 0.1, n), 0.01)
    return _write(folder, "rig", ["time", "T1", "T2", "Q1", "Q2"], [t, T1, T2, Q1, Q2],
                  ["%.3f", "%.2f", "%.2f", "%.1f", "%.1f"], RIG_MAP)


# --- the building heating test -------------------------------------------------------------------
BUILDING_MAP = """\
# building heating test: 5-minute steps, time in hours
[channels.time]
role = "time"
unit = "h"
[channels.T_in]
role = "state"
unit = "degC"
[channels.P_heat]
role = "input"
unit = "W"
[channels.G_sol]
role = "disturbance"
unit = "W/m2"
[channels.T_amb]
role = "disturbance"
unit = "degC"
"""


def make_building(folder: Path, seed: int = 0, days: float = 8.0) -> tuple[Path, Path]:
    rng = np.random.default_rng((seed, 2))
    dt_h = 5.0 / 60.0
    n = int(days * 24 / dt_h) + 1
    t_h = np.arange(n) * dt_h
    # heater: a pseudo-random on/off test sequence between 0 and 2.5 kW, held 1-8 h
    P = np.where(_steps(rng, n, 0, 1, 12, 96) > 0.5, 3500.0, 0.0) * rng.uniform(0.9, 1.1)
    day = 2 * np.pi * (t_h - 14.0) / 24.0
    weather = np.cumsum(rng.normal(0, 0.08, n))
    weather -= np.linspace(weather[0], weather[-1], n)
    T_amb = 6.0 + 4.0 * np.cos(day) + weather + rng.normal(0, 0.1, n)
    hour = t_h % 24.0
    clear = np.clip(np.sin(np.pi * (hour - 7.0) / 10.0), 0, None) ** 1.5 * 650.0
    clouds = np.clip(0.6 + 0.4 * np.sin(2 * np.pi * t_h / 31.0 + rng.uniform(0, 6)) + rng.normal(0, 0.2, n), 0.05, 1.0)
    G = np.clip(clear * clouds, 0, None)
    # unmeasured internal gain (people, appliances): slow AR(1) in W, 0..300 W
    gain = np.empty(n)
    g = 100.0
    for k in range(n):
        g = g + (100.0 - g) * (dt_h / 6.0) + rng.normal(0, 12.0)
        gain[k] = np.clip(g, 0, 300)
    s = rng.uniform(0.9, 1.1, 6)
    Ci, Cm, Ce = 0.25 * s[0], 4.0 * s[1], 6.0 * s[2]  # kWh/K
    Rim, Rie, Rea = 0.5 * s[3], 1.2 * s[4], 3.0 * s[5]  # K/kW
    Ai, Am, Ae = 1.5e-3, 3.0e-3, 1.0e-3  # kW per W/m² (effective apertures, m²)

    def f(x, u):
        ti, tm, te = x
        p_kw, g_sol, ta, q_int = u
        dti = ((tm - ti) / Rim + (te - ti) / Rie + p_kw + q_int + Ai * g_sol) / Ci
        dtm = ((ti - tm) / Rim + Am * g_sol) / Cm
        dte = ((ti - te) / Rie + (ta - te) / Rea + Ae * g_sol) / Ce
        return np.array([dti, dtm, dte])

    u = np.column_stack([P / 1000.0, G, T_amb, gain / 1000.0])
    x = _simulate(f, [18.0, 18.0, 12.0], t_h, u, dt_h / 5)
    T_in = _quantise(x[:, 0] + rng.normal(0, 0.1, n), 0.01)
    return _write(folder, "building", ["time", "T_in", "P_heat", "G_sol", "T_amb"], [t_h, T_in, P, _quantise(G, 0.1), T_amb],
                  ["%.6f", "%.2f", "%.1f", "%.1f", "%.2f"], BUILDING_MAP)


# --- the wall in a climate chamber -----------------------------------------------------------------
WALL_MAP = """\
# wall in a climate chamber: air temperatures in, heat flux at the inside surface out (W/m2)
[channels.time]
role = "time"
unit = "s"
[channels.T_i]
role = "input"
unit = "degC"
[channels.T_o]
role = "input"
unit = "degC"
[channels.q]
role = "output"
unit = "W/m2"
"""


def make_wall(folder: Path, seed: int = 0, days: float = 3.0) -> tuple[Path, Path]:
    rng = np.random.default_rng((seed, 3))
    dt = 10.0
    n = int(days * 86400 / dt) + 1
    t = np.arange(n) * dt
    # inside: slow set-point changes smoothed by the chamber's own control; outside: a daily cycle
    Ti_set = _steps(rng, n, 18, 24, 4 * 360, 12 * 360)
    Ti = np.empty(n)
    v = Ti_set[0]
    for k in range(n):
        v += (Ti_set[k] - v) * dt / 1800.0
        Ti[k] = v
    To = 20.0 + 9.0 * np.sin(2 * np.pi * t / 86400.0 + rng.uniform(0, 2 * np.pi)) + _steps(rng, n, -3, 3, 6 * 360, 18 * 360)
    To_s = np.empty(n)
    v = To[0]
    for k in range(n):
        v += (To[k] - v) * dt / 3600.0
        To_s[k] = v
    s = rng.uniform(0.9, 1.1, 3)
    # an uninsulated brick wall, 0.2 m in 6 nodes (per m²): L² ρc / k ≈ 0.04 · 1.6e6 / 0.8 s ≈ 22 h, the
    # slow conduction of a real wall (a thin test panel's few hours would make the memory easy)
    n_nodes = 6
    dx = np.full(n_nodes, 0.2 / n_nodes)
    kk = np.full(n_nodes, 0.8 * s[0])
    C = np.full(n_nodes, 1.6e6 * s[1]) * dx
    R_half = dx / (2 * kk)
    h_i, h_o = 7.7 * s[2], 25.0
    R_links = R_half[:-1] + R_half[1:]
    Ri, Ro = 1 / h_i + R_half[0], 1 / h_o + R_half[-1]

    def f(x, u):
        ti, to = u
        flow = (x[:-1] - x[1:]) / R_links
        q_in = (ti - x[0]) / Ri
        q_out = (x[-1] - to) / Ro
        dx_ = np.empty_like(x)
        dx_[0] = q_in - flow[0]
        dx_[1:-1] = flow[:-1] - flow[1:]
        dx_[-1] = flow[-1] - q_out
        return dx_ / C

    u = np.column_stack([Ti, To_s])
    x0 = np.linspace(Ti[0], To_s[0], n_nodes)
    # settle the wall over two days of the first conditions, so the log starts near equilibrium
    warm = _simulate(f, x0, np.arange(0, 2 * 86400 + dt, dt), np.tile(u[0], (int(2 * 86400 / dt) + 1, 1)), dt)
    x = _simulate(f, warm[-1], t, u, dt)
    # flux at the inside surface: film plus the half node, with sensor noise; the air temperatures noisy too
    q = (Ti - x[:, 0]) / Ri
    return _write(folder, "wall", ["time", "T_i", "T_o", "q"],
                  [t, Ti + rng.normal(0, 0.05, n), To_s + rng.normal(0, 0.05, n), q + rng.normal(0, 0.05, n)],
                  ["%.1f", "%.3f", "%.3f", "%.4f"], WALL_MAP)


MAKERS = {"rig": make_rig, "building": make_building, "wall": make_wall}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    for name, make in MAKERS.items():
        print(name, *make(a.folder, a.seed))
