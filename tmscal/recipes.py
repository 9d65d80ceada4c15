"""Recipes: TOML files that name a job's method, data, seed, settings and acceptance thresholds.

A recipe has ``kind`` (the method; each kind belongs to exactly one command), ``dataset``,
``seed``, the job's own sections, and an optional ``[acceptance]`` table of thresholds on the
run's metrics::

    [acceptance]
    "states.T_1.test_sim_rmse" = "<= 0.5"

Unknown keys are errors naming the key and the file. ``--set key.path=value`` overrides any
field (the value parses as a TOML literal, so lists work; anything else is taken as a string).
"""

from __future__ import annotations

import importlib
import math
import operator
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from tmscal.errors import ConfigError, NotFoundError
from tmscal.paths import check_name
from tmscal.tomlfiles import explain, read_toml

_KINDS: dict[str, tuple[str, type["Recipe"]]] = {}
_RUNNERS: dict[str, Callable] = {}
# Modules whose import registers their recipe kinds (so a kind of another command is recognised).
KIND_MODULES = ("tmscal.validation", "tmscal.loop_recipe", "tmscal.identify.sindy", "tmscal.ocp_assessment",
                "tmscal.calibrate.runner", "tmscal.identify.grnn.runner", "tmscal.identify.greybox")


class Section(BaseModel):
    """Base of every recipe section: unknown keys are errors, and numbers are finite (a section
    whose numbers may be infinite, such as bounds, says ``allow_inf_nan=True``; NaN is refused
    everywhere, by the loader)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ChannelRoles(Section):
    """Channel roles; each list left out defaults to the dataset's channels of that role."""

    states: list[str] | None = None
    inputs: list[str] | None = None
    disturbances: list[str] | None = None
    outputs: list[str] | None = None


class Recipe(Section):
    """Fields every recipe has; a kind adds its own sections."""

    kind: str
    dataset: str | None = None
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    description: str = ""
    channels: ChannelRoles = Field(default_factory=ChannelRoles)
    acceptance: dict[str, str] = Field(default_factory=dict)
    quickstart: Literal["default", "full", "skip"] = Field(
        default="default", description="tmscal quickstart runs it always, only with --full, or never")

    # set by load_recipe, not by the file
    name: str = Field(default="", exclude=True)
    path: str = Field(default="", exclude=True)

    def acceptance_rules(self) -> dict[str, str]:
        """The ``[acceptance]`` rules that judge this run; a kind whose forms produce different
        metrics (``calibrate --engine new``) narrows them here."""
        return self.acceptance


def register(kind: str, command: str) -> Callable[[type[Recipe]], type[Recipe]]:
    """Class decorator: recipes of ``kind`` belong to ``command`` and validate as this class."""

    def deco(cls):
        _KINDS[kind] = (command, cls)
        return cls

    return deco


@dataclass
class RunContext:
    """What a runner gets besides its recipe: progress bars, the executor, the run's artifacts
    folder, the dataset store, the run's warnings (:meth:`warn`), and the reports root
    (``--out``), under which ``[model] run = "STEM"`` finds ``<out_root>/STEM/latest``."""

    progress: Any = None
    executor: Any = None
    artifacts: Path | None = None
    store: Path | None = None
    warnings: list = field(default_factory=list)
    out_root: Path = Path("reports")

    def warn(self, code: str, message: str, *, degrades: bool = True) -> None:
        """Record a :class:`~tmscal.runs.RunWarning`: listed in ``summary.json`` and at the top of
        the report; with ``degrades=True`` the run's status becomes ``degraded`` (exit 4)."""
        from tmscal.runs import RunWarning

        self.warnings.append(RunWarning(code, message, degrades))


def runner(kind: str):
    """Function decorator: ``fn(recipe, ctx: RunContext) -> (metrics, document, dataset_info)`` runs ``kind``."""

    def deco(fn):
        _RUNNERS[kind] = fn
        return fn

    return deco


def runner_of(kind: str):
    return _RUNNERS[kind]


def kinds_of(command: str) -> list[str]:
    return sorted(k for k, (c, _) in _KINDS.items() if c == command)


# -- --set overrides ------------------------------------------------------------
def parse_value(text: str) -> Any:
    """A ``--set`` value as a TOML literal (``0.5``, ``[1, 2]``, ``"a"``, ``true``), else the string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def set_dotted(data: dict, key: str, value: Any, what: str = "") -> dict:
    """Set ``data[a][b][c] = value`` for ``key = "a.b.c"``, creating tables on the way."""
    parts = key.strip().split(".")
    node = data
    for part in parts[:-1]:
        nxt = node.setdefault(part, {})
        if not isinstance(nxt, dict):
            raise ConfigError(f"{what or repr(key)}: {part!r} is a value, not a table")
        node = nxt
    node[parts[-1]] = value
    return data


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``key.path=value`` overrides to a recipe's parsed TOML, in order."""
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected key.path=value")
        set_dotted(data, key, parse_value(value.strip()), f"--set {item!r}")
    return data


