"""Reports of ``tmscal datasets make hetv`` and ``hetv-bench``: the reference cycle (Figs. S6–S8/S10), runs, balances, the campaign.

The reference-cycle section simulates the dataset's plant over the shipped cycle at 25 and
45 degC with full fans and pumps (what the cycle demands of the cooling before any control):
Fig. S6 (speed, grade, terrain by state), Fig. S7 (engine and motor speeds and torques) and
Figs. S8 / S10 (heat rejected to coolant by each part).
"""

from __future__ import annotations

import numpy as np

from tmscal.data.dataset import Dataset
from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.models.simulate import simulate
from tmscal.plants import hetv
from tmscal.plants import hetv_bench as HB
from tmscal.plants import hetv_make as HM
from tmscal.plants.cycles import load_cycle_table
from tmscal.plants.hetv_cycle import STATES, state_durations

EVERY_S = 5
REFERENCE_AMBIENTS = (25.0, 45.0)
PANELS = (
    ("HT circuit (degC)", ["T_blk", "T_ic1", "T_high_in", "T_high_out"]),
    ("LT circuit (degC)", ["T_ic2", "T_mL", "T_gen", "T_low_in", "T_low_out"]),
    ("commands (r/min)", ["fan", "pump_ht", "pump_lt"]),
    ("heat to coolant (kW)", ["Q_high", "Q_low"]),
    ("speed (km/h), engine torque / 10 (N·m)", ["v", "T_eng_10"]),
)


def balance_ok(ds: Dataset) -> bool:
    return all(c["heat_balance"]["residual_pct"] <= HM.BALANCE_TOLERANCE_PCT for c in ds.cases)


def metrics(ds: Dataset) -> dict:
    res = [c["heat_balance"]["residual_pct"] for c in ds.cases]
    return {
        "n_cases": ds.n_cases, "n_samples": int(len(ds.table)), "n_channels": len(ds.channels),
        "heat_balance_max_residual_pct": max(res), "heat_balance_ok": balance_ok(ds),
        "max_T_high_in_C": max(c["max_T_high_in"] for c in ds.cases),
        "max_T_low_out_C": max(c["max_T_low_out"] for c in ds.cases),
        "ambients_degC": sorted({c["T_amb"] for c in ds.cases}),
    }


def reference_runs(plant: dict, vehicle: dict, ambients=REFERENCE_AMBIENTS) -> dict:
    """The shipped cycle through the powertrain and the plant (full fans and pumps) at each ambient."""
    c = load_cycle_table("hetv_tracked")
    out = {"cycle": c}
    model = hetv.hetv_model(plant)
    u = np.tile([hetv.N_FAN_MAX, hetv.N_PUMP_MAX, hetv.N_PUMP_MAX], (c.t.size, 1))
    for T_amb in ambients:
        d, loads = HM.cycle_disturbances(c.columns, plant, vehicle, T_amb)
        res = simulate(model, c.t, hetv.initial_state(model, T_amb, u[0]), u, d, method="rk4", substeps=hetv.SUBSTEPS)
        out[T_amb] = {"loads": loads, "y": dict(zip(model.output_names, res.y.T)), "status": res.status, "t": res.t}
    return out


def _decimate(t, *arrays):
    return (t[::EVERY_S], *(a[::EVERY_S] for a in arrays))


