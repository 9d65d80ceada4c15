"""The closed loop's objective: what a model-based controller minimises and what a run is scored by.

One stage cost, per second of the cycle::

    ℓ = Σ_i w_i · (y_i − r_i)²  +  Σ_j e_j · y_j

with ``track = {y_i: w_i}`` (each tracked output against its reference, weight per unit² per s)
and ``energy = {y_j: e_j}`` (outputs that are powers, priced per kW·s = kJ). A run's ``cost`` is
``Σ_k ℓ_k · dt`` over the cycle on the plant's true outputs; model-based controllers minimise the
same ``ℓ`` on their model's outputs over their horizon, plus what is their own (input-move
penalty, terminal cost, slack on limits).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmscal.errors import ConfigError


@dataclass(frozen=True)
class Objective:
    """Stage cost weights by output name (see the module docstring).

    Attributes
    ----------
    track : dict of str to float
        Weight of ``(y − r)²`` per tracked output (per unit² per s).
    energy : dict of str to float
        Price of each power output (per kW·s).
    """

    track: dict = field(default_factory=dict)
    energy: dict = field(default_factory=dict)

    def __post_init__(self):
        for what, table in (("track", self.track), ("energy", self.energy)):
            bad = {k: v for k, v in table.items() if not np.isfinite(v) or v < 0}
            if bad:
                raise ConfigError(f"cost.{what}: weights must be finite and >= 0, got {bad}")

    @property
    def outputs(self) -> list[str]:
        return list(dict.fromkeys([*self.track, *self.energy]))

    def stage(self, y: dict, r: dict) -> np.ndarray:
        """``ℓ`` per sample from outputs ``y[name]`` (n,) and references ``r[name]`` (n,), numpy."""
        total = 0.0
        for name, w in self.track.items():
            total = total + w * (np.asarray(y[name]) - np.asarray(r[name])) ** 2
        for name, e in self.energy.items():
            total = total + e * np.asarray(y[name])
        return np.asarray(total, dtype=float)

    def parts(self, y: dict, r: dict, dt: float) -> dict:
        """``{"tracking": …, "energy": …}``: the two sums of ``ℓ·dt`` over the samples."""
        track = sum((w * np.sum((np.asarray(y[n]) - np.asarray(r[n])) ** 2) for n, w in self.track.items()), 0.0)
        energy = sum((e * np.sum(np.asarray(y[n])) for n, e in self.energy.items()), 0.0)
        return {"tracking": float(track * dt), "energy": float(energy * dt)}
