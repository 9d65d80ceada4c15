"""Designed excitation of the BEV plant: configurations and random piecewise-constant actuator settings.

A configuration is a valve mode: a range per actuator. Within a case every actuator holds a
random level drawn uniformly from its range for a random time of 30–300 s, then jumps to the
next, each actuator on its own schedule (so that no two inputs move together and each one's
effect can be told apart).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.plants.bev import ACTUATORS, N_MAX

HOLD_S = (30.0, 300.0)
"""Range of the hold time of one actuator setting, s."""


@dataclass(frozen=True)
class Configuration:
    """A valve mode: ``ranges[name] = (low, high)`` for each of :data:`~tmscal.plants.bev.ACTUATORS`."""

    name: str
    description: str
    ranges: dict

    def levels(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds, shape (5,) each, in the order of the actuators."""
        return np.array([self.ranges[a][0] for a in ACTUATORS]), np.array([self.ranges[a][1] for a in ACTUATORS])


_PUMPS = {"P_ED": (1200.0, N_MAX), "P_Bat": (1200.0, N_MAX)}
CONFIGURATIONS = (
    Configuration(
        "radiator",
        "ED circuit on the radiator, battery circuit passive (chiller bypassed), circuits apart",
        {"V1": (0.5, 1.0), "V2": (0.0, 0.1), "V3": (0.0, 0.0), **_PUMPS},
    ),
    Configuration(
        "chiller",
        "battery circuit through the chiller, ED circuit on the radiator, circuits apart",
        {"V1": (0.3, 1.0), "V2": (0.4, 1.0), "V3": (0.0, 0.0), **_PUMPS},
    ),
    Configuration(
        "warmup",
        "radiator and chiller bypassed: both circuits keep their heat, circuits apart",
        {"V1": (0.0, 0.03), "V2": (0.0, 0.1), "V3": (0.0, 0.0), **_PUMPS},
    ),
    Configuration(
        "heat_pumping",
        "coupling exchanger open: drive heat reaches the battery circuit, where the chiller "
        "(heat-pump evaporator) harvests it; radiator mostly bypassed",
        {"V1": (0.0, 0.3), "V2": (0.0, 0.5), "V3": (0.5, 1.0), **_PUMPS},
    ),
)
BY_NAME = {c.name: c for c in CONFIGURATIONS}


def piecewise_constant(n_t: int, low: float, high: float, rng: np.random.Generator, dt: float = 1.0) -> np.ndarray:
    """Random levels in ``[low, high]`` held for random times in :data:`HOLD_S`, shape (n_t,)."""
    out = np.empty(n_t)
    k = 0
    while k < n_t:
        hold = int(round(rng.uniform(*HOLD_S) / dt))
        out[k : k + hold] = rng.uniform(low, high)
        k += hold
    return out


def actuator_settings(config: Configuration, n_t: int, rng: np.random.Generator, dt: float = 1.0) -> np.ndarray:
    """Commands for one case, shape (n_t, 5), columns in the order of :data:`~tmscal.plants.bev.ACTUATORS`."""
    lo, hi = config.levels()
    return np.column_stack([piecewise_constant(n_t, a, b, rng, dt) for a, b in zip(lo, hi)])
