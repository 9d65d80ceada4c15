"""The report of ``tmscal datasets make dyno``: the campaigns, the steady holds, traces, the true parameters."""

from __future__ import annotations


from tmscal.data.dataset import Dataset
from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.plants import dyno as D

SETTLED_SHARE = 0.75
"""The dataset's check: at least this share of the steady holds must have settled."""
TRACE_EVERY_S = 5
PANELS = (
    ("engine outlet (degC)", ["T_eng_out_c", "T_eng_out_o"]),
    ("engine inlet (degC)", ["T_eng_in_c", "T_eng_in_o"]),
    ("exchanger / heater outlets (degC)", ["T_hex_c", "T_hex_o", "T_ht_c", "T_ht_o"]),
    ("cooling water (degC)", ["T_cw_in", "T_cw_out_c", "T_cw_out_o"]),
    ("bypass ratio γ (1)", ["gamma_c", "gamma_o"]),
    ("heater power (kW)", ["Q_ht_c", "Q_ht_o"]),
    ("speed (krpm), load (100 N·m)", ["N", "L"]),
)
_SCALE = {"N": 1e-3, "L": 1e-2}


def holds(ds: Dataset) -> list[tuple[int, int, dict]]:
    """``(case, hold index, hold)`` of every steady hold."""
    return [(i, k, h) for i, c in enumerate(ds.cases) if c["campaign"] == "steady" for k, h in enumerate(c["holds"])]


def settled_share(ds: Dataset) -> float:
    all_ = holds(ds)
    return sum(h["settled"] for _, _, h in all_) / max(1, len(all_))


def metrics(ds: Dataset) -> dict:
    """The run's ``summary.json`` metrics."""
    by = {}
    for c in ds.cases:
        by[c["campaign"]] = by.get(c["campaign"], 0) + 1
    all_ = holds(ds)
    temps = {k: [float(ds.table[k].min()), float(ds.table[k].max())] for k in [*D.TEMPERATURES, "T_cw_in"]}
    return {
        "n_cases": ds.n_cases,
        "n_samples": int(len(ds.table)),
        "n_channels": len(ds.channels),
        "cases_by_campaign": by,
        "n_steady_holds": len(all_),
        "n_steady_holds_settled": int(sum(h["settled"] for _, _, h in all_)),
        "steady_holds_settled_share": settled_share(ds),
        "steady_hold_max_rate_K_s": max((h["max_rate_K_s"] for _, _, h in all_), default=None),
        "heater_flows_kg_s": [c["W_ht_kg_s"] for c in ds.cases if c["campaign"] == "transient"],
        "temperature_range_degC": temps,
    }


def _trace(ds: Dataset, case: int) -> LineFigure:
    cols = [c for _, names in PANELS for c in names]
    frame = ds.table.iloc[ds.case_slices()[case]][["t", *cols]].iloc[::TRACE_EVERY_S]
    t = frame["t"].to_numpy()
    panels = [Panel(label, [Series(n, t, frame[n].to_numpy() * _SCALE.get(n, 1.0),
                                   "step" if n in (*D.INPUTS, "N", "L") else "line") for n in names])
              for label, names in PANELS]
    return LineFigure(ds.cases[case]["label"], "t (s)", panels)


def document(ds: Dataset) -> Document:
    """The report document of a dataset made by :func:`tmscal.plants.dyno_make.make_dyno`."""
    prov = ds.provenance
    eff = prov["effects"]
    doc = Document(f"datasets make dyno: {ds.name}")
    on = [k for k in ("pipes", "valve_lag", "thermocouple_lag") if eff[k]]
    s = doc.section(
        "Dataset",
        f"{ds.n_cases} cases, {len(ds.table)} samples at 1 s: the engine-dyno TMS of Vermillion, Sun and Butts "
        f"(coolant and oil loops, corrected model (1)-(13)), seed {prov['seed']}, parameters perturbed by "
        f"±{100 * prov['perturb']:g} %.",
        ("Rig effects on: " + ", ".join(on) + f" (pipes of {eff['pipe_nodes']} well-mixed volumes: heat loss to the "
         "room and transport delay)." if on else "Rig effects off (--ideal): the plant is exactly the grey-box model."),
        f"Sensors: thermocouple noise σ = {prov['realism']['noise_T']:g} K, flow meters "
        f"{100 * prov['realism']['noise_flow']:g} % of reading. Logged: what Fig. 1 measures, never the engine "
        "block, the heater coil or the heater/exchanger split of the flow.",
    )
    s.code.append(prov["command_line"])
    rows = [[c["label"], c["campaign"], c["duration_s"], c.get("N_rpm"), c.get("L_Nm"),
             ", ".join(f"{w:.3g}" for w in c["W_ht_kg_s"]) if "W_ht_kg_s" in c else None] for c in ds.cases]
    s.tables.append(Table("cases", ["case", "campaign", "duration (s)", "N (rpm)", "L (N·m)", "heater flows c, o (kg/s)"], rows,
                          note="steady: holds at fixed (N, L), settled by the rig's controller; transient: open loop at "
                               "constant speed and bypass ratios (constant heater flows), load and heater steps; "
                               "validation: open loop over speeds and loads, the bypass ratios set to the "
                               "plant's feedforward for changing targets and held, never fitted."))
    hs = holds(ds)
    share = settled_share(ds)
    sec = doc.section(
        "Steady holds",
        f"{sum(h['settled'] for _, _, h in hs)} of {len(hs)} holds settled (every slow plant state moving slower than "
        f"2e-3 K/s at the hold's end; the check needs {100 * SETTLED_SHARE:g} %): {100 * share:.0f} %.",
    )
    sec.tables.append(Table(
        "holds (setpoints are the plant's steady outlets for the drawn bypass ratios)",
        ["case", "hold", "T_sp c, o (degC)", "Q_ht c, o (kW)", "T_cw_in (degC)", "W_cw c, o (kg/s)", "γ c, o",
         "max rate (K/s)", "settled"],
        [[ds.cases[i]["label"], k, _pair(h["T_sp"]), _pair(h["Q_ht"]), h["T_cw_in"], _pair(h["W_cw"]), _pair(h["gamma_ff"]),
          h["max_rate_K_s"], "yes" if h["settled"] else "no"] for i, k, h in hs]))
    for campaign in ("steady", "transient", "validation"):
        idx = [i for i, c in enumerate(ds.cases) if c["campaign"] == campaign]
        if idx:
            doc.section(f"Traces: {campaign}").figures.extend(_trace(ds, i) for i in idx[:2])
    units = prov["plant_params"]
    ptab = [[k, v["value"], v["unit"], _describe(k)] for k, v in units.items()]
    doc.section("Plant parameters (true values)").tables.append(Table("parameters", ["name", "value", "unit", "meaning"], ptab))
    return doc


def _pair(v) -> str:
    return ", ".join(f"{x:.3g}" for x in v)


def _describe(name: str) -> str:
    return {**D.PARAMS, **D.EFFECT_PARAMS}.get(name, (None, None, ""))[2]
