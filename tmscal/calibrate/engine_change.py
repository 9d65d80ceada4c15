"""Closed-loop logs of a changed engine under an old calibration (``datasets make dyno --engine-change F``).

The plant is the dyno with its rig effects and the engine's heat-rejection coefficients
``a1..a3`` of both block regions scaled by ``F`` (``a0``, the parasitic part, unchanged: the
paper's assumption for the recalibration). The old calibration's controller holds both loops at
their nominal setpoints while the dyno runs what the recursive least squares needs: a few
engine speeds held in turn (at a fixed speed the flows are fixed and the engine block is a
linear system), with load steps at each. The log has the dyno campaign's channels, sensor noise
and logger resolution; the provenance keeps the true coefficients.
"""

from __future__ import annotations

import shlex
from pathlib import Path

import numpy as np
import pandas as pd

from tmscal.calibrate.calibration import Calibration, find_calibration
from tmscal.calibrate.trim import DirectChannel, Trim, state_guess
from tmscal.closedloop import Cycle, run_closed_loop
from tmscal.data.dataset import Dataset
from tmscal.errors import ConfigError
from tmscal.plants import dyno as D
from tmscal.plants import dyno_make as M

HEAT_COEFFICIENTS = ("a1_1", "a2_1", "a3_1", "a1_2", "a2_2", "a3_2")
SPEEDS = (1000.0, 2500.0, 4000.0, 6000.0)
LOAD_RANGE = (0.0, 200.0)
LOAD_HOLD_S = 15
DURATION_S = 600
WATER = (20.0, 1.2)
"""Cooling water inlet temperature (degC) and flow of each loop (kg/s) during the logs."""


def changed_params(factor: float, base: dict | None = None) -> dict:
    """The rig's nominal parameters (or ``base``) with ``a1..a3`` of both regions times ``factor``."""
    p = dict(base or D.nominal_params())
    for k in HEAT_COEFFICIENTS:
        p[k] = p[k] * factor
    return p


def excitation(seed: int, duration_s: int = DURATION_S, load_hold_s: int = LOAD_HOLD_S) -> np.ndarray:
    """Speeds held in turn (seeded order), loads stepped every ``load_hold_s``: ``(n, 2)`` of (N, L)."""
    rng = np.random.default_rng([seed, 7])
    n = int(duration_s) + 1
    seg = int(np.ceil(n / len(SPEEDS)))
    N = np.repeat(rng.permutation(SPEEDS), seg)[:n]
    L = np.repeat(rng.uniform(*LOAD_RANGE, int(np.ceil(n / load_hold_s))), load_hold_s)[:n]
    return np.c_[N, L]


def make_engine_change(calibration: str, factor: float = 1.3, seed: int = 0, noise: float = 1.0, *,
                       name: str = "dyno-engine-change", duration_s: int = DURATION_S, store=None) -> Dataset:
    """Simulate the changed engine under ``calibration`` into a dataset.

    ``calibration`` is what ``calibrate --baseline`` takes: an engine's name (its newest
    calibration in the engine store), a ``calibration.json``, a run directory, or a calibrate
    recipe's stem (its latest run under ``reports/``)."""
    if not factor > 0:
        raise ConfigError(f"--engine-change must be > 0, got {factor}")
    cal_file = find_calibration(calibration, Path("reports"), store)
    cal = Calibration.load(cal_file)
    model = cal.design_model(store=store)
    params = changed_params(factor)
    plant = D.dyno_model(params)
    NL = excitation(seed, duration_s)
    n = len(NL)
    t = np.arange(n) * D.DT
    d = np.c_[NL, np.full(n, WATER[0]), np.full(n, WATER[1]), np.full(n, WATER[1])]
    refs = np.array([[model_sp for model_sp in _setpoints(cal)]] * n)
    outputs = [lp.output for lp in cal.loops]
    cycle = Cycle("engine-change", t, d, refs, outputs)
    new, _ = cal.controllers(state_guess(model, float(refs[0, 0])))
    heaters = [float(lp.feedforward.heater(lp.features(d[0], refs[0, lp.reference]))[0]) for lp in cal.loops]
    trim = Trim(plant, cal.loops[0].output, cal.loops[0].valve, cal.loops[0].valve_limits,
                [DirectChannel(lp.output, lp.valve, lp.valve_limits) for lp in cal.loops[1:]])
    u = np.zeros(plant.nu)
    for lp, q in zip(cal.loops, heaters):
        u[plant.input_names.index(lp.heater)] = q
    start = trim.solve(u, d[0], refs[0], state_guess(plant, float(refs[0, 0])))
    res = run_closed_loop(plant, new, cycle, start.x, start.u, model=model, seed=seed)
    if res.status != "ok":
        raise ConfigError(f"engine change ×{factor:g}: the closed loop stopped: {res.message}")
    table = _log(plant, res, seed, noise)
    units = D.param_units()
    provenance = {
        "plant": "dyno", "engine_change": float(factor), "seed": int(seed), "noise": float(noise),
        "calibration": str(calibration), "calibration_file": str(cal_file),
        "calibration_design_model": cal.model.get("ref", {}), "heat_coefficients_scaled": list(HEAT_COEFFICIENTS),
        "command_line": shlex.join(["tmscal", "datasets", "make", "dyno", "--engine-change", f"{factor:g}", "--calibration",
                                    str(calibration), "--seed", str(seed), "--dataset", name]
                                   + (["--duration", str(int(duration_s))] if int(duration_s) != DURATION_S else [])),
        "excitation": {"speeds_rpm": list(SPEEDS), "load_range_Nm": list(LOAD_RANGE), "load_hold_s": LOAD_HOLD_S,
                       "water": {"T_cw_in": WATER[0], "W_cw": WATER[1]}},
        "controller": "the calibration's new controller (feedforward + PI-lag)",
        "plant_params": {k: {"value": v, "unit": units[k]} for k, v in params.items()},
        "effects": D.Effects().to_dict(),
    }
    attrs = [{"campaign": "engine_change", "label": f"engine-change-x{factor:g}", "samples": n, "duration_s": float(t[-1])}]
    return Dataset(name=name, table=table, channels=M.channels(), dt=D.DT, cases=attrs, provenance=provenance)


