"""The report of ``tmscal datasets make bev``: traces per configuration, the flow split, the heat balance."""

from __future__ import annotations

import numpy as np

from tmscal.data.dataset import Dataset
from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.plants import bev
from tmscal.plants.excitation import BY_NAME

BALANCE_TOLERANCE_PCT = 1.0
"""A case's heat balance must close to within this share of the heat generated."""
TRACE_EVERY_S = 5
"""Report traces show every 5th sample."""
PANELS = (
    ("battery circuit (degC)", ["T_1", "T_2", "T_3"]),
    ("electric-drive circuit (degC)", ["T_4", "T_5", "T_6", "T_7", "T_8"]),
    ("flows (l/min)", ["m_1", "m_4", "m_6", "m_7", "m_8"]),
    ("valves (1)", ["V1", "V2", "V3"]),
    ("pumps (rpm)", ["P_ED", "P_Bat"]),
    ("v (km/h), P_trac (kW)", ["v", "P_trac"]),
)


def balance_ok(ds: Dataset) -> bool:
    """Whether every case's heat balance closes to within :data:`BALANCE_TOLERANCE_PCT`."""
    return all(c["heat_balance"]["residual_pct"] <= BALANCE_TOLERANCE_PCT for c in ds.cases)


def metrics(ds: Dataset) -> dict:
    """The run's ``summary.json`` metrics."""
    res = [c["heat_balance"]["residual_pct"] for c in ds.cases]
    m1, m2, m3 = (ds.table[k].to_numpy() for k in ("m_1", "m_2", "m_3"))
    return {
        "n_cases": ds.n_cases,
        "n_samples": int(len(ds.table)),
        "n_channels": len(ds.channels),
        "heat_balance_max_residual_pct": max(res),
        "heat_balance_ok": balance_ok(ds),
        "split_max_abs_error_l_min": max(c["split_max_abs_error"] for c in ds.cases),
        "split_ratio_logged": float(np.median(m2 / (m2 + m3))),
        "split_closure_logged_rms_pct": float(100 * np.sqrt(np.mean(((m1 - m2 - m3) / m1) ** 2))),
        "configurations": {k: sum(c["configuration"] == k for c in ds.cases) for k in BY_NAME},
    }


def _trace(ds: Dataset, case: int) -> LineFigure:
    cols = [c for _, names in PANELS for c in names]
    frame = ds.table.iloc[ds.case_slices()[case]][["t", *cols]].iloc[::TRACE_EVERY_S]
    t = frame["t"].to_numpy()
    panels = [Panel(label, [Series(n, t, frame[n].to_numpy(), "step" if n in bev.ACTUATORS else "line") for n in names])
              for label, names in PANELS]
    return LineFigure(f"{ds.cases[case]['label']} (T_amb {ds.cases[case]['T_amb']:g} degC)", "t (s)", panels)


def _split_table(ds: Dataset) -> Table:
    rows = []
    for name in BY_NAME:
        idx = [i for i, c in enumerate(ds.cases) if c["configuration"] == name]
        if not idx:
            continue
        rows_ = np.concatenate([np.arange(ds.case_slices()[i].start, ds.case_slices()[i].stop) for i in idx])
        m1, m2, m3 = (ds.table[k].to_numpy()[rows_] for k in ("m_1", "m_2", "m_3"))
        rows.append([
            name, len(idx), max(ds.cases[i]["split_max_abs_error"] for i in idx),
            float(np.median(m2 / m1)), float(np.median(m2 / (m2 + m3))),
            float(100 * np.sqrt(np.mean(((m1 - m2 - m3) / m1) ** 2))),
        ])
    return Table(
        "flow split m_1 = m_2 + m_3, m_2 = 0.48 m_1",
        ["configuration", "cases", "max error, noise-free (l/min)", "median m_2/m_1, logged",
         "median m_2/(m_2+m_3), logged", "rms (m_1 − m_2 − m_3)/m_1, logged (%)"],
        rows,
        note="Noise-free: the plant's own flows (exact to rounding). Logged: with 1 % flow-meter noise "
        "on each meter, the closure holds to the noise (about 1.4 % rms for three meters).",
    )


