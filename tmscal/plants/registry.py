"""Plants by name: their models (for recipes) and their dataset makers (for ``tmscal datasets make``).

Models: :data:`PLANTS` maps a plant's name to the function building its
:class:`~tmscal.models.protocol.Model`, imported on first use.

Dataset makers: a plant that can simulate itself into a dataset registers a
:class:`DatasetMaker` with :func:`register_maker` at import of its maker module, listed in
:data:`MAKER_MODULES`. A maker declares its own options (:class:`MakerOption`: name, type,
default, help, range or choices), an optional ``check`` that validates them together before
anything is written, and ``make(options, ctx)`` returning a :class:`MadeDataset` (the dataset,
its report document, its ``summary.json`` metrics, its checks and warnings). ``tmscal datasets
make PLANT [plant options]`` builds its options from the declaration, so a new plant adds
itself without editing the command. Library form: :func:`make_dataset`.

Maker modules import only this module at the top (their plant is imported inside ``make``),
so listing the makers for ``--help`` stays cheap.
"""

from __future__ import annotations

import importlib
import inspect
import math
from dataclasses import dataclass, field
from typing import Any, Callable

from tmscal.errors import ConfigError
from tmscal.models.protocol import Model

PLANTS = {
    "thermal_mass": "tmscal.plants.thermal_mass:thermal_mass_model",
    "bev": "tmscal.plants.bev:bev_model",
    "dyno": "tmscal.plants.dyno:dyno_model",
    "dyno_greybox": "tmscal.plants.dyno:greybox_model",
    "hetv": "tmscal.plants.hetv:hetv_plant",
}

MAKER_MODULES = ("tmscal.plants.bev_maker", "tmscal.plants.dyno_maker", "tmscal.plants.hetv_maker")
"""Modules whose import registers a dataset maker (add yours here)."""

RESERVED_OPTIONS = ("dataset", "jobs", "scheduler", "force", "store", "out", "quiet", "help")
"""Options ``tmscal datasets make`` gives every plant; a maker may not declare them."""

_TYPES = (int, float, str, bool)


def _resolve(target):
    if callable(target):
        return target
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def plant_model(name: str, params: dict | None = None, options: dict | None = None) -> Model:
    """The plant ``name`` with parameters overridden by ``params``; ``options`` (structure, not
    numbers: which heat map, ...) go to the builders that take them as keywords."""
    try:
        target = PLANTS[name]
    except KeyError:
        raise ConfigError(f"unknown plant {name!r}; known plants: {', '.join(sorted(PLANTS))}") from None
    build = _resolve(target)
    if not options:
        return build(params)
    try:
        inspect.signature(build).bind(params, **options)
    except TypeError:
        known = [k for k in inspect.signature(build).parameters][1:]
        raise ConfigError(f"plant {name!r} does not take the options {sorted(options)} (it takes: {', '.join(known) or 'none'})") from None
    return build(params, **options)


# --- closed loops ---------------------------------------------------------------------------
@dataclass(frozen=True)
class PlantDraw:
    """A plant's parameters as a dataset maker draws them for ``--seed S --perturb F``.

    Attributes
    ----------
    params : dict
        The plant model's parameters.
    extras : dict
        What else the maker draws with them (the BEV's vehicle parameters, which set its loads).
    """

    params: dict
    extras: dict = field(default_factory=dict)


PARAMETER_DRAWS = {"bev": "tmscal.plants.make:plant_draw", "hetv": "tmscal.plants.hetv_make:plant_draw"}
"""Plants whose parameters can be drawn as their dataset maker draws them: ``fn(seed, perturb) -> PlantDraw``.
A closed loop's ``[plant] seed/perturb`` then plays the very plant ``datasets make PLANT --seed --perturb`` simulated."""

CYCLE_LOADS = {"bev": "tmscal.plants.make:cycle_loads", "hetv": "tmscal.plants.hetv_make:cycle_loads"}
"""Plants driven by a drive cycle: ``fn(draw, ambient, cycle=, duration_s=, shift=, aux_kW=) -> d (n_t, n_d)``,
the plant's disturbances over the cycle, computed by the same code its dataset maker uses."""


