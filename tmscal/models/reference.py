"""Models by reference: a recipe's ``[model]`` section, resolved to a model and its trusted range.

A recipe that plans or predicts with a model names it in one of three ways::

    [model]
    run = "bev-sindy"               # that recipe's <out>/bev-sindy/latest, or a path to a run directory
    configuration = "heat_pumping"  # one of a run's per-configuration models (an error lists them)
    commands = true                 # inputs are the commands, each actuator lag a state (default)

    [model]
    artifact = "path/to/model.json" # a model artifact (tmscal.model or tmscal.sindy-model)

    [model]
    plant = "bev"                   # a plant's own equations (the oracle)
    params = { UA_cpl = 420.0 }

:func:`resolve_model` turns the section into a :class:`ResolvedModel`: the protocol
:class:`~tmscal.models.protocol.Model`, what is known of the range it can be trusted in (the
box of every channel over the run's **training** cases, per configuration, rebuilt from the run's
recipe, seed and dataset: an identified model is only known to be right where it was fitted),
and its provenance (run, recipe, dataset and artifact, with hashes).
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import numpy as np
from pydantic import Field, model_validator

from tmscal.errors import ConfigError, NotFoundError
from tmscal.models.protocol import Model
from tmscal.recipes import Section

ACTUATOR_SUFFIX = "_act"
"""Name suffix of an actuator-lag state (``V1_act`` lags the command ``V1``): its range is the command's."""


