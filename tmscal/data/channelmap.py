"""The channel map: which source columns become which channels, in which units and roles.

A channel map is a TOML file::

    [source]                      # optional
    columns = ["t", "u", "y"]     # a headerless .dat file's columns, in order
    dt = 2.0                      # sampling step in s, when no channel has role "time"

    [channels.T_out]              # the canonical channel name
    source = "T_out_degF"         # the source column (default: the channel name)
    unit = "degC"                 # the channel's unit; stored in its quantity's canonical unit
    source_unit = "degF"          # optional: the unit the source records (else the file's, else `unit`)
    role = "output"               # time, case, state, input, disturbance or output
    difference = false            # a temperature difference: no 273.15 offset
    interpolation = "linear"      # or "hold" (default: hold for inputs, linear otherwise)

    [cases.run_07]                # a source file's name or stem, or a case-column value
    configuration = "heat pump"
    climate = "cold"

Unknown keys are errors naming the key and the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from tmscal.data import units as U
from tmscal.errors import ConfigError, UnitError
from tmscal.tomlfiles import explain, read_toml

ROLES = ("time", "case", "state", "input", "disturbance", "output")
Attribute = str | int | float | bool


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class ChannelSpec(_Strict):
    """One ``[channels.NAME]`` table."""

    source: str | None = None
    unit: str | None = None
    source_unit: str | None = None
    role: Literal["time", "case", "state", "input", "disturbance", "output"]
    difference: bool = False
    interpolation: Literal["hold", "linear"] | None = None


class SourceSpec(_Strict):
    """The ``[source]`` table: what a file does not say about itself."""

    columns: list[str] | None = None
    dt: float | None = Field(default=None, gt=0)


class ChannelMap(_Strict):
    """A parsed, checked channel map.

    Attributes
    ----------
    channels : dict of str to ChannelSpec
        In file order; the key is the canonical channel name.
    source : SourceSpec
    cases : dict of str to dict
        Attributes per case key (file name, file stem or case-column value).
    path : str or None
        The file it was read from, for messages.
    """

    source: SourceSpec = SourceSpec()
    channels: dict[str, ChannelSpec]
    cases: dict[str, dict[str, Attribute]] = {}
    path: str | None = Field(default=None, exclude=True)

    @model_validator(mode="after")
    def _roles(self):
        for name, spec in self.channels.items():
            if spec.role not in ("time", "case") and (name in ("case", "t") or not name.strip()):
                raise ValueError(f"channel name {name!r} is reserved for the dataset's own columns; choose another")
        for role in ("time", "case"):
            named = [n for n, c in self.channels.items() if c.role == role]
            if len(named) > 1:
                raise ValueError(f"only one channel may have role {role!r}; {', '.join(named)} do")
        for attrs in self.cases.values():
            if "label" in attrs:
                raise ValueError("a case's label is its file stem or case-column value; 'label' is not an attribute")
        return self

    # -- derived ----------------------------------------------------------------
    def source_of(self, name: str) -> str:
        return self.channels[name].source or name

    def with_role(self, role: str) -> str | None:
        """The channel name with ``role`` (``time`` or ``case``), or None."""
        return next((n for n, c in self.channels.items() if c.role == role), None)

    def signal_names(self) -> list[str]:
        """The channels that become dataset columns (every role but time and case)."""
        return [n for n, c in self.channels.items() if c.role not in ("time", "case")]

    def interpolation_of(self, name: str) -> str:
        spec = self.channels[name]
        return spec.interpolation or ("hold" if spec.role == "input" else "linear")


def check_units(cmap: ChannelMap) -> None:
    """Every declared unit is allowed, and each ``source_unit`` measures its channel's quantity.

    Raises
    ------
    UnitError
        Naming the map file and the channel.
    """
    for name, spec in cmap.channels.items():
        where = f"{cmap.path or 'channel map'}: channel {name!r}"
        if spec.role == "case":
            continue
        for key in ("unit", "source_unit"):
            symbol = getattr(spec, key)
            if symbol is None:
                continue
            try:
                U.lookup(symbol)
            except UnitError as exc:
                raise UnitError(f"{where}: {key}: {exc}") from None
        if spec.role == "time":
            for symbol in (spec.unit, spec.source_unit):
                if symbol is not None and U.quantity_of(symbol) != "time":
                    raise UnitError(f"{where}: the time channel's unit {symbol!r} is not a time unit (s, min, h)")
        if spec.unit is not None and spec.source_unit is not None:
            try:
                U.check_same_quantity(spec.source_unit, spec.unit)
            except UnitError as exc:
                raise UnitError(f"{where}: {exc}") from None
        if spec.difference and spec.unit is not None and U.quantity_of(spec.unit) != "temperature":
            raise UnitError(f"{where}: difference = true is for temperatures, but {spec.unit!r} is not one")


def load(path: str | Path) -> ChannelMap:
    """Read and check a channel-map TOML file.

    Raises
    ------
    ConfigError
        Not TOML, an unknown key, a wrong type or value (naming the key and the file).
    UnitError
        A unit outside the allow-list, or a ``source_unit`` of another quantity than ``unit``.
    """
    path = Path(path)
    return from_dict(read_toml(path, "channel map"), path=str(path))


def from_dict(data: dict, *, path: str | None = None) -> ChannelMap:
    """A :class:`ChannelMap` from parsed TOML (see :func:`load`)."""
    if "path" in data:
        raise ConfigError(f"{path or 'channel map'}: unknown key 'path'")
    try:
        cmap = ChannelMap(**data, path=path)
    except ValidationError as exc:
        raise ConfigError(f"{path or 'channel map'}: {explain(exc, ChannelMap)}") from None
    check_units(cmap)
    return cmap
