"""Plant parameter tables: their nominal values, parameter vectors and seeded perturbations.

A plant's parameters are a table ``name -> (nominal value, unit, description)`` in the order of
its parameter vector ``p``; a perturbed plant (``--perturb F``) scales them by seeded factors.
"""

from __future__ import annotations

import numpy as np

from tmscal.errors import ConfigError


def nominal(table: dict) -> dict[str, float]:
    """The nominal value of every parameter of ``table``, by name."""
    return {k: v[0] for k, v in table.items()}


def vector(table: dict, params: dict | None, plant: str) -> np.ndarray:
    """``p`` of shape (len(table),): the nominal values with ``params`` (by name) overriding them.

    Raises
    ------
    ConfigError
        ``params`` names a parameter ``table`` does not have (the message names ``plant``).
    """
    merged = nominal(table)
    unknown = set(params or {}) - set(merged)
    if unknown:
        raise ConfigError(f"unknown {plant} plant parameters {sorted(unknown)}; known: {', '.join(table)}")
    merged.update(params or {})
    return np.array([merged[k] for k in table], dtype=float)


def perturbed(params: dict[str, float], F: float, rng: np.random.Generator, *, fixed=frozenset(),
              efficiencies: bool = False) -> dict[str, float]:
    """Every parameter not in ``fixed`` scaled by its own factor drawn uniformly from ``[1 − F, 1 + F]``.

    Factors are drawn in the dict's order, one per parameter (``fixed`` ones too), so the same
    ``rng`` state gives the same plant. With ``efficiencies`` an efficiency (a name starting
    ``eta``) has its loss ``1 − η`` scaled instead, so it stays below 1.

    Raises
    ------
    ConfigError
        ``F`` outside ``[0, 1)``.
    """
    if not 0.0 <= F < 1.0:
        raise ConfigError(f"perturbation F must be in [0, 1), got {F}")
    factors = rng.uniform(1.0 - F, 1.0 + F, size=len(params))

    def one(k, v, f):
        if k in fixed:
            return v
        return float(1 - (1 - v) * f) if efficiencies and k.startswith("eta") else float(v * f)

    return {k: one(k, v, f) for (k, v), f in zip(params.items(), factors)}
