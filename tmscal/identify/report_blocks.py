"""Report blocks every identify kind shares: the headline, errors by set and channel, divergence
bounds, test trajectories (states, outputs and the inputs under them, on the recording's own time
axis), the settings read from the data, evaluation datasets and comparisons."""

from __future__ import annotations

import numpy as np

from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.identify import evaluate as E
from tmscal.identify.summary import BASELINES, set_summary

ALL_PIECES_UP_TO = 4
"""Every test piece is plotted when there are at most this many, else the best and the worst."""

TRAJECTORY_CHANNELS = 4
"""States plotted per trajectory figure (then up to two outputs and four inputs or disturbances)."""


def headline(doc: Document, description: tuple, test: E.SetErrors, units: dict, baselines: dict) -> None:
    """The first section: what the model is and its size (``description``: the kind's
    ``(what, size, notes)``), its free-run error per channel on test against the best simple
    baseline, and where the verdict is (the status, acceptance and warnings at the top)."""
    what, size, notes = description
    s = doc.section("Headline", what, size, *notes,
                    "Pass or fail: the status and acceptance at the top of the page; every warning is listed there.")
    rows = []
    for c in test.channels:
        base = baselines.get(c, {})
        best = min(base, key=base.get) if base else None
        rmse = test.rmse[c]
        ratio = rmse / base[best] if best and base[best] > 0 and np.isfinite(rmse) else None
        rows.append([c, units[c], rmse, test.nrmse[c], test.smape[c], best, base.get(best), ratio,
                     "better" if ratio is not None and ratio < 1 else ("worse" if ratio is not None else "—")])
    s.tables.append(Table(
        "Free-run error on test, per channel, against the best simple baseline",
        ["channel", "unit", "RMSE", "NRMSE", "SMAPE %", "best baseline", "its RMSE", "model / baseline", "model is"], rows,
        note=f"{test.n_diverged} of {len(test.names)} test pieces diverged. Baselines: {', '.join(BASELINES)} "
             "(hold the first measured value; the mean of the data fitted on; a static least-squares fit on the "
             "inputs and disturbances). NRMSE is the RMSE over the measured range; SMAPE only for a channel that keeps "
             "its sign (temperatures in K).",
    ))


def ladder(doc: Document, rows: list, states: list, units: dict) -> None:
    """The ladder of structures: each rung's overrides, status, size and validation errors."""
    s = doc.section("Ladder of structures", "Each structure is this recipe with the overrides shown, fitted and selected "
                    "on validation; of those with the fewest divergences, the smallest within 5 % of the least validation "
                    "score (▶) is fitted again and tested.")
    out = []
    for r in rows:
        vr = r.get("validation_sim_rmse", {})
        out.append([("▶ " if r.get("selected") else "") + r["name"], "; ".join(f"{k}={v}" for k, v in r["set"].items()),
                    r["status"] if r["status"] == "fitted" else f"{r['status']}: {r.get('message', '')}",
                    r.get("n_active_terms"), r.get("stage"), r.get("n_diverged_validation"), r.get("validation_score"),
                    *[vr.get(c) for c in states]])
    s.tables.append(Table("Structures tried (validation)", ["structure", "overrides", "status", "terms", "stage",
                                                            "diverged", "score", *[f"{c} RMSE [{units[c]}]" for c in states]], out,
                          note="score: the mean over states of the pooled validation RMSE over the state's training spread."))


