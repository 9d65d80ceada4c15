"""Plants by name, imported on first use."""

from __future__ import annotations

import importlib

from tmscal.errors import ConfigError
from tmscal.models.protocol import Model

PLANTS = {
    "thermal_mass": "tmscal.plants.thermal_mass:thermal_mass_model",
    "bev": "tmscal.plants.bev:bev_model",
}


def plant_model(name: str, params: dict | None = None) -> Model:
    """The plant ``name`` with parameters overridden by ``params``."""
    try:
        target = PLANTS[name]
    except KeyError:
        raise ConfigError(f"unknown plant {name!r}; known plants: {', '.join(sorted(PLANTS))}") from None
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)(params)
