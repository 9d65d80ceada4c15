"""The shared layer of ``tmscal identify``: what every identify kind gets for free.

A kind (SINDy, grey-box, GRNN, ...) supplies an :class:`IdentifyKind`: how to fit and select
one recipe on validation (:meth:`IdentifyKind.select`), how to turn the selected candidate into
final models (refit on train + validation) with their errors on every set
(:meth:`IdentifyKind.finish`), how to preprocess pieces of another dataset like its own
(:meth:`IdentifyKind.prepare`), and its own summary keys, report sections and artifacts. The
runner does the rest, the way a grid search wraps any estimator:

1. load the dataset, resolve the channel roles, cut the split, read the data's scales
   (:class:`Data`, once for every rung and variant);
2. the ``[[ladder]]``: each rung (a variant of the recipe) through ``select``; the candidate of
   fewest divergences wins, the smallest of those within :data:`LADDER_TOLERANCE` of the best
   validation score (:attr:`Candidate.key`: divergences, score, size); rungs a kind rejects as
   not applicable (a :class:`~tmscal.errors.ConfigError`) are listed, rungs that fail are
   warnings;
3. ``finish`` the winner; the divergence warnings of validation and test; the simple baselines;
4. the ``[evaluate]`` datasets: the final models free-run on every case of each;
5. the ``[[compare]]`` variants: each the whole recipe again with its overrides (through 1-4),
   its headline row and its deltas against this recipe; a variant that fails is a warning;
6. the run: warnings to ``ctx.warn``, the shared metrics merged with the kind's, the document
   (shared blocks and the kind's sections), the kind's artifacts.

A kind whose ``select`` builds on the rungs fitted before it (SINDy's latent-state rung extends
the best of them) sets ``uses_earlier_rungs = True`` and takes them as ``earlier``.

Register a kind with :func:`register_kind`; its recipe class derives from
:class:`~tmscal.identify.spec.IdentifyRecipe`.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from tmscal.data import store
from tmscal.document import Document
from tmscal.errors import ConfigError, TmscalError
from tmscal.identify import evaluate as E
from tmscal.identify import scales as SC
from tmscal.identify.pieces import Roles, copy_raw, cut, resolve_roles, whole_cases
from tmscal.identify.spec import IdentifyRecipe
from tmscal.identify.summary import baselines, set_summary, worst_of
from tmscal.parallel import Executor
from tmscal.recipes import register, runner


@dataclass
class IdentifyWarning:
    """Something that failed, was skipped or replaced: ``degrades`` when it changes what the user gets."""

    code: str
    message: str
    degrades: bool = True


@dataclass
class Data:
    """A recipe's data, shared by every rung and variant: the dataset, the roles, the raw pieces
    of the split, the channels' units and the data's scales (from the training pieces)."""

    dataset: object
    roles: Roles
    raw: dict
    units: dict
    scales: SC.Scales

    def pieces(self) -> dict:
        """Fresh pieces over the raw arrays (a kind preprocesses them in place)."""
        return {s: copy_raw(v) for s, v in self.raw.items()}

    def judge(self, initial: str = "filtered") -> E.Judge:
        """The divergence judge of this data: bounds from the raw train + validation pieces."""
        bounds = E.divergence_bounds(self.raw["train"] + self.raw["validation"], self.roles, self.units)
        return E.Judge(self.roles, self.units, bounds, initial)


def load_data(recipe: IdentifyRecipe, store_dir=None) -> Data:
    if not recipe.dataset:
        raise ConfigError(f"recipe {recipe.name!r} names no dataset; give --dataset NAME")
    ds = store.load(recipe.dataset, store_dir)
    roles = resolve_roles(ds, recipe.channels)
    raw = cut(ds, roles, recipe.split, recipe.seed)
    return Data(ds, roles, raw, {n: ds.channel(n).unit for n in roles.all}, SC.data_scales(raw["train"]))


class Candidate(Protocol):
    """What :meth:`IdentifyKind.select` returns: one recipe fitted on train and chosen on validation."""

    recipe: IdentifyRecipe
    warnings: list

    @property
    def key(self) -> tuple:
        """``(divergences, validation score, size)``: the least wins the ladder."""

    def ladder_row(self) -> dict:
        """The candidate's row of the ladder table: ``n_active_terms``, ``stage``,
        ``n_diverged_validation``, ``validation_score``, ``validation_sim_rmse`` (channel -> RMSE)."""


@dataclass
class Identified:
    """What :meth:`IdentifyKind.finish` returns; a kind subclasses it with its own facts.

    Attributes
    ----------
    recipe : IdentifyRecipe
        The recipe as fitted (its ``"auto"`` settings resolved).
    data : Data
    pieces : dict
        ``"train" / "validation" / "test"`` -> pieces, as the kind preprocessed them.
    judge : Judge
    final : dict
        Group -> final model (``to_model(name)`` or a protocol ``Model``; ``None`` the global group).
    attribute : str or None
        The case attribute that picks a piece's group.
    sets : dict
        ``"validation"``: the errors of the model as selected (fitted on train); ``"train"``,
        ``"test"``: of the final models.
    refit : dict
        ``{"enabled", "fitted_on", ...}``: what the refit did.
    warnings : list of IdentifyWarning
    stage_s : dict
    """

    recipe: IdentifyRecipe
    data: Data
    pieces: dict
    judge: E.Judge
    final: dict
    attribute: str | None
    sets: dict
    refit: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    stage_s: dict = field(default_factory=dict)
    ladder: list = field(default_factory=list)
    baselines: dict = field(default_factory=dict)
    extrapolation: dict = field(default_factory=dict)
    comparison: list = field(default_factory=list)

    @property
    def roles(self) -> Roles:
        return self.data.roles

    @property
    def units(self) -> dict:
        return self.data.units

    @property
    def dataset(self):
        return self.data.dataset


class IdentifyKind(Protocol):
    """An identify kind plugged into the shared layer (see the module docstring)."""

    name: str
    recipe_class: type

    def select(self, recipe, data: Data, executor: Executor, progress) -> Candidate:
        """Fit ``recipe`` on ``data``'s training pieces and choose among its own options on validation."""

    def finish(self, candidate, executor: Executor, progress) -> Identified:
        """The final models (refitted on train + validation when ``recipe.split.refit``) and their
        errors on every set (validation: the model as selected)."""

    def prepare(self, result: Identified, pieces: list) -> None:
        """Preprocess pieces of another dataset in place as the kind did its own (filter, lags)."""

    def headline(self, result: Identified) -> dict:
        """The kind's words for what was selected (``model_selected``, ``stage_selected``, ...,
        ``n_active_terms``): the first keys of the headline and of a comparison row."""

    def describe(self, result: Identified, headline: dict) -> tuple[str, str, list]:
        """The report headline's words: what the model is, its size, and notes."""

    def metrics(self, result: Identified) -> dict:
        """The kind's own ``summary.json`` metrics (merged over the shared ones)."""

    def document(self, result: Identified, doc: Document) -> None:
        """Append the kind's report sections (after the shared headline, ladder and trajectories)."""

    def save(self, result: Identified, artifacts) -> None:
        """Write the final models into the run's ``artifacts/`` folder."""