def _setpoints(cal: Calibration) -> list[float]:
    return [float(lp.design.get("new", {}).get("setpoint", 90.0)) for lp in cal.loops]


def _log(plant, res, seed: int, noise: float) -> pd.DataFrame:
    """The logged channels of a closed-loop run, with the dyno campaign's noise and resolution."""
    r = M.Realism().scaled(noise)
    rng = np.random.default_rng([seed, 3])
    n = len(res.t)
    Y = np.array([plant.output(x, u, d) for x, u, d in zip(res.x, res.u, res.d)])
    cols = {"case": np.zeros(n, dtype=np.int64), "t": res.t}
    for name in D.TEMPERATURES:
        cols[name] = Y[:, plant.output_names.index(name)] + r.noise_T * rng.standard_normal(n)
    tau = plant.p[[s.name for s in plant.params].index("tau_tc")]
    cols["T_cw_in"] = M._lag(res.d[:, 2], tau) + r.noise_T * rng.standard_normal(n)
    for name in D.FLOWS:
        cols[name] = Y[:, plant.output_names.index(name)] * (1 + r.noise_flow * rng.standard_normal(n))
    for j, name in enumerate(D.INPUTS):
        cols[name] = res.u[:, j]
    cols["N"], cols["L"] = res.d[:, 0], res.d[:, 1]
    for j, name in ((3, "W_cw_c"), (4, "W_cw_o")):
        cols[name] = res.d[:, j] * (1 + r.noise_flow * rng.standard_normal(n))
    for names, step in (([*D.TEMPERATURES, "T_cw_in"], M.RESOLUTION_K), ([*D.FLOWS, "W_cw_c", "W_cw_o"], M.RESOLUTION_FLOW),
                        (["gamma_c", "gamma_o"], M.RESOLUTION_GAMMA)):
        for name in names:
            cols[name] = np.round(cols[name] / step) * step
    return pd.DataFrame(cols)


def metrics(ds: Dataset) -> dict:
    p = ds.provenance
    return {"engine_change": p["engine_change"], "duration_s": float(ds.table["t"].max()), "samples": int(len(ds.table)),
            "heat_coefficients_true": {k: p["plant_params"][k]["value"] for k in HEAT_COEFFICIENTS}}


def document(ds: Dataset):
    """The dataset's report: what was run, and its traces."""
    from tmscal.document import Document, LineFigure, Panel, Series, Table

    p = ds.provenance
    tb = ds.table
    doc = Document(f"datasets make dyno --engine-change {p['engine_change']:g}: {ds.name}")
    s = doc.section("Closed-loop logs of a changed engine",
                    f"Heat-rejection coefficients {', '.join(HEAT_COEFFICIENTS)} scaled by {p['engine_change']:g} (a0 kept); "
                    f"controller: {p['controller']} of {p['calibration']}; speeds {p['excitation']['speeds_rpm']} rpm held in "
                    f"turn, loads stepped every {p['excitation']['load_hold_s']} s over {p['excitation']['load_range_Nm']} N·m.")
    t = tb["t"].to_numpy()
    s.figures.append(LineFigure("Logs", "t [s]", [
        Panel("temperature [°C]", [Series(c, t, tb[c].to_numpy()) for c in ("T_eng_out_c", "T_eng_in_c", "T_eng_out_o", "T_eng_in_o")]),
        Panel("speed / 1000 [rpm], load / 100 [N·m]", [Series("N / 1000", t, tb["N"].to_numpy() / 1000, "step"),
                                                        Series("L / 100", t, tb["L"].to_numpy() / 100, "step")]),
        Panel("commands", [Series(c, t, tb[c].to_numpy(), "step") for c in ("gamma_c", "gamma_o")]
              + [Series(f"{c} / 4.5", t, tb[c].to_numpy() / 4.5, "step") for c in ("Q_ht_c", "Q_ht_o")]),
    ]))
    s.tables.append(Table("True coefficients", ["coefficient", "value"],
                          [[k, p["plant_params"][k]["value"]] for k in HEAT_COEFFICIENTS]))
    return doc