def sets(doc: Document, sets_: dict, units: dict, notes=()) -> None:
    """Free-run errors by set (pieces, divergences, every channel's RMSE in its unit and NRMSE)."""
    s = doc.section("Free run by set", *notes)
    chans = next(iter(sets_.values())).channels
    rows = []
    for name, err in sets_.items():
        ss = set_summary(err, units)
        rows.append([name, ss["n_cases"], ss["n_diverged"], *[err.rmse[c] for c in chans], ss["mean_sim_nrmse"]])
    s.tables.append(Table("Free run by set", ["set", "pieces", "diverged", *[f"{c} RMSE [{units[c]}]" for c in chans],
                                              "mean NRMSE"], rows))
    rows = []
    for c in chans:
        row = [c, units[c]]
        for st in sets_:
            e = sets_[st]
            row += [e.rmse[c], e.nrmse[c], e.smape[c]]
        rows.append(row)
    cols = ["channel", "unit"] + [f"{st} {m}" for st in sets_ for m in ("RMSE", "NRMSE", "SMAPE %")]
    s.tables.append(Table("Free-run errors per channel", cols, rows,
                          note="SMAPE is left out (—) for a channel whose measurements change sign."))
    for name, err in sets_.items():
        for piece, why in list(err.messages.items())[:5]:
            s.text.append(f"Diverged on {name} piece {piece}: {why}")


def bounds(doc: Document, bounds_: dict, units: dict, margin: float, initial: str) -> None:
    """The divergence bounds of every state and output, and the rule they follow."""
    s = doc.section(
        "Divergence bounds",
        f"A free run diverges when a state or output becomes non-finite or leaves [min − {margin:g}·span, max + "
        f"{margin:g}·span] of the data the model was fitted on (span = max − min), widened to hold the measurements "
        "of the piece it is judged on by the same margin, and never beyond the unit's physical limits (a temperature "
        f"stays above −273.15 °C). A diverged run counts against the model and is left out of the error pools. Every "
        f"free run starts from the piece's first {initial} sample.",
    )
    rows = []
    for c, b in bounds_.items():
        lo, hi = E.physical_limits(units[c])
        rows.append([c, units[c], b.data_min, b.data_max, b.lower, b.upper,
                     "none" if not (np.isfinite(lo) or np.isfinite(hi)) else f"[{lo:g}, {hi:g}]"])
    s.tables.append(Table("Bounds per channel", ["channel", "unit", "fitted min", "fitted max", "lower bound", "upper bound",
                                                 "physical limits"], rows))


def settings_from_data(doc: Document, auto: dict, scales) -> None:
    """What the recipe left ``"auto"`` and what it became, with the scales read from the data."""
    if scales is None:
        return
    s = doc.section(
        "Scales of the data",
        f"Sample step {scales.dt:g} s; training pieces of {scales.n_min}–{scales.n_max} samples ({scales.n_total} in "
        f"all); time constants {', '.join(f'{t:.4g}' for t in scales.tau) or 'none found'} s ({scales.how}).",
    )
    if auto:
        s.tables.append(Table("Settings read from the data", ["recipe key", "value"],
                              [[k, ", ".join(map(str, v)) if isinstance(v, list) else v] for k, v in auto.items()]))
    else:
        s.text.append("The recipe sets every time and sample count itself (nothing is \"auto\").")


def _time_axis(pieces: list) -> tuple[float, str]:
    span = max((p.t_start + p.t[-1] for p in pieces), default=0.0)
    return (3600.0, "t [h]") if span > 7200 else (1.0, "t [s]")