def plant_draw(name: str, seed: int = 0, perturb: float = 0.0) -> PlantDraw:
    """The parameters of plant ``name`` for a seed and perturbation (nominal at ``perturb = 0``)."""
    if name not in PARAMETER_DRAWS:
        if perturb:
            raise ConfigError(f"plant {name!r} has no parameter draw for perturb = {perturb} (plants that have one: "
                              f"{', '.join(sorted(PARAMETER_DRAWS))}); give its parameters instead")
        return PlantDraw({})
    return _resolve(PARAMETER_DRAWS[name])(seed, perturb)


def cycle_loads(name: str):
    """The function giving plant ``name``'s disturbances over a drive cycle (see :data:`CYCLE_LOADS`)."""
    try:
        return _resolve(CYCLE_LOADS[name])
    except KeyError:
        raise ConfigError(f"plant {name!r} has no drive-cycle loads (plants that have: {', '.join(sorted(CYCLE_LOADS))}); "
                          "give its disturbances as schedules (cycle kind = \"schedule\")") from None


# --- dataset makers -------------------------------------------------------------------------
@dataclass(frozen=True)
class MakerOption:
    """One option of a dataset maker: ``--<name with - for _>`` on the command line.

    Attributes
    ----------
    name : str
        The keyword the maker receives (a Python identifier).
    type : {int, float, str, bool}
        A ``bool`` option is a flag (``--ideal``), or ``--x/--no-x`` when its default is True.
    default : object
        The value when the option is not given (None: not given).
    help : str
    min, max : float, optional
        Inclusive bounds of a number.
    choices : tuple of str, optional
        The allowed values of a ``str`` option.
    """

    name: str
    type: type
    default: Any
    help: str
    min: float | None = None
    max: float | None = None
    choices: tuple[str, ...] | None = None

    def __post_init__(self):
        if not self.name.isidentifier():
            raise ValueError(f"maker option {self.name!r} is not a Python identifier")
        if self.type not in _TYPES:
            raise ValueError(f"maker option {self.name!r}: type must be one of int, float, str, bool")

    @property
    def flag(self) -> str:
        return "--" + self.name.replace("_", "-")

    def validate(self, value):
        """``value`` converted to the option's type and checked; :class:`ConfigError` naming the flag."""
        if value is None:
            return None
        t = self.type
        if t is bool:
            if not isinstance(value, bool):
                raise ConfigError(f"{self.flag}: expected true or false, got {value!r}")
            return value
        if t is int and (isinstance(value, bool) or not isinstance(value, int)):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise ConfigError(f"{self.flag}: expected a whole number, got {value!r}")
        if t is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"{self.flag}: expected a finite number, got {value!r}")
            value = float(value)
        if t is str and not isinstance(value, str):
            raise ConfigError(f"{self.flag}: expected text, got {value!r}")
        if self.min is not None and value < self.min:
            raise ConfigError(f"{self.flag}: {value!r} is below its minimum {self.min:g}")
        if self.max is not None and value > self.max:
            raise ConfigError(f"{self.flag}: {value!r} is above its maximum {self.max:g}")
        if self.choices is not None and value not in self.choices:
            raise ConfigError(f"{self.flag}: {value!r} is not one of {', '.join(self.choices)}")
        return value


@dataclass(frozen=True)
class Check:
    """A truth check of a made dataset (a heat balance that closes, ...): a failed one makes the
    run ``acceptance_failed`` (exit 1), with ``message`` as its reason."""

    name: str
    passed: bool
    message: str

    def to_dict(self) -> dict:
        return {"name": self.name, "passed": bool(self.passed), "message": self.message}


@dataclass
class MadeDataset:
    """What a maker returns.

    Attributes
    ----------
    dataset : Dataset
        Its ``provenance["command_line"]`` must be the command that reproduces it.
    document : Document
        The run's report.
    metrics : dict
        The run's ``summary.json`` metrics.
    checks : list of Check
    warnings : list of RunWarning
        Anything degraded (listed in summary.json; a degrading one makes the run ``degraded``).
    """

    dataset: Any
    document: Any
    metrics: dict
    checks: list[Check] = field(default_factory=list)
    warnings: list = field(default_factory=list)


