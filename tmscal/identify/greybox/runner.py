"""The ``greybox`` runner: identify, register the engine model, the summary metrics and the report."""

from __future__ import annotations

import numpy as np

from tmscal import engines
from tmscal.identify.greybox.pipeline import FIXED, GreyboxResult, identify
from tmscal.identify.greybox.recipe import GreyboxRecipe
from tmscal.models.artifacts import ArtifactSpec, save_artifact, save_model
from tmscal.plants import dyno as D
from tmscal.recipes import runner

PARAMETERS_SPEC = ArtifactSpec(
    schema="tmscal.engine-parameters",
    version=1,
    keys={"parameters": dict, "units": dict, "source": dict},
    optional={"validation": dict},
)
"""An identified engine's parameters: ``parameters.<name> = {value, ci95 (None: not determined), identifiable}``."""

INFORMATIONAL = {"refinement_not_converged"}
"""Warnings that leave the status ok when the refinement's result was still kept."""
NOTICES = {"engine_mass_inlet_noise"}
"""Warnings that never change the status (what the user gets is validated by the free runs)."""


def pooled_rmse(res: GreyboxResult, channel: str) -> float | None:
    """RMSE of ``channel`` over every validation sample (cases pooled); None without validation."""
    err = [v.simulated[channel] - v.measured[channel] for v in res.validation if v.status == "ok"]
    if not err or len(err) < len(res.validation):
        return None
    e = np.concatenate(err)
    return float(np.sqrt(np.mean(e**2)))


def parameter_rows(res: GreyboxResult) -> dict:
    out = {}
    for k, v in res.params.items():
        if k in FIXED:
            continue
        t = (res.true or {}).get(k)
        ci = res.ci95.get(k)
        out[k] = {"value": v, "ci95": ci if ci is not None and np.isfinite(ci) else None, "true": t,
                  "rel_error": (v / t - 1.0) if t else None, "identifiable": bool(res.identifiable.get(k, False))}
    return out


def metrics(res: GreyboxResult) -> dict:
    """``summary.json`` metrics: the parameters, the worst identifiable error, the validation RMSEs."""
    params = parameter_rows(res)
    errs = [abs(p["rel_error"]) for p in params.values() if p["identifiable"] and p["rel_error"] is not None]
    out = {
        "parameters": params,
        "max_rel_error_identifiable": max(errs) if errs else None,
        "n_identifiable": sum(p["identifiable"] for p in params.values()),
        "n_parameters": len(params),
        "validation_rmse_coolant_K": pooled_rmse(res, "T_eng_out_c"),
        "validation_rmse_oil_K": pooled_rmse(res, "T_eng_out_o"),
        "baseline_rmse_coolant_K": res.baselines.get("T_eng_out_c", {}).get("hold"),
        "baseline_rmse_oil_K": res.baselines.get("T_eng_out_o", {}).get("hold"),
        "baselines": res.baselines,
        "validation": {v.name: {"status": v.status, "rmse_K": v.rmse} for v in res.validation},
        "n_steady_points": len(res.steady_points),
        "steady_state": {k: res.step("steady-state detection").detail[k] for k in ("rule", "slope_limits", "noise_sd")},
        "steps": {s.name: {"status": s.status, "wall_s": s.wall_s} for s in res.steps},
        "refined": bool(res.refine and res.refine.get("kept")),
        "wall_s": res.stage_s,
    }
    if res.refine and "training_rmse_before_K" in res.refine:
        out["refine"] = {k: res.refine[k] for k in ("kept", "training_rmse_before_K", "training_rmse_after_K")}
        out["refine"]["result"] = res.refine["result"]
    return out


def save_engine(res: GreyboxResult, name: str, store=None) -> engines.Entry:
    """Register the identified plant as a new ``model`` version of engine ``name``."""
    units = D.param_units()
    params = parameter_rows(res)
    for k in FIXED:
        params[k] = {"value": res.params[k], "ci95": None, "true": None, "rel_error": None, "identifiable": False}
    source = {"command": "identify", "kind": "greybox", "recipe": res.recipe.name,
              "dataset": {"name": res.dataset.name, "sha256": res.dataset.content_sha256()}}
    validation = {"rmse_coolant_K": pooled_rmse(res, "T_eng_out_c"), "rmse_oil_K": pooled_rmse(res, "T_eng_out_o")}

    def write(stem):
        save_model(stem.with_suffix(".json"), res.model, "dyno", build={"effects": D.Effects.none().to_dict()})
        payload = {"parameters": {k: {kk: vv for kk, vv in v.items() if vv is not None} for k, v in params.items()},
                   "units": {k: units[k] for k in params}, "source": source,
                   "validation": {k: v for k, v in validation.items() if v is not None}}
        save_artifact(stem.with_name(stem.name + ".parameters.json"), PARAMETERS_SPEC, payload)

    return engines.add(name, "model", write, {"source": source, "validation": validation}, store)


@runner("greybox")
def run_greybox(recipe: GreyboxRecipe, ctx):
    """Identify, save the model (run artifacts and the engine store), report."""
    from tmscal.identify.greybox.report import document

    if recipe.structure.name != "dyno":
        from tmscal.identify.greybox import whole

        res = whole.identify_structure(recipe, store_dir=ctx.store, progress=ctx.progress)
        for code, message in res.warnings:
            ctx.warn(code, message)
        m = whole.metrics(res)
        return m, whole.document(res, m), {"name": res.dataset.name, "sha256": res.dataset.content_sha256()}
    res = identify(recipe, store_dir=ctx.store, progress=ctx.progress)
    refined = set(res.refine["free"]) if res.refine and res.refine.get("kept") else set()
    for code, message, params in res.warnings:
        covered = bool(params) and set(params) <= refined  # the joint refinement determined them after all
        kept = code in INFORMATIONAL and bool(refined)
        ctx.warn(code, message + (" (then refined jointly)" if covered else ""), degrades=not (covered or kept or code in NOTICES))
    m = metrics(res)
    entry = None
    if ctx.artifacts is not None:
        save_model(ctx.artifacts / "model.json", res.model, "dyno", build={"effects": D.Effects.none().to_dict()})
    if recipe.engine_store.save:
        entry = save_engine(res, recipe.engine_store.name or res.dataset.name, ctx.store)
        m["engine"] = {"name": entry.engine, "version": entry.version, "file": str(entry.file)}
    return m, document(res, m, entry), {"name": res.dataset.name, "sha256": res.dataset.content_sha256()}