def trajectories(doc: Document, models: dict, attribute, pieces: list, err: E.SetErrors, judge: E.Judge, units: dict) -> None:
    """Test free runs against the raw measurements, inputs and disturbances under them, each on
    its recording's own time axis: every piece when there are few, else the best and the worst."""
    roles = judge.roles
    k = len(roles.states)
    mean = err.case_rmse[:, :k].mean(axis=1) if len(err.names) else np.array([])  # NaN where diverged
    ok = np.where(np.isfinite(mean))[0]
    few = len(pieces) <= ALL_PIECES_UP_TO
    s = doc.section("Test trajectories", "Free run (dashed) against the raw measurement, inputs and disturbances below, "
                    + ("for every test piece." if few else "for the test pieces with the lowest and highest mean state RMSE."))
    if few:
        picks = [(f"{p.name}", i) for i, p in enumerate(pieces)]
    elif len(ok):
        picks = [("best", ok[np.argmin(mean[ok])]), ("worst", ok[np.argmax(mean[ok])])]
    else:
        picks = []
    if not len(ok):
        s.text.append("Every test piece diverged.")
    scale, xlabel = _time_axis(pieces)
    for label, i in picks:
        p = pieces[i]
        t = (p.t_start + p.t) / scale
        run = E.free_run(E.model_for(models, attribute, p), p, judge)
        panels = []
        for j, name in enumerate(roles.states[:TRAJECTORY_CHANNELS]):
            ser = [Series("measured", t, p.x_raw[:, j])]
            if run.ok:
                ser.append(Series("free run", t, run.x[:, j], "dashed"))
            panels.append(Panel(f"{name} [{units[name]}]", ser))
        for j, name in enumerate(roles.outputs[:2]):
            ser = [Series("measured", t, p.y_raw[:, j])]
            if run.ok:
                ser.append(Series("model", t, run.y[:, j], "dashed"))
            panels.append(Panel(f"{name} [{units[name]}]", ser))
        cmds = p.u if p.u_cmd is None else p.u_cmd
        drivers = [(n, cmds[:, j], "step") for j, n in enumerate(roles.inputs)] + [(n, p.d[:, j], "line") for j, n in enumerate(roles.disturbances)]
        for name, v, style in drivers[:4]:
            panels.append(Panel(f"{name} [{units[name]}]", [Series(name, t, v, style)]))
        title = f"{label}: {p.name}" if not few else p.name
        status = f"mean state RMSE {mean[i]:.3g}" if np.isfinite(mean[i]) else f"diverged: {run.message}"
        s.figures.append(LineFigure(f"{title} ({status})", xlabel, panels))


def extrapolation(doc: Document, results: dict, units: dict) -> None:
    """The final model free-run on every case of other datasets."""
    if not results:
        return
    s = doc.section("Outside the fitted conditions", "The final model free-run on every case of datasets it was not fitted on.")
    chans = next(iter(results.values())).channels
    rows = []
    for name, err in results.items():
        ss = set_summary(err, units)
        rows.append([name, ss["n_cases"], ss["n_diverged"], *[err.rmse[c] for c in chans], ss["mean_sim_nrmse"]])
    s.tables.append(Table("Evaluation datasets", ["dataset", "cases", "diverged", *[f"{c} RMSE [{units[c]}]" for c in chans],
                                                  "mean NRMSE"], rows))


def comparison(doc: Document, this: dict, rows: list, channels: list, units: dict) -> None:
    """Variants of the recipe fitted on the same split, beside this recipe."""
    if not rows:
        return
    s = doc.section("Model comparison", "Each variant is this recipe with the overrides shown, fitted and selected on the same split.")
    out = [["this recipe", "", "ok", this.get("n_active_terms"), this.get("n_diverged_validation"), this.get("n_diverged_test"),
            *[this["test_sim_rmse"].get(c) for c in channels], this.get("mean_test_sim_nrmse")]]
    for r in rows:
        if r.get("status") == "failed":
            out.append([r["name"], _overrides(r["set"]), f"failed: {r.get('message', '')}", None, None, None,
                        *[None for _ in channels], None])
            continue
        out.append([r["name"], _overrides(r["set"]), r.get("status", "ok"), r.get("n_active_terms"), r.get("n_diverged_validation"),
                    r.get("n_diverged_test"), *[r["test_sim_rmse"].get(c) for c in channels], r.get("mean_test_sim_nrmse")])
    s.tables.append(Table("Variants", ["variant", "overrides", "status", "terms", "validation diverged", "test diverged",
                                       *[f"test {c} RMSE [{units[c]}]" for c in channels], "test mean NRMSE"], out))


def _overrides(sets_: dict) -> str:
    return "; ".join(f"{k}={v}" for k, v in sets_.items())