# -- loading ----------------------------------------------------------------------
def load_recipe(path: str | Path, command: str, *, dataset: str | None = None, overrides: list[str] = ()) -> Recipe:
    """Read, override and validate a recipe for ``command``.

    Every error is one line naming the file, the key, what was given and what is allowed.

    Raises
    ------
    NotFoundError
        No such file.
    ConfigError
        Not a UTF-8 TOML file, a file name that cannot name a run, an unknown kind, a kind of
        another command, unknown or invalid keys (a kind's own validation checks its variants).
    """
    for module in KIND_MODULES:
        importlib.import_module(module)
    path = Path(path)
    if not path.exists():
        raise NotFoundError(f"recipe {path} does not exist")
    check_name(path.stem, f"{path}: the recipe's name (its file stem)")
    data = read_toml(path, "recipe")
    data = apply_overrides(data, list(overrides))
    if dataset is not None:
        data["dataset"] = dataset
    _check_finite(data, str(path))
    kind = data.get("kind")
    if kind is None:
        raise ConfigError(f"{path}: missing key 'kind' (one of {', '.join(kinds_of(command)) or 'none yet'})")
    if not isinstance(kind, str) or kind not in _KINDS:
        raise ConfigError(f"{path}: unknown kind {kind!r}; known kinds: {', '.join(sorted(_KINDS))}")
    owner, cls = _KINDS[kind]
    if owner != command:
        raise ConfigError(f"{path}: kind {kind!r} is a recipe for `tmscal {owner}`, not `tmscal {command}`")
    recipe = validate(cls, data, str(path))
    recipe.name, recipe.path = path.stem, str(path)
    for key, rule in recipe.acceptance.items():
        parse_threshold(rule, key, path)
    return recipe


def _check_finite(value, where: str, key: str = "") -> None:
    """No NaN anywhere in a recipe (TOML writes it ``nan``): no setting or threshold means
    "not a number". Infinity is refused by the sections' own validation where it means nothing."""
    if isinstance(value, float) and math.isnan(value):
        raise ConfigError(f"{where}: key {key!r} is nan; a recipe takes numbers only (inf only where a bound may be open)")
    items = value.items() if isinstance(value, dict) else enumerate(value) if isinstance(value, list) else ()
    for k, v in items:
        _check_finite(v, where, f"{key}[{k}]" if isinstance(k, int) else f"{key}.{k}" if key else str(k))


def validate(cls: type[Recipe], data: dict, where: str) -> Recipe:
    """``cls.model_validate(data)``; a :class:`ConfigError` of one line naming ``where`` and the keys."""
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{where}: {explain(exc, cls)}") from None


# -- acceptance ---------------------------------------------------------------------
_OPS = {"<=": operator.le, "<": operator.lt, ">=": operator.ge, ">": operator.gt, "==": operator.eq, "!=": operator.ne}
_RULE = re.compile(r"^\s*(<=|>=|==|!=|<|>)\s*([-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?)\s*$")


def parse_threshold(rule: str, key: str = "", path: str | Path = "") -> tuple[str, float]:
    m = _RULE.match(str(rule))
    if not m:
        raise ConfigError(f"{path}: acceptance {key!r} = {rule!r}: expected an operator (<= < >= > == !=) and a number, e.g. \"<= 0.5\"")
    return m.group(1), float(m.group(2))


def lookup_metric(metrics: dict, dotted: str):
    """The value at a dotted path of nested ``metrics``, or KeyError."""
    node: Any = metrics
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            raise KeyError(dotted)
        node = node[part]
    return node


def check_acceptance(recipe: Recipe, metrics: dict) -> list[dict]:
    """Evaluate every acceptance rule on ``metrics``.

    Returns
    -------
    list of dict
        ``{metric, rule, value, passed}`` per rule.

    Raises
    ------
    ConfigError
        A rule names a metric the run does not produce.
    """
    out = []
    for key, rule in recipe.acceptance_rules().items():
        op, threshold = parse_threshold(rule, key, recipe.path)
        try:
            value = lookup_metric(metrics, key)
        except KeyError:
            raise ConfigError(f"{recipe.path}: acceptance names metric {key!r}, which this run does not produce") from None
        if value is not None and (not isinstance(value, (int, float)) or isinstance(value, bool)):
            raise ConfigError(f"{recipe.path}: acceptance metric {key!r} is {value!r}, not a number")
        passed = value is not None and math.isfinite(value) and bool(_OPS[op](value, threshold))
        out.append({"metric": key, "rule": rule, "value": value, "passed": passed})
    return out


def command_of(path: str | Path) -> str:
    """The command a recipe file's ``kind`` belongs to (for quickstart)."""
    for module in KIND_MODULES:
        importlib.import_module(module)
    path = Path(path)
    kind = read_toml(path, "recipe").get("kind")
    if not isinstance(kind, str) or kind not in _KINDS:
        raise ConfigError(f"{path}: unknown kind {kind!r}; known kinds: {', '.join(sorted(_KINDS))}")
    return _KINDS[kind][0]