@dataclass(frozen=True)
class MakeContext:
    """What a maker gets besides its options: the dataset's name, progress, the parallel options."""

    name: str
    progress: Any = None
    jobs: int = 1
    scheduler: str | None = None


@dataclass(frozen=True)
class DatasetMaker:
    """A plant's dataset maker.

    Attributes
    ----------
    plant : str
        ``tmscal datasets make <plant>``; also the default dataset name.
    summary : str
        One line for ``tmscal datasets make --help``.
    options : tuple of MakerOption
    make : callable or str
        ``make(options: dict, ctx: MakeContext) -> MadeDataset``, or ``"module:function"``.
    check : callable or str, optional
        ``check(options: dict) -> dict``: validates the options together (raising
        :class:`ConfigError`) and may normalise them; runs before anything is written.
    description : str
        The long help (default: ``summary``).
    seed_option : str, optional
        The option recorded as the run's ``seed`` in summary.json.
    """

    plant: str
    summary: str
    options: tuple[MakerOption, ...]
    make: Callable | str
    check: Callable | str | None = None
    description: str = ""
    seed_option: str | None = "seed"

    def __post_init__(self):
        names = [o.name for o in self.options]
        clash = sorted(set(names) & set(RESERVED_OPTIONS))
        if clash:
            raise ValueError(f"maker {self.plant!r}: options {clash} are reserved for every maker")
        if len(set(names)) != len(names):
            raise ValueError(f"maker {self.plant!r}: an option is declared twice in {names}")

    def resolve(self, values: dict | None = None) -> dict:
        """All options: ``values`` over the defaults, each validated, then :attr:`check`.

        Raises
        ------
        ConfigError
            An unknown option, a value of the wrong type or out of range, or what ``check`` refuses.
        """
        values = dict(values or {})
        by_name = {o.name: o for o in self.options}
        unknown = sorted(set(values) - set(by_name))
        if unknown:
            raise ConfigError(f"datasets make {self.plant}: unknown option(s) {unknown}; known: {', '.join(by_name)}")
        opts = {o.name: o.validate(values.get(o.name, o.default)) for o in self.options}
        return _resolve(self.check)(opts) if self.check is not None else opts

    def run(self, options: dict, ctx: MakeContext) -> MadeDataset:
        """Make the dataset from resolved ``options`` (see :meth:`resolve`)."""
        made = _resolve(self.make)(options, ctx)
        if "command_line" not in made.dataset.provenance:
            raise ValueError(f"maker {self.plant!r} returned a dataset without provenance['command_line']")
        return made


_MAKERS: dict[str, DatasetMaker] = {}


def register_maker(maker: DatasetMaker) -> DatasetMaker:
    """Register ``maker`` under its plant's name (a second registration of a name is an error)."""
    if maker.plant in _MAKERS and _MAKERS[maker.plant] is not maker:
        raise ValueError(f"a dataset maker for plant {maker.plant!r} is registered already")
    _MAKERS[maker.plant] = maker
    return maker


def dataset_makers() -> dict[str, DatasetMaker]:
    """Every registered maker by plant name (imports :data:`MAKER_MODULES`)."""
    for module in MAKER_MODULES:
        importlib.import_module(module)
    return dict(sorted(_MAKERS.items()))


def dataset_maker(plant: str) -> DatasetMaker:
    """The maker of ``plant``; :class:`ConfigError` listing the known ones."""
    makers = dataset_makers()
    if plant not in makers:
        raise ConfigError(f"unknown plant {plant!r}; datasets can be made from: {', '.join(makers)}")
    return makers[plant]


def make_dataset(plant: str, *, name: str | None = None, progress=None, jobs: int = 1, scheduler: str | None = None,
                 **options) -> MadeDataset:
    """Library form of ``tmscal datasets make PLANT``: resolve ``options``, make the dataset (not saved)."""
    maker = dataset_maker(plant)
    opts = maker.resolve(options)
    return maker.run(opts, MakeContext(name or plant, progress, jobs, scheduler))