def reference_section(doc: Document, runs: dict) -> None:
    c = runs["cycle"]
    t = c.t
    s = doc.section(
        "The reference drive cycle (Figs. S6–S8, S10)",
        "The shipped cycle `hetv_tracked` (2800 s, made by `python -m tmscal.plants.hetv_cycle` from its seed), "
        "through the powertrain and this dataset's plant with fans and pumps at full speed, from a warm vehicle "
        "(HT 85 °C, LT 50 °C). Driving states in Fig. S6 by index: " + ", ".join(f"{i} {k}" for i, k in enumerate(STATES)) + ".",
    )
    dur = state_durations(c["state"])
    s.tables.append(Table("Table S6: time per driving state", ["state", *STATES, "total"],
                          [["s", *[dur[k] for k in STATES], sum(dur.values())],
                           ["%", *[round(100 * dur[k] / len(t), 1) for k in STATES], 100.0]]))
    code = np.array([STATES.index(x) for x in c["state"]], dtype=float)
    tt, v, g, f, st, cd = _decimate(t, c["v_kmh"], c["grade_pct"], 100 * c["f_terrain"], 100 * c["steer"], code)
    s.figures.append(LineFigure("Fig. S6: the typical driving cycle", "t (s)", [
        Panel("speed (km/h)", [Series("v", tt, v)]),
        Panel("grade, terrain resistance, steering (%)", [Series("grade", tt, g), Series("f_terrain × 100", tt, f),
                                                          Series("steer × 100", tt, st)]),
        Panel("driving state (index)", [Series("state", tt, cd, "step")]),
    ]))
    L = runs[REFERENCE_AMBIENTS[0]]["loads"]
    tt, ne, te, nl, nr, tl, tr = _decimate(t, L["n_eng"], L["T_eng"], L["n_mL"], L["n_mR"], L["T_mL"], L["T_mR"])
    s.figures.append(LineFigure("Fig. S7: engine (a) and motors (b) under the cycle", "t (s)", [
        Panel("engine speed (r/min)", [Series("n_eng", tt, ne)]),
        Panel("engine torque (N·m)", [Series("T_eng", tt, te)]),
        Panel("motor speed (r/min)", [Series("left", tt, nl), Series("right", tt, nr, "dashed")]),
        Panel("motor torque (N·m)", [Series("left", tt, tl), Series("right", tt, tr, "dashed")]),
    ]))
    rows = []
    for T_amb, fig in zip(REFERENCE_AMBIENTS, ("S8", "S10")):
        run = runs[T_amb]
        y, tt_ = run["y"], run["t"]
        parts = [*HB.OUTPUTS, "Q_mL", "Q_mR", "Q_gen", "Q_ctl"]
        L = run["loads"]
        series = {**{k: y[k] for k in HB.OUTPUTS}, **{k: L[k][: tt_.size] for k in parts[5:]}}
        total = sum(series.values())
        d = {k: a[::EVERY_S] for k, a in series.items()}
        s.figures.append(LineFigure(f"Fig. {fig}: heat rejected to coolant at {T_amb:g} °C", "t (s)", [
            Panel("engine-related (kW)", [Series(k, tt_[::EVERY_S], d[k]) for k in HB.OUTPUTS]),
            Panel("electric machines and controllers (kW)", [Series(k, tt_[::EVERY_S], d[k]) for k in parts[5:]]),
            Panel("total (kW)", [Series("total", tt_[::EVERY_S], total[::EVERY_S])]),
            Panel("radiator temperatures (degC)", [Series(k, tt_[::EVERY_S], y[k][::EVERY_S])
                                                    for k in ("T_high_in", "T_high_out", "T_low_in", "T_low_out")]),
        ]))
        rows.append([f"{T_amb:g}", run["status"], round(float(total.max()), 1), round(float(total.mean()), 1),
                     round(float(y["T_high_in"].max()), 1), round(float(y["T_low_out"].max()), 1),
                     round(float(np.mean(y["P_fan"] + y["P_pump_ht"] + y["P_pump_lt"])), 1)])
    s.tables.append(Table("The cycle at full cooling", ["ambient (°C)", "simulation", "peak heat (kW)", "mean heat (kW)",
                                                        "max T_high_in (°C)", "max T_low_out (°C)", "mean fan + pump power (kW)"], rows))