class ModelSource(Section):
    """Where a model comes from: exactly one of :attr:`SOURCES` (``run``, ``artifact`` or ``plant``),
    with what applies to it. :class:`ModelRef` (assess-ocp, calibrate) and a closed loop's
    ``[model]`` (:class:`tmscal.control.factory.ModelSpec`, which adds its own source and what a
    controller needs around the model) both derive from it."""

    SOURCES: ClassVar[tuple[str, ...]] = ("run", "artifact", "plant")

    run: str | None = Field(default=None, description="a recipe stem (its <out>/<stem>/latest) or a path to a run directory")
    artifact: str | None = Field(default=None, description="a model artifact: tmscal.model or tmscal.sindy-model JSON")
    plant: str | None = Field(default=None, description="a plant's own equations (tmscal.plants.registry)")
    params: dict[str, float] = Field(default_factory=dict, description="plant parameters overriding the nominal ones")
    options: dict[str, float | str] = Field(default_factory=dict, description="a plant builder's options (e.g. the bev "
                                                                             "plant's chiller_smoothing_W for a prediction model)")
    configuration: str | None = Field(default=None, description="which of a run's per-configuration models")
    candidate: str | None = Field(default=None, description="a run's candidate other than the selected one "
                                                            "('global', 'per_configuration', 'switched')")
    commands: bool = Field(default=True, description="inputs are the commands; each actuator lag is a state")

    @model_validator(mode="after")
    def _one_source(self):
        given = [k for k in self.SOURCES if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of {', '.join('model.' + k for k in self.SOURCES)} (got {given or 'none'})")
        if self.params and self.plant is None:
            raise ValueError("model.params applies to model.plant only")
        if self.options and self.plant is None:
            raise ValueError("model.options applies to model.plant only")
        if self.configuration is not None and self.plant is not None:
            raise ValueError("model.configuration applies to identified models (run or artifact), not to a plant")
        if self.candidate is not None and self.run is None:
            raise ValueError("model.candidate applies to model.run only")
        return self


class ModelRef(ModelSource):
    """The ``[model]`` section: exactly one of ``run``, ``artifact`` or ``plant``, one configuration."""

    def describe(self) -> str:
        if self.plant is not None:
            return (f"plant {self.plant!r}" + (f" with {len(self.params)} parameters overridden" if self.params else "")
                    + (f", options {dict(self.options)}" if self.options else ""))
        what = f"run {self.run!r}" if self.run is not None else f"artifact {self.artifact}"
        what += f", candidate {self.candidate!r}" if self.candidate else ""
        return what + (f", configuration {self.configuration!r}" if self.configuration else "")


@dataclass
class Box:
    """Lower and upper values per channel name.

    Attributes
    ----------
    lower, upper : dict of str to float
    """

    lower: dict[str, float]
    upper: dict[str, float]

    def get(self, name: str) -> tuple[float, float] | None:
        """``(lower, upper)`` of ``name`` (an actuator state ``<u>_act`` takes ``u``'s), or None."""
        if name not in self.lower and name.endswith(ACTUATOR_SUFFIX):
            name = name[: -len(ACTUATOR_SUFFIX)]
        if name not in self.lower:
            return None
        return self.lower[name], self.upper[name]

    def widened(self, margin: float) -> "Box":
        """Each interval widened by ``margin`` times its width on either side."""
        lo = {k: v - margin * (self.upper[k] - v) for k, v in self.lower.items()}
        hi = {k: v + margin * (v - self.lower[k]) for k, v in self.upper.items()}
        return Box(lo, hi)

    def union(self, other: "Box") -> "Box":
        names = [*self.lower, *(k for k in other.lower if k not in self.lower)]
        lo = {k: min(self.lower.get(k, math.inf), other.lower.get(k, math.inf)) for k in names}
        hi = {k: max(self.upper.get(k, -math.inf), other.upper.get(k, -math.inf)) for k in names}
        return Box(lo, hi)

    @classmethod
    def of(cls, names: list[str], values: np.ndarray) -> "Box":
        """The box of ``values`` (n, len(names)), NaN ignored."""
        return cls({n: float(np.nanmin(values[:, k])) for k, n in enumerate(names)},
                   {n: float(np.nanmax(values[:, k])) for k, n in enumerate(names)})

    def to_dict(self) -> dict:
        return {k: [self.lower[k], self.upper[k]] for k in self.lower}


@dataclass
class TrustedRange:
    """Where an identified model was fitted: the box of each channel over its training cases.

    Attributes
    ----------
    dataset : str
        The dataset the model was identified on.
    attribute : str or None
        The case attribute that groups cases into configurations.
    configuration : str or None
        The configuration :attr:`box` is for (None: every training case).
    box : Box
    by_configuration : dict of str to Box
        Each configuration's box over its training cases.
    cases : list of str
        The training cases :attr:`box` covers.
    how : str
        How the training cases were found (for the report).
    """

    dataset: str
    attribute: str | None
    configuration: str | None
    box: Box
    by_configuration: dict[str, Box]
    cases: list[str]
    how: str

    def to_dict(self) -> dict:
        return {"dataset": self.dataset, "attribute": self.attribute, "configuration": self.configuration,
                "box": self.box.to_dict(), "n_cases": len(self.cases), "how": self.how,
                "by_configuration": {k: v.to_dict() for k, v in self.by_configuration.items()}}


@dataclass
class ResolvedModel:
    """A ``[model]`` reference resolved.

    Attributes
    ----------
    model : Model
    ref : ModelRef
    source : {"run", "artifact", "plant"}
    configuration : str or None
    configurations : list of str
        The per-configuration models the run holds (empty for a global model or a plant).
    trusted : TrustedRange or None
        None for a plant (its equations hold over its whole box), or when the training data
        could not be found (see :attr:`notes`).
    provenance : dict
        JSON-able: run directory, recipe, dataset ``{name, sha256}``, artifact path and sha256.
    dataset : str or None
        The dataset the model was identified on.
    artifact, run_dir : Path or None
    notes : list of str
        What the resolver could not establish, in words for the report.
    """

    model: Model
    ref: ModelRef
    source: str
    configuration: str | None = None
    configurations: list[str] = field(default_factory=list)
    trusted: TrustedRange | None = None
    provenance: dict = field(default_factory=dict)
    dataset: str | None = None
    artifact: Path | None = None
    run_dir: Path | None = None
    notes: list[str] = field(default_factory=list)


def resolve_model(ref: ModelRef, *, out_root: str | os.PathLike = "reports", store=None) -> ResolvedModel:
    """Resolve a ``[model]`` reference.

    Parameters
    ----------
    ref : ModelRef
    out_root : path
        The reports root a ``run = "STEM"`` is looked up under (``<out_root>/<STEM>/latest``).
    store : path, optional
        The dataset store the run's dataset is read from (for the trusted range).

    Raises
    ------
    NotFoundError
        No such run (the message names the command that makes it) or artifact.
    ConfigError
        A configuration the run does not hold (the message lists those it does), a run that
        ended in error, an unknown plant.
    """
    if ref.plant is not None:
        from tmscal.plants.registry import plant_model

        model = plant_model(ref.plant, ref.params or None, dict(ref.options) or None)
        return ResolvedModel(model, ref, "plant", provenance={"source": "plant", "plant": ref.plant, "params": dict(ref.params),
                                                              "options": dict(ref.options)},
                             notes=[f"the plant's own equations ({ref.plant}): trusted over the plant's whole box"])
    if ref.run is not None:
        run_dir = find_run(ref.run, out_root)
        artifact, configurations = _run_artifact(run_dir, ref.configuration, ref.candidate)
        configuration, source = ref.configuration, "run"
    else:
        artifact = Path(ref.artifact)
        if not artifact.is_file():
            raise NotFoundError(f"model artifact {artifact} does not exist")
        run_dir = _run_of(artifact)
        configurations = _configurations(artifact.parent) if run_dir is not None else []
        configuration = ref.configuration or _configuration_of(artifact)
        source = "artifact"
    from tmscal.models.artifacts import load_model

    model = load_model(artifact, commands=ref.commands)
    stem = run_dir.parent.name if run_dir is not None and ref.run is not None else artifact.stem
    model.name = ":".join(x for x in (stem, ref.candidate if ref.run is not None else None, configuration) if x)
    out = ResolvedModel(model, ref, source, configuration, configurations, artifact=artifact, run_dir=run_dir)
    out.provenance = {"source": source, "artifact": str(artifact), "artifact_sha256": _sha256(artifact),
                      "configuration": configuration, "candidate": ref.candidate, "commands": ref.commands}
    if run_dir is None:
        out.notes.append(f"{artifact} is not inside a run's artifacts/: its training data, and so its trusted range, are unknown")
        return out
    summary = _summary(run_dir)
    out.dataset = (summary.get("dataset") or {}).get("name")
    out.provenance.update({"run_dir": str(run_dir.resolve()), "recipe": (summary.get("recipe") or {}).get("name"),
                           "run_started": summary.get("started"), "run_status": summary.get("status"),
                           "dataset": summary.get("dataset"), "command_line": summary.get("command_line")})
    out.trusted = training_range(summary, configuration, store, out.notes)
    return out


# --- runs ------------------------------------------------------------------------------------
def find_run(run: str, out_root: str | os.PathLike = "reports") -> Path:
    """The run directory of ``run``: a path to a run (or to its ``<name>`` folder, then its
    ``latest``), else ``<out_root>/<run>/latest``."""
    given = Path(run)
    for cand in (given, given / "latest"):
        if (os.sep in run or "/" in run or given.is_dir()) and (cand / "summary.json").is_file():
            return cand.resolve()
    if os.sep in run or "/" in run:
        raise NotFoundError(f"model.run {run!r}: no run directory (with a summary.json) there")
    path = Path(out_root) / run / "latest"
    if (path / "summary.json").is_file():
        return path.resolve()
    raise NotFoundError(f"model.run = {run!r}: no run at {path}; make it with `{make_command(run, out_root)}`")


def make_command(stem: str, out_root: str | os.PathLike = "reports") -> str:
    """The command that makes the run of recipe ``stem`` (``tmscal identify recipes/<stem>.toml``)."""
    from tmscal.paths import shipped_recipes

    out = "" if Path(out_root) == Path("reports") else f" --out {out_root}"
    path = shipped_recipes() / f"{stem}.toml"
    if path.is_file():
        from tmscal.recipes import command_of

        try:
            return f"tmscal {command_of(path)} recipes/{stem}.toml{out}"
        except ConfigError:
            pass
    return f"tmscal identify {stem}.toml{out} (the recipe named {stem!r})"


def _summary(run_dir: Path) -> dict:
    from tmscal.runs import load_summary

    summary = load_summary(run_dir)  # checked key by key: an ArtifactError names what is wrong
    if summary.get("status") == "error":
        raise ConfigError(f"run {run_dir} ended in error ({summary.get('message', '')}); it holds no model to use")
    return summary


def _run_of(artifact: Path) -> Path | None:
    """The run directory an artifact lies in (``<run>/artifacts/…``), or None."""
    for parent in artifact.resolve().parents:
        if parent.name == "artifacts" and (parent.parent / "summary.json").is_file():
            return parent.parent
    return None


def _configurations(artifacts: Path) -> list[str]:
    return sorted(p.stem[len("model-"):] for p in artifacts.glob("model-*.json"))


def _configuration_of(artifact: Path) -> str | None:
    return artifact.stem[len("model-"):] if artifact.stem.startswith("model-") else None


def _run_artifact(run_dir: Path, configuration: str | None, candidate: str | None = None) -> tuple[Path, list[str]]:
    """The model file of a run for ``configuration`` (of ``candidate``, default the selected one)
    and the configurations it holds."""
    summary = _summary(run_dir)
    art = run_dir / "artifacts"
    selected = (summary.get("metrics") or {}).get("model_selected")
    if candidate is not None and candidate != selected:
        others = sorted(p.name for p in (art / "candidates").glob("*") if p.is_dir())
        art = art / "candidates" / candidate
        if not art.is_dir():
            raise ConfigError(f"run {run_dir} has no candidate {candidate!r}: it selected {selected!r}"
                              + (f" and kept {', '.join(others)}" if others else " and kept no other candidate"))
    configs = _configurations(art)
    glob = art / "model.json"
    if configuration is None:
        if glob.is_file():
            return glob, configs
        if configs:
            raise ConfigError(f"run {run_dir} selected per-configuration models ({', '.join(configs)}): "
                              "set model.configuration to one of them")
        raise NotFoundError(f"run {run_dir} holds no model artifact (artifacts/model.json or model-<configuration>.json)")
    path = art / f"model-{configuration}.json"
    if path.is_file():
        return path, configs
    if configs:
        raise ConfigError(f"run {run_dir} has no model for configuration {configuration!r}; it has: {', '.join(configs)}")
    raise ConfigError(f"run {run_dir} selected the global model (artifacts/model.json), no per-configuration models: "
                      f"leave model.configuration unset (asked for {configuration!r})")


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- the trusted range -----------------------------------------------------------------------
def training_range(summary: dict, configuration: str | None, store=None, notes: list | None = None) -> TrustedRange | None:
    """The box of every channel over a run's training cases, per configuration.

    The training cases are dealt again from the run's recipe (``split``, ``seed``) on its dataset,
    which must still have the content the run hashed. Returns None (with a line in ``notes``)
    when that is not possible.
    """
    from tmscal.data import store as S
    from tmscal.identify.splits import split_cases, split_time

    notes = notes if notes is not None else []
    info, recipe = summary.get("dataset") or {}, summary.get("recipe_resolved") or {}
    name = info.get("name")
    if not name or "split" not in recipe:
        notes.append("the run's summary.json names no dataset or split: the trusted range is unknown")
        return None
    try:
        ds = S.load(name, store)
    except (NotFoundError, ConfigError) as exc:
        notes.append(f"the run's dataset {name!r} cannot be read ({exc}): the trusted range is unknown")
        return None
    if info.get("sha256") and ds.content_sha256() != info["sha256"]:
        notes.append(f"dataset {name!r} has changed since the run (content sha256 differs): the trusted range is unknown")
        return None
    split = recipe["split"]
    attrs = [dict(a) for a in ds.cases]
    attribute = (recipe.get("models") or {}).get("attribute", "configuration")
    names = ds.channel_names
    values = ds.table[names].to_numpy(dtype=float)
    slices = ds.case_slices()
    fractions = tuple(split.get("fractions", (0.6, 0.2, 0.2)))
    rows: dict[int, slice] = {}
    if split.get("by", "case") == "case":
        train = split_cases(attrs, fractions, split.get("stratify", []), int(recipe.get("seed", 0)))["train"]
        rows = {i: slices[i] for i in train}
        how = (f"the training cases of the run's split (by case, fractions {list(fractions)}, stratified by "
               f"{split.get('stratify', [])}, seed {recipe.get('seed', 0)}) of dataset {name!r}")
    else:
        for i, sl in enumerate(slices):
            part = split_time(sl.stop - sl.start, fractions)["train"]
            rows[i] = slice(sl.start + part.start, sl.start + part.stop)
        how = f"the leading {fractions[0]:.0%} of every case of dataset {name!r} (the run's split by time)"
    groups: dict[str, list[int]] = {}
    for i in rows:
        groups.setdefault(str(attrs[i].get(attribute, "")), []).append(i)

    def box(idx):
        return Box.of(names, np.vstack([values[rows[i]] for i in idx]))

    by_conf = {g: box(idx) for g, idx in sorted(groups.items()) if g}
    if configuration is not None and configuration not in by_conf:
        notes.append(f"no training case has {attribute} = {configuration!r} (there are: {', '.join(by_conf)}): "
                     "the trusted range is that of every training case")
        configuration_used = None
    else:
        configuration_used = configuration
    idx = groups[configuration_used] if configuration_used is not None else list(rows)
    labels = [str(attrs[i].get("label", f"case{i}")) for i in idx]
    return TrustedRange(name, attribute, configuration_used, box(idx), by_conf, labels, how)
