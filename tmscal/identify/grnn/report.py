"""The report of a ``kind = "grnn"`` run: the headline against a linear baseline, Fig. S3(b), σ, evaluations, comparisons."""

from __future__ import annotations

import numpy as np

from tmscal.document import Document, LineFigure, Panel, Series, Table
from tmscal.identify.grnn.runner import GRNNFit, headline


def _r(v, n=4):
    return None if v is None or not np.isfinite(v) else round(float(v), n)


def document(res: GRNNFit) -> Document:
    est = res.model.estimator
    h = headline(res)
    ds = res.dataset
    doc = Document(f"GRNN: {res.recipe.name or 'recipe'} on {ds.name}")
    kernel = {"per_dimension": "one σ per input dimension", "one": "one σ for every input", "none": "σ as given"}[res.recipe.grnn.select]
    s = doc.section(
        "Headline",
        f"A GRNN (Nadaraya–Watson with a Gaussian kernel, seed eq. S15) from {len(res.inputs)} inputs "
        f"({', '.join(res.inputs)}) to {len(res.outputs)} outputs, {kernel}"
        f"{', per output' if res.recipe.grnn.per_output else ', one kernel for all outputs'}, chosen by leave-one-out on "
        f"the {est.centres_.shape[0]} train + validation points (in {h['select_s']:.2f} s), which are its centres.",
        f"On the {res.test.n} test points (never used to choose): R² {h['min_r2_test']:.4f} at worst over the outputs, "
        f"RMSE {h['max_rmse_test']:.3g} at worst; a linear least-squares map of the same inputs reaches R² "
        f"{min(res.linear.r2.values()):.4f} at worst.",
    )
    noise = ds.provenance.get("noise_sigma_kW", {})
    rows = []
    for k in res.outputs:
        rows.append([k, res.units[k], _r(res.test.r2[k]), _r(res.test.rmse[k], 3), _r(res.test.max_abs[k], 3),
                     _r(res.linear.r2[k]), _r(res.linear.rmse[k], 3),
                     _r(res.truth.rmse[k], 3) if res.truth is not None else None, _r(noise.get(k), 3) if k in noise else None,
                     _r(res.loo.r2[k])])
    s.tables.append(Table(
        "Test errors per output, against a linear map",
        ["output", "unit", "R² test", "RMSE test", "max |error| test", "linear R²", "linear RMSE", "RMSE vs the noise-free map",
         "noise σ", "R² leave-one-out"], rows,
        note="Test errors are against the measured (noisy) values, so the RMSE cannot fall below the noise σ; the "
             "error against the noise-free map (when the dataset's maker knows it) is the GRNN's own.",
    ))

    s = doc.section("Predicted against measured (Fig. S3(b))", "Test points; the line is prediction = measurement.")
    Y, P = res.test_measured, res.test_predicted
    panels = []
    for j, k in enumerate(res.outputs):
        lo, hi = float(min(Y[:, j].min(), P[:, j].min())), float(max(Y[:, j].max(), P[:, j].max()))
        panels.append(Panel(f"{k} predicted ({res.units[k]})", [
            Series(f"{k} (R² {res.test.r2[k]:.4f})", Y[:, j], P[:, j], "scatter"),
            Series("y = x", np.array([lo, hi]), np.array([lo, hi]), "dashed")]))
    s.figures.append(LineFigure("Fig. S3(b): GRNN on test points", "measured", panels))

    s = doc.section("σ found", "In standard deviations of each input (the inputs are standardised on the fitting points) "
                    "and in the inputs' own units. A wide σ means the data do not resolve that input's effect at this noise.")
    raw = est.sigma_raw()
    labels = res.outputs if est.sigma_.shape[0] > 1 else ["all outputs"]
    rows = [[lab, *[_r(v, 4) for v in row], *[_r(v, 4) for v in rrow]] for lab, row, rrow in zip(labels, est.sigma_, raw)]
    s.tables.append(Table("σ", ["for", *[f"{c} (std)" for c in res.inputs], *[f"{c} ({res.units[c]})" for c in res.inputs]], rows))
    for lab, info in zip(labels, est.selection_):
        start = (f"{info['loo_mse_one']:.4g} with the best single σ = {info['sigma_one']:.4g}" if info["sigma_one"] is not None
                 else f"{info['loo_mse_start']:.4g} at the start (the shared kernel's σ)")
        s.text.append(f"{lab}: LOO error (scaled) {info['loo_mse']:.4g} with the σ found, {start}; "
                      f"{info['n_evaluations']} LOO evaluations, search status {info['status']}.")
    if est.selection_ and "scan_sigma" in est.selection_[0]:
        info = est.selection_[0]
        s.figures.append(LineFigure("Leave-one-out error against one σ for every input", "σ (std, log₁₀)", [
            Panel("LOO error (scaled, log₁₀)", [Series("scan", np.log10(info["scan_sigma"]), np.log10(info["scan_loo_mse"])),
                                                Series("chosen single σ", np.log10([info["sigma_one"]] * 2),
                                                       np.log10([min(info["scan_loo_mse"]), max(info["scan_loo_mse"])]), "dashed")])]))

    if res.evaluate:
        s = doc.section("Other datasets", "The fitted GRNN on every point of datasets it was not fitted on.")
        s.tables.append(Table("Errors on other datasets", ["dataset", "points", *[f"{k} R²" for k in res.outputs],
                                                           *[f"{k} RMSE" for k in res.outputs]],
                              [[n, e.n, *[_r(e.r2[k]) for k in res.outputs], *[_r(e.rmse[k], 3) for k in res.outputs]]
                               for n, e in res.evaluate.items()]))
    if res.comparison:
        s = doc.section("Comparisons", "Variants of this recipe fitted on the same split.")
        s.tables.append(Table("Variants", ["variant", "overrides", "min R² test", "max RMSE test", "σ search (s)",
                                           "this recipe's min R² minus the variant's"],
                              [[r["name"], ", ".join(f"{k} = {v}" for k, v in r["set"].items()), _r(r.get("min_r2_test")),
                                _r(r.get("max_rmse_test"), 3), _r(r.get("select_s"), 3), _r(r.get("delta_min_r2_test"))]
                               for r in res.comparison]))
        for r in res.comparison:
            if r["status"] == "failed":
                s.text.append(f"{r['name']} failed: {r['message']}")

    s = doc.section("Data and split", f"Dataset {ds.name} ({ds.content_sha256()[:12]}): {ds.n_cases} cases, {len(ds.table)} points. "
                    f"Split by case with seed {res.recipe.seed}: " + ", ".join(f"{k} {len(v)}" for k, v in res.split.items())
                    + "; σ chosen and centres taken on train + validation.")
    if ds.provenance.get("command_line"):
        s.code.append(ds.provenance["command_line"])
    return doc