# --- the pipeline ---------------------------------------------------------------------------
def _ladder(kind, recipe, data, executor, progress):
    rows, fitted, warnings = [], [], []
    for rung in recipe.ladder:
        what = f"[[ladder]] {rung.name!r}"
        # a kind that builds on the rungs before (a rung extending the best of them) gets them
        earlier = {"earlier": [c for _, c in fitted]} if getattr(kind, "uses_earlier_rungs", False) else {}
        try:
            cand = kind.select(recipe.variant(rung.set, what), data, executor, progress, **earlier)
        except ConfigError as exc:
            rows.append({"name": rung.name, "set": rung.set, "status": "not applicable", "message": str(exc)})
            continue
        except TmscalError as exc:
            rows.append({"name": rung.name, "set": rung.set, "status": "failed", "message": str(exc)})
            warnings.append(IdentifyWarning("ladder_rung_failed", f"{what} failed: {exc}"))
            continue
        rows.append({"name": rung.name, "set": rung.set, "status": "fitted", **cand.ladder_row()})
        fitted.append((len(rows) - 1, cand))
    if not fitted:
        raise ConfigError("no [[ladder]] rung could be fitted: " + "; ".join(f"{r['name']}: {r['message']}" for r in rows))
    i_best, best = _parsimonious(fitted)
    for i, r in enumerate(rows):
        r["selected"] = i == i_best
    return best, rows, warnings


LADDER_TOLERANCE = 0.05
"""Rungs whose validation score is within this fraction of the best (with as few divergences)
count as equally good, and the smallest of them wins: a difference that small between
structures on one validation set is selection noise, and the simpler structure extrapolates
more safely. (Also asking the better rung's gain to stand out of its scatter over the
validation windows, listed per rung as ``validation_window_scores``, was tried on the
benchmark's stand-in recordings and chose worse models for test there.)"""