def component_maps(plant: dict) -> list[LineFigure]:
    """Fig. S2(b)–(f) of this plant: radiator heat against coolant and air flow, fan and pump curves
    with the systems they work against (each curve at 40, 60, 80, 100 % speed)."""
    from tmscal.plants import components as C
    from tmscal.plants import coolant

    P = {**hetv.nominal_params(), **plant}
    rho = coolant.density(80.0)
    cp = coolant.heat_capacity(80.0)
    speeds = (0.4, 0.6, 0.8, 1.0)
    air = np.linspace(2.0, 30.0, 40)
    rad = []
    for side, V0, T_in in (("ht", 500.0, 105.0), ("lt", 400.0, 70.0)):
        for share in (0.5, 1.0):
            V = share * V0
            q = [float(C.radiator(rho * V / 60000.0 * cp, m * hetv.C_AIR,
                                  C.film_UA(V, m, P[f"hA_c_{side}"], P[f"V_c0_{side}"], P["n_cool"], P[f"hA_a_{side}"],
                                            P["m_a0"], P["n_air"]), T_in, 45.0)[0]) / 1000.0 for m in air]
            rad.append(Series(f"{side.upper()} at {V:g} l/min, {T_in:g} °C in, air 45 °C", air, np.array(q)))
    fan = []
    for s in speeds:  # each curve down to zero pressure rise
        Vf = np.linspace(0.0, s * np.sqrt(P["dpf0"] / P["af2"]), 40)
        fan.append(Series(f"fan {int(100 * s)} %", Vf, P["dpf0"] * s**2 - P["af2"] * Vf**2))
    Vf = np.linspace(0.0, np.sqrt(P["dpf0"] / P["af2"]), 40)
    fan.append(Series("cores and grilles (per fan)", Vf, 4 * P["R_air"] * Vf**2, "dashed"))
    pumps = {}
    for side, R in (("ht", _loop_R(P, "ht")), ("lt", _loop_R(P, "lt"))):
        a0, a1, a2 = P[f"dp0_{side}"], P[f"a1_{side}"], P[f"a2_{side}"]
        top = (a1 + np.sqrt(a1**2 + 4 * a2 * a0)) / (2 * a2)  # the full-speed curve's zero-head flow
        curves = []
        for s in speeds:
            Q = np.linspace(0.0, s * top, 40)
            curves.append(Series(f"{int(100 * s)} %", Q, a0 * s**2 + a1 * s * Q - a2 * Q**2))
        Q = np.linspace(0.0, top, 40)
        pumps[side] = curves + [Series("circuit", Q, R * Q**2, "dashed")]
    return [LineFigure("Fig. S2(b), (c): radiator heat dissipation", "air flow (kg/s)", [Panel("heat (kW)", rad)]),
            LineFigure("Fig. S2(d): fan curves and the air path", "air flow per fan (m³/s)", [Panel("pressure rise (Pa)", fan)]),
            LineFigure("Fig. S2(e), (f): pump curves and the circuits", "coolant flow (l/min)",
                       [Panel("HT pump head (kPa)", pumps["ht"]), Panel("LT pump head (kPa)", pumps["lt"])])]


def _loop_R(P: dict, side: str) -> float:
    from tmscal.plants import components as C

    if side == "ht":
        R_par, _ = C.parallel(P["R_blk"], P["R_ic1"], P["R_ici"])
        return float(R_par + P["R_ht_series"])
    R_par, _ = C.parallel(P["R_mot"], P["R_mot"], P["R_gen"], P["R_ctl"])
    return float(R_par + P["R_ic2"] + P["R_lt_series"])


def _trace(ds: Dataset, case: int) -> LineFigure:
    frame = ds.table.iloc[ds.case_slices()[case]].iloc[::EVERY_S]
    t = frame["t"].to_numpy()
    get = lambda n: frame["T_eng"].to_numpy() / 10 if n == "T_eng_10" else frame[n].to_numpy()  # noqa: E731
    panels = [Panel(label, [Series(n, t, get(n), "step" if n in hetv.ACTUATORS else "line") for n in names])
              for label, names in PANELS]
    c = ds.cases[case]
    return LineFigure(f"{c['label']} (T_amb {c['T_amb']:g} °C)", "t (s)", panels)


