"""Drive cycles of the tracked vehicle: the seed's typical cycle (Fig. S6, Table S6) and random training segments.

Each driving state has a seeded generator of its targets (speed, grade, terrain resistance,
steering); a forward pass then makes the speed what the vehicle can do (acceleration within
the motors' torque and power at the track, braking within 2 m/s²), so every cycle is feasible
by construction. Columns: ``t_s``, ``v_kmh``, ``grade_pct`` (%, tan α·100), ``f_terrain``
(rolling resistance added by soft ground, 1), ``steer`` (skid-steer differential, −1..1,
positive turns right) and ``state``.

:data:`REFERENCE_SEGMENTS` is the order of states in the shipped cycle: its durations add up
to Table S6 (starting 135 s, accelerating 700, decelerating 185, cruising 545, climbing 120,
descending 65, off-road 800, idling 250; 2800 s), with the high-dynamic stretches where
Fig. S7 has them (300–700 s, 1750–2550 s). ``python -m tmscal.plants.hetv_cycle`` rewrites
``tmscal/plants/data/hetv_tracked.csv`` from :data:`REFERENCE_SEED`; a test checks the file
is what the generator gives. :func:`training_cycle` draws the other family: random sequences of
states with random durations, never the reference order (the seed's RL agent trained on such
segments and was tested on the cycle, which it had not seen).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from tmscal.plants.hetv_powertrain import G, nominal_vehicle

STATES = ("starting", "accelerating", "decelerating", "cruising", "climbing", "descending", "off-road", "idling")
TABLE_S6 = {"starting": 135, "accelerating": 700, "decelerating": 185, "cruising": 545, "climbing": 120,
            "descending": 65, "off-road": 800, "idling": 250}
REFERENCE_SEGMENTS = (
    ("starting", 135), ("accelerating", 165), ("cruising", 80), ("accelerating", 320), ("decelerating", 60),
    ("cruising", 340), ("climbing", 120), ("descending", 65), ("accelerating", 115), ("decelerating", 45),
    ("cruising", 125), ("decelerating", 80), ("accelerating", 100), ("off-road", 800), ("idling", 250),
)
REFERENCE_SEED = 16
DATA = Path(__file__).with_name("data") / "hetv_tracked.csv"
V_ROAD = 85.0
"""Top speed on road, km/h (Table S1)."""
V_OFFROAD = 65.0
"""Top speed off road, km/h (Table S1)."""
A_BRAKE = 2.0
"""Largest deceleration of the cycle, m/s²."""
COLUMNS = ("t_s", "v_kmh", "grade_pct", "f_terrain", "steer", "state")
DECIMALS = {"v_kmh": 2, "grade_pct": 2, "f_terrain": 4, "steer": 3}


def _smooth(x: np.ndarray, width: int) -> np.ndarray:
    """Centred moving average of ``width`` samples, edges held."""
    if width <= 1:
        return x
    pad = np.r_[np.full(width, x[0]), x, np.full(width, x[-1])]
    return np.convolve(pad, np.ones(width) / width, mode="same")[width:-width]


def _ramp(v0: float, v1: float, rate_kmh_s: float, n: int) -> np.ndarray:
    """From ``v0`` towards ``v1`` at ``rate`` km/h per s, then held, ``n`` samples."""
    step = np.sign(v1 - v0) * rate_kmh_s
    out = v0 + step * np.arange(1, n + 1)
    return np.where(step > 0, np.minimum(out, v1), np.maximum(out, v1)) if step else np.full(n, v0)


def _segment(state: str, n: int, v0: float, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Targets of one state over ``n`` samples, entered at speed ``v0`` (km/h)."""
    zeros = np.zeros(n)
    grade, terr, steer = zeros.copy(), zeros.copy(), zeros.copy()
    if state in ("idling",):
        v = zeros.copy()
    elif state == "starting":
        rest = int(0.55 * n)
        v = np.r_[np.zeros(rest), _ramp(0.0, rng.uniform(8, 14), rng.uniform(0.5, 0.9), n - rest)]
    elif state == "accelerating":
        v, cur = [], v0
        while len(v) < n:  # bursts of acceleration, each followed by a short hold and a lift-off
            target = min(cur + rng.uniform(12, 35), V_ROAD)
            burst = _ramp(cur, target, rng.uniform(1.5, 3.5), int(abs(target - cur) / 1.5) + 1)
            hold = np.full(int(rng.integers(3, 12)), target)
            dip = _ramp(target, target - rng.uniform(2, 8), rng.uniform(1.0, 2.5), int(rng.integers(3, 8)))
            v += [*burst, *hold, *dip]
            cur = v[-1]
            if cur >= V_ROAD - 8:
                cur = V_ROAD - rng.uniform(20, 35)
                v += list(_ramp(v[-1], cur, rng.uniform(2, 4), int(rng.integers(6, 12))))
        v = np.asarray(v[:n])
    elif state == "cruising":
        level = v0 if v0 > 30 else rng.uniform(55, 80)
        ou = np.zeros(n)
        for k in range(1, n):  # Ornstein–Uhlenbeck speed wander around the level, τ = 20 s, σ = 2 km/h
            ou[k] = ou[k - 1] * (1 - 1 / 20) + 2.0 * np.sqrt(2 / 20) * rng.standard_normal()
        v = np.clip(np.r_[_ramp(v0, level, 2.0, min(n, 15)), np.full(max(n - 15, 0), level)][:n] + ou, 0, V_ROAD)
    elif state == "decelerating":
        target = v0 * rng.uniform(0.15, 0.5)
        v = _ramp(v0, target, rng.uniform(1.5, 3.5), n)
    elif state == "climbing":
        g = rng.uniform(15, 25)
        grade = np.minimum(np.arange(n) / 15.0, 1.0) * g
        v = _ramp(v0, rng.uniform(12, 20), 2.5, n)
        terr = np.full(n, rng.uniform(0.0, 0.02))
    elif state == "descending":
        g = -rng.uniform(10, 20)
        grade = np.minimum(np.arange(n) / 10.0, 1.0) * g
        grade[-10:] *= np.linspace(1, 0, 10)[: min(10, n)]
        v = _ramp(v0, rng.uniform(15, 25), 2.0, n)
    elif state == "off-road":
        v = np.empty(n)
        k, cur = 0, v0
        while k < n:  # speed changes every 10–40 s between 15 and 45 km/h
            m = int(rng.integers(10, 41))
            v[k : k + m] = _ramp(cur, rng.uniform(15, 45), rng.uniform(1.5, 3.0), m)[: n - k]
            cur, k = v[min(k + m, n) - 1], k + m
        tail = min(40, n)
        v[-tail:] = np.minimum(v[-tail:], _ramp(v[-tail], 0.0, 2.5, tail))  # to a standstill at its end
        knots = np.r_[0, np.cumsum(rng.integers(20, 61, size=n // 20 + 2))]
        terr = np.interp(np.arange(n), knots, rng.uniform(0.03, 0.12, knots.size))
        grade = _smooth(np.interp(np.arange(n), knots, rng.uniform(-8, 8, knots.size)), 9)
        k = int(rng.integers(5, 30))
        while k < n:  # steering pulses of 5–15 s every 20–60 s
            m = int(rng.integers(5, 16))
            steer[k : k + m] = rng.uniform(0.1, 0.4) * rng.choice([-1.0, 1.0])
            k += m + int(rng.integers(20, 61))
        steer = _smooth(steer, 3)
    else:
        raise ValueError(f"unknown driving state {state!r}; states: {', '.join(STATES)}")
    return {"v_kmh": np.asarray(v, dtype=float), "grade_pct": grade, "f_terrain": terr, "steer": steer}


def _feasible(v_target: np.ndarray, grade: np.ndarray, terr: np.ndarray, p: dict, dt: float = 1.0) -> np.ndarray:
    """The speed the vehicle follows: towards the target, accelerating within the tracks' torque
    and power (both motors, through the driveline), braking within :data:`A_BRAKE`."""
    v = np.empty_like(v_target)
    v[0] = v_target[0] / 3.6
    M, g = p["mass"], G
    F_max = 2 * p["T_mot_max"] * p["i_final"] * p["eta_dl"] / p["r_sprocket"]
    P_max = 2 * p["P_mot_max"] * 1000.0 * p["eta_dl"] * 0.95  # a margin for the loss tables and steering
    for k in range(1, v.size):
        vt = v_target[k] / 3.6
        alpha = np.arctan(grade[k] / 100.0)
        F_res = ((p["mu_roll"] + terr[k]) * M * g * np.cos(alpha) + M * g * np.sin(alpha)
                 + 0.5 * 1.2 * p["C_d"] * p["A_front"] * v[k - 1] ** 2)
        F_av = min(F_max, P_max / max(v[k - 1], 0.5))
        a_up = max((F_av - F_res) / (p["delta"] * M), 0.0)
        v[k] = min(vt, v[k - 1] + a_up * dt) if vt >= v[k - 1] else max(vt, v[k - 1] - A_BRAKE * dt)
    return v * 3.6


def build(segments, seed: int) -> pd.DataFrame:
    """The cycle of ``segments`` (``(state, seconds)`` pairs) drawn with ``seed``, 1 s samples."""
    rng = np.random.default_rng([seed, 6])
    parts, v0 = [], 0.0
    for state, n in segments:
        seg = _segment(state, int(n), v0, rng)
        seg["state"] = np.full(int(n), state)
        parts.append(seg)
        v0 = float(seg["v_kmh"][-1])
    cols = {k: np.concatenate([s[k] for s in parts]) for k in ("v_kmh", "grade_pct", "f_terrain", "steer", "state")}
    p = nominal_vehicle()
    top = np.where(cols["state"] == "off-road", V_OFFROAD, V_ROAD)
    v = _feasible(np.minimum(_smooth(cols["v_kmh"], 3), top), cols["grade_pct"], cols["f_terrain"], p)
    v[cols["state"] == "idling"] = 0.0
    table = pd.DataFrame({"t_s": np.arange(v.size, dtype=float), "v_kmh": v, "grade_pct": cols["grade_pct"],
                          "f_terrain": cols["f_terrain"], "steer": cols["steer"], "state": cols["state"]})
    for col, dec in DECIMALS.items():
        table[col] = table[col].round(dec) + 0.0  # no negative zeros in the file
    return table


def reference_cycle() -> pd.DataFrame:
    """The seed's typical cycle (Fig. S6, Table S6), as shipped in ``hetv_tracked.csv``."""
    return build(REFERENCE_SEGMENTS, REFERENCE_SEED)


def training_cycle(seed: int, duration_s: int = 1800) -> pd.DataFrame:
    """A random training segment: states in random order (starting only first, idling at most
    40 s at a time), each for 30–240 s, drawn with ``seed``."""
    rng = np.random.default_rng([seed, 7])
    segments, total = [], 0
    if rng.uniform() < 0.3:
        segments.append(("starting", int(rng.integers(60, 136))))
        total += segments[-1][1]
    moving = [s for s in STATES if s not in ("starting", "idling")]
    while total < duration_s:
        state = str(rng.choice(moving + ["idling"], p=[0.2, 0.12, 0.2, 0.1, 0.08, 0.22, 0.08]))
        n = int(rng.integers(15, 41)) if state == "idling" else int(rng.integers(30, 241))
        n = min(n, duration_s - total)
        segments.append((state, n))
        total += n
    return build(segments, int(rng.integers(1 << 31)))


def state_durations(states) -> dict[str, int]:
    """Seconds spent in each state (1 s samples), in :data:`STATES` order."""
    states = np.asarray(states)
    return {s: int(np.sum(states == s)) for s in STATES}


if __name__ == "__main__":
    from tmscal.data.atomic import atomic_path

    with atomic_path(DATA) as tmp:
        reference_cycle().to_csv(tmp, index=False)
    print(f"wrote {DATA}")