def _parsimonious(fitted: list) -> tuple:
    """The ``(index, candidate)`` of least divergences, then the fewest terms among those whose
    score is within :data:`LADDER_TOLERANCE` of the best, then the least score."""
    i_best, best = min(fitted, key=lambda item: item[1].key)
    n_div, score = best.key[0], best.key[1]
    near = [(i, c) for i, c in fitted if c.key[0] == n_div and c.key[1] <= score * (1 + LADDER_TOLERANCE)]
    return min(near, key=lambda item: (item[1].key[2], item[1].key[1]))


def _divergence_warnings(res: Identified) -> list[IdentifyWarning]:
    out = []
    for s in ("validation", "test"):
        err = res.sets[s]
        if err.n_diverged:
            first = err.diverged[0]
            every = " (every candidate diverged there: the least bad one was taken)" if s == "validation" else ""
            out.append(IdentifyWarning("selected_model_diverged", f"the selected model diverges on {err.n_diverged} of "
                                       f"{len(err.names)} {s} pieces{every}; first: {first}: {err.messages.get(first, '')}"))
    return out


def identify(kind: IdentifyKind, recipe: IdentifyRecipe, executor: Executor | None = None, progress=None, *,
             compare: bool = True, store_dir=None) -> Identified:
    """Steps 1-5 of the module docstring for ``recipe`` of ``kind``.

    Parameters
    ----------
    kind : IdentifyKind
    recipe : IdentifyRecipe
    executor : Executor, optional
        Runs the kind's parallel work and the free runs (serial by default).
    progress : Progress, optional
    compare : bool
        Also fit the recipe's ``[[compare]]`` variants.
    store_dir : path, optional
        The dataset store (default: the working store, then the shipped datasets).

    Returns
    -------
    Identified
        The kind's result, with the ladder, baselines, evaluation datasets and comparisons.
    """
    executor = executor or Executor()
    t0 = time.perf_counter()
    data = load_data(recipe, store_dir)
    if recipe.ladder:
        cand, rows, warnings = _ladder(kind, recipe, data, executor, progress)
    else:
        cand, rows, warnings = kind.select(recipe, data, executor, progress), [], []
    res = kind.finish(cand, executor, progress)
    res.ladder = rows
    res.warnings = warnings + list(cand.warnings) + res.warnings + _divergence_warnings(res)
    fitted_on = res.pieces["train"] + (res.pieces["validation"] if res.refit.get("enabled") else [])
    res.baselines = baselines(fitted_on, res.pieces["test"], res.roles)
    t1 = time.perf_counter()
    for name in recipe.evaluate.datasets:
        ds = load_like(name, res.roles.all, res.units, "model", store_dir)
        err = evaluate_on(kind, res, ds, executor, progress)
        res.extrapolation[name] = err
        other = other_plant(res.dataset, ds)
        if other:
            res.warnings.append(IdentifyWarning("evaluate_other_plant", other, degrades=False))
        if err.n_diverged:
            res.warnings.append(IdentifyWarning("extrapolation_diverged", f"the model diverges on {err.n_diverged} of "
                                                f"{len(err.names)} cases of [evaluate] dataset {name!r}", degrades=False))
    res.stage_s["extrapolation"] = time.perf_counter() - t1
    if compare and recipe.compare:
        t2 = time.perf_counter()
        res.comparison = [compare_variant(kind, recipe, v, executor, progress, store_dir) for v in recipe.compare]
        for row in res.comparison:
            if row.get("status") == "failed":
                res.warnings.append(IdentifyWarning("comparison_failed", f"[[compare]] {row['name']!r} failed: {row['message']}"))
        _deltas(kind, res)
        res.stage_s["compare"] = time.perf_counter() - t2
    res.stage_s["total"] = time.perf_counter() - t0
    return res


def load_like(name: str, channels: list, units: dict, what: str, store_dir=None):
    """Dataset ``name`` of the ``[evaluate]`` list, checked to have ``channels`` in ``units``
    (:class:`ConfigError` naming the dataset and the channel otherwise)."""
    ds = store.load(name, store_dir)
    missing = [c for c in channels if c not in ds.channel_names]
    if missing:
        raise ConfigError(f"[evaluate] dataset {name!r} lacks the {what}'s channels {missing}")
    for c in channels:
        if ds.channel(c).unit != units[c]:
            raise ConfigError(f"[evaluate] dataset {name!r}: channel {c!r} is in {ds.channel(c).unit}, the {what}'s in {units[c]}")
    return ds