def document(ds: Dataset) -> Document:
    """The report of an excitation dataset."""
    m = metrics(ds)
    doc = Document(f"Dataset {ds.name}: HETV TMS excitation runs")
    doc.section(
        "Summary",
        f"{ds.n_cases} open-loop runs of {ds.cases[0]['duration_s'] + 1:g} s at {', '.join(f'{a:g}' for a in m['ambients_degC'])} °C: "
        "random training segments of driving, each actuator holding random speeds for 30–300 s. "
        f"Heat balance closes to {m['heat_balance_max_residual_pct']:.2g} % at worst "
        f"({'ok' if m['heat_balance_ok'] else 'FAILED'}, tolerance {HM.BALANCE_TOLERANCE_PCT:g} %).",
        f"Made by `{ds.provenance['command_line']}`.",
    )
    doc.section("Signals").tables.append(Table(
        "Channels of the dataset", ["channel", "unit", "role", "meaning"],
        [[c.name, c.unit, c.role, hetv.DESCRIPTIONS.get(c.name, "")] for c in ds.channels]))
    plant = {k: v["value"] for k, v in ds.provenance["plant_params"].items()}
    reference_section(doc, reference_runs(plant, ds.provenance["vehicle_params"]))
    doc.section("Component maps", "The radiators' heat dissipation against air flow (at half and full coolant flow), the fan "
                "curves against the air path's resistance (their crossing is the operating air flow at zero vehicle speed) and "
                "the pump curves against each circuit's resistance, fitted to its pressure-drop tables."
                ).figures.extend(component_maps(plant))
    s = doc.section("Runs", "A few runs (every 5th sample).")
    for i in range(min(ds.n_cases, 4)):
        s.figures.append(_trace(ds, i))
    rows = [[c["label"], c["T_amb"], round(c["max_T_high_in"], 1), round(c["max_T_low_out"], 1),
             round(c["mean_P_ice_kW"], 1), round(c["heat_balance"]["gen_kJ"] / 1e3, 1),
             f"{c['heat_balance']['residual_pct']:.2e}"] for c in ds.cases]
    s.tables.append(Table("Runs and their heat balances", ["run", "T_amb (°C)", "max T_high_in (°C)", "max T_low_out (°C)",
                                                           "mean engine power (kW)", "heat generated (MJ)", "balance residual (%)"], rows))
    return doc


# --- bench campaigns ---------------------------------------------------------------------------
def bench_metrics(ds: Dataset) -> dict:
    Q = ds.table[HB.OUTPUTS].to_numpy()
    return {"n_points": ds.n_cases, "outputs": {k: {"min_kW": float(Q[:, j].min()), "max_kW": float(Q[:, j].max()),
                                                    "noise_sigma_kW": ds.provenance["noise_sigma_kW"][k]}
                                                for j, k in enumerate(HB.OUTPUTS)}}


def bench_document(ds: Dataset) -> Document:
    doc = Document(f"Dataset {ds.name}: HETV engine bench campaign")
    prov = ds.provenance
    doc.section(
        "Summary",
        f"{ds.n_cases} steady points of the engine's heat-rejection map (the seed's Table S2), one case each "
        f"(dataset layout `points`: one sample at t = 0, no sampling step). {prov['design']}; noise σ = "
        f"{100 * prov['noise_share_of_range']:g} % of each output's range.",
        f"Made by `{prov['command_line']}`.",
    )
    E = ds.table[HB.INPUTS].to_numpy()
    Q = ds.table[HB.OUTPUTS].to_numpy()
    s = doc.section("Inputs", "The campaign's ranges and coverage.")
    s.tables.append(Table("Inputs", ["input", "unit", "min", "max", "description"],
                          [[k, u, round(float(E[:, j].min()), 2), round(float(E[:, j].max()), 2), HB.DESCRIPTIONS[k]]
                           for j, (k, u) in enumerate(zip(HB.INPUTS, HB.INPUT_UNITS))]))
    s.figures.append(LineFigure("Operating points", "engine speed (r/min)", [
        Panel("engine torque (N·m)", [Series("points", E[:, 1], E[:, 0], "scatter")])]))
    s = doc.section("Outputs", "Heat rejected to coolant (measured, with noise) against brake power.")
    s.tables.append(Table("Outputs", ["output", "min (kW)", "max (kW)", "noise σ (kW)", "description"],
                          [[k, round(float(Q[:, j].min()), 2), round(float(Q[:, j].max()), 2),
                            round(prov["noise_sigma_kW"][k], 3), HB.DESCRIPTIONS[k]] for j, k in enumerate(HB.OUTPUTS)]))
    P = E[:, 0] * E[:, 1] / 9550.0
    s.figures.append(LineFigure("Heat rejection against brake power", "brake power (kW)",
                                [Panel(f"{k} (kW)", [Series(k, P, Q[:, j], "scatter")]) for j, k in enumerate(HB.OUTPUTS)]))
    return doc