def _balance_table(ds: Dataset) -> Table:
    rows = []
    for c in ds.cases:
        b = c["heat_balance"]
        rows.append([c["label"], b["gen_kJ"], b["rad_kJ"], b["chil_kJ"], b["amb_kJ"], b["stored_kJ"], b["residual_kJ"],
                     b["residual_pct"], "yes" if b["residual_pct"] <= BALANCE_TOLERANCE_PCT else "NO"])
    return Table(
        "heat balance per case (kJ over the case)",
        ["case", "generated", "radiator", "chiller", "housings", "stored", "residual", "residual (% of generated)",
         f"closes within {BALANCE_TOLERANCE_PCT:g} %"],
        rows,
        note="Generated: battery Joule heat, motor, inverter and charger losses. Out: radiator, chiller, "
        "housings to ambient. Stored: change of the heat in every thermal mass and coolant node. Integrated "
        "with the plant by the same RK4 steps; the residual is the integrator's error.",
    )


def document(ds: Dataset, *, traces_per_configuration: int = 2) -> Document:
    """The report :class:`~tmscal.document.Document` of a BEV dataset made by :func:`tmscal.plants.make.make_bev`."""
    prov = ds.provenance
    doc = Document(f"datasets make bev: {ds.name}")
    s = doc.section(
        "Dataset",
        f"{ds.n_cases} cases of {prov['duration_s']} s at 1 s, ambients {', '.join(f'{a:g}' for a in prov['ambients_degC'])} "
        f"degC, seed {prov['seed']}, plant parameters perturbed by ±{100 * prov['perturb']:g} %.",
        "Integrator: fixed-step RK4 with "
        f"{prov['integrator']['substeps']} sub-steps per sample. The fastest modes are the pump and valve lags "
        f"(largest |λ| = {prov['integrator']['fastest_eigenvalue_per_s']:.3g} 1/s at full pump speed), the slowest "
        "the battery pack (about 20 minutes); the hydraulics are algebraic, so the plant is only mildly stiff and "
        "RK4 is stable with margin and accurate to about 1e-5 K against CVODES.",
        f"Sensors: thermocouple noise σ = {prov['realism']['noise_T']:g} K, flow-meter noise "
        f"{100 * prov['realism']['noise_flow']:g} % of reading, ripple {prov['realism']['jitter_T']:g} K on "
        f"temperatures and {100 * prov['realism']['jitter_flow']:g} % on flows.",
    )
    s.code.append(prov["command_line"])
    for name, cfg in BY_NAME.items():
        idx = [i for i, c in enumerate(ds.cases) if c["configuration"] == name]
        if not idx:
            continue
        sec = doc.section(f"Configuration {name}", cfg.description, f"{len(idx)} cases.")
        sec.tables.append(Table(f"actuator ranges of {name}", ["actuator", "low", "high"],
                                [[a, lo, hi] for a, (lo, hi) in cfg.ranges.items()]))
        by_climate: dict[str, int] = {}
        for i in idx:
            by_climate.setdefault(ds.cases[i]["climate"], i)
        shown = list(by_climate.values())[:traces_per_configuration]
        shown += [i for i in idx if i not in shown][: traces_per_configuration - len(shown)]
        sec.figures.extend(_trace(ds, i) for i in shown)
    doc.section("Flow split").tables.append(_split_table(ds))
    worst = max(c["heat_balance"]["residual_pct"] for c in ds.cases)
    doc.section(
        "Heat balance",
        f"Heat generated = heat out through radiator, chiller and housings + heat stored, per case; the worst case "
        f"closes to {worst:.2g} % (tolerance {BALANCE_TOLERANCE_PCT:g} %).",
    ).tables.append(_balance_table(ds))
    return doc