def other_plant(trained, evaluated) -> str | None:
    """Why ``evaluated`` was simulated from another plant than ``trained`` (None: the same plant,
    or either is not a simulation): its errors then measure the plants' difference, not the
    model's extrapolation. The message gives the command that makes it from the training plant."""
    a, b = trained.provenance or {}, evaluated.provenance or {}
    pa, pb = a.get("plant_params"), b.get("plant_params")
    if not isinstance(pa, dict) or not isinstance(pb, dict):
        return None
    differ = [k for k in {*pa, *pb} if not _same_value(pa.get(k), pb.get(k))]
    if a.get("plant") == b.get("plant") and not differ:
        return None
    fix = ""
    if a.get("plant") == b.get("plant") and b.get("command_line"):
        fix = "; make it from the training plant: " + _retarget(b["command_line"], a.get("seed"), a.get("perturb"))
    return (f"[evaluate] dataset {evaluated.name!r} was simulated from another plant than the training data "
            f"{trained.name!r} ({b.get('plant')} perturb {b.get('perturb')} seed {b.get('seed')} against "
            f"{a.get('plant')} perturb {a.get('perturb')} seed {a.get('seed')}; {len(differ)} parameters differ): "
            f"its errors measure the plants' difference as well as the model's extrapolation{fix}")


def _same_value(p, q) -> bool:
    """Whether two provenance parameter entries (``{"value": v, "unit": u}`` or a bare value) agree."""
    p, q = (v.get("value") if isinstance(v, dict) else v for v in (p, q))
    if isinstance(p, (int, float)) and isinstance(q, (int, float)):
        return bool(np.isclose(p, q, rtol=1e-9, atol=0.0))
    return p == q


def _retarget(command_line: str, seed, perturb) -> str:
    """``command_line`` with its ``--seed`` and ``--perturb`` set to ``seed`` and ``perturb``."""
    out = command_line
    for flag, value in (("--seed", seed), ("--perturb", perturb)):
        if value is not None:
            out = re.sub(rf"{flag}[ =]\S+", f"{flag} {value:g}", out)
    return out


def evaluate_on(kind: IdentifyKind, res: Identified, ds, executor, progress) -> E.SetErrors:
    """Free-run the final models on every case of dataset ``ds`` (fitted elsewhere; :func:`load_like`)."""
    pieces = whole_cases(ds, res.roles)
    kind.prepare(res, pieces)
    return E.evaluate_set(res.final, res.attribute, pieces, res.judge, executor, progress, f"free run: {ds.name}")


def compare_variant(kind: IdentifyKind, recipe: IdentifyRecipe, variant, executor, progress, store_dir=None) -> dict:
    """Fit a ``[[compare]]`` variant of ``recipe`` on the same split; its headline row
    (``status = "failed"`` and the message when it cannot be fitted)."""
    row = {"name": variant.name, "set": variant.set}
    try:
        res = identify(kind, recipe.compared(variant), executor, progress, compare=False, store_dir=store_dir)
    except TmscalError as exc:
        row.update({"status": "failed", "message": str(exc)})
        return row
    row["status"] = "ok" if not any(w.degrades for w in res.warnings) else "degraded"
    row.update(headline(kind, res))
    return row


DELTA_KEYS = ("mean_test_sim_rmse_temperature", "max_test_sim_rmse_temperature", "mean_test_sim_smape_flow",
              "mean_test_sim_nrmse", "max_test_sim_nrmse")


def _delta(a, b):
    return a - b if a is not None and b is not None and np.isfinite(a) and np.isfinite(b) else None


def _deltas(kind, res: Identified) -> None:
    """Each comparison row's test errors minus this recipe's (positive: this recipe is better),
    for the headline figures and every channel's test RMSE."""
    h = headline(kind, res)
    for row in res.comparison:
        if row.get("status") == "failed":
            continue
        for k in DELTA_KEYS:
            row[f"delta_{k}"] = _delta(row.get(k), h.get(k))
        row["delta_test_sim_rmse"] = {c: _delta(row["test_sim_rmse"].get(c), v) for c, v in h["test_sim_rmse"].items()}


# --- summaries ------------------------------------------------------------------------------------
def headline(kind: IdentifyKind, res: Identified) -> dict:
    """The kind's selection keys and the headline errors (also one row of the model comparison)."""
    test, val = set_summary(res.sets["test"], res.units), set_summary(res.sets["validation"], res.units)
    return {
        **kind.headline(res),
        "structure_selected": next((r["name"] for r in res.ladder if r.get("selected")), None),
        "mean_test_sim_rmse_temperature": test["mean_sim_rmse_temperature"],
        "max_test_sim_rmse_temperature": test["max_sim_rmse_temperature"],
        "mean_test_sim_smape_flow": test["mean_sim_smape_flow"],
        "mean_test_sim_nrmse": test["mean_sim_nrmse"],
        "max_test_sim_nrmse": test["max_sim_nrmse"],
        "test_sim_rmse": test["sim_rmse"],
        "n_diverged_test": test["n_diverged"],
        "n_diverged_validation": val["n_diverged"],
        "mean_validation_sim_rmse_temperature": val["mean_sim_rmse_temperature"],
        "mean_validation_sim_nrmse": val["mean_sim_nrmse"],
    }


def metrics(kind: IdentifyKind, res: Identified) -> dict:
    """``summary.json`` metrics: the headline, every channel on every set, the sets, the
    evaluation datasets, the baselines, the comparison and the ladder, then the kind's own."""
    out = headline(kind, res)
    out["states"] = {}
    for c in [*res.roles.states, *res.roles.outputs]:
        entry = {"unit": res.units[c]}
        for s, err in res.sets.items():
            entry[f"{s}_sim_rmse"] = err.rmse[c]
            entry[f"{s}_sim_nrmse"] = err.nrmse[c]
            entry[f"{s}_sim_smape"] = err.smape[c]
            if c in err.deriv_rmse:
                entry[f"{s}_deriv_rmse"] = err.deriv_rmse[c]
        b = res.judge.bounds.get(c)
        entry["divergence_bounds"] = [b.lower, b.upper] if b is not None else None
        out["states"][c] = entry
    out["sets"] = {s: set_summary(err, res.units) for s, err in res.sets.items()}
    out["extrapolation"] = {n: set_summary(err, res.units) for n, err in res.extrapolation.items()}
    if res.extrapolation:
        out["extrapolation_all"] = worst_of(list(out["extrapolation"].values()))
    out["baselines"] = res.baselines
    out["refit"] = {k: v for k, v in res.refit.items() if k != "groups"} | {
        "kept": {g: i["kept"] for g, i in res.refit.get("groups", {}).items()}}
    out["ladder"] = {r["name"]: {k: v for k, v in r.items() if k not in ("name", "set")} for r in res.ladder}
    out["comparison"] = {row["name"]: {k: v for k, v in row.items() if k not in ("name", "set")} for row in res.comparison}
    out.update(kind.metrics(res))
    out["wall_s"] = res.stage_s
    return out


def document(kind: IdentifyKind, res: Identified) -> Document:
    """The report: the shared headline, ladder and trajectories, the kind's sections, the
    shared sets, bounds, evaluation datasets and comparison blocks."""
    from tmscal.identify import report_blocks as B

    doc = Document(f"{res.recipe.name}: {kind.name} identification on {res.dataset.name}")
    h = headline(kind, res)
    B.headline(doc, kind.describe(res, h), res.sets["test"], res.units, res.baselines)
    if res.ladder:
        B.ladder(doc, res.ladder, res.roles.states, res.units)
    B.trajectories(doc, res.final, res.attribute, res.pieces["test"], res.sets["test"], res.judge, res.units)
    B.sets(doc, res.sets, res.units, notes=[
        f"Split by {res.recipe.split.by} (seed {res.recipe.seed}): {len(res.pieces['train'])} train, "
        f"{len(res.pieces['validation'])} validation, {len(res.pieces['test'])} test pieces. Validation: the model as "
        f"selected (fitted on train); train and test: the final model (fitted on {res.refit.get('fitted_on', 'train')}). "
        "Free-run errors are against the raw measurements."])
    kind.document(res, doc)
    B.bounds(doc, res.judge.bounds, res.units, res.judge.margin, res.judge.initial)
    B.extrapolation(doc, res.extrapolation, res.units)
    B.comparison(doc, h, res.comparison, [*res.roles.states, *res.roles.outputs], res.units)
    return doc


def register_kind(kind: IdentifyKind) -> IdentifyKind:
    """Register ``kind``'s recipe class for ``tmscal identify`` and its runner."""
    register(kind.name, "identify")(kind.recipe_class)

    @runner(kind.name)
    def run(recipe, ctx):
        res = identify(kind, recipe, ctx.executor, ctx.progress, store_dir=ctx.store)
        for w in res.warnings:
            ctx.warn(w.code, w.message, degrades=w.degrades)
        if ctx.artifacts is not None:
            kind.save(res, ctx.artifacts)
        return metrics(kind, res), document(kind, res), {"name": res.dataset.name, "sha256": res.dataset.content_sha256()}

    return kind
