"""Metrics of a closed-loop run, named in the recipe.

A recipe's ``[metrics.NAME]`` tables define what a run reports per controller and condition,
on the plant's **true** outputs (noise-free, recomputed from its states), e.g.::

    [metrics.battery_rmse_K]
    kind = "rmse"            # to the output's reference
    output = "T_1"

    [metrics.s_above_35C_after_300s]
    kind = "time_above"
    output = "T_1"
    limit = 35.0
    from_s = 300

    [metrics.pump_energy_kJ]
    kind = "energy"          # ∫ Σ outputs dt: powers in kW give kJ
    outputs = ["Pel_ED", "Pel_Bat"]

Kinds: ``rmse`` (to the reference), ``time_above`` / ``time_below`` (s beyond ``limit``),
``final``, ``max``, ``min``, ``mean``, ``range`` (max − min in the window: a fixed-window
fluctuation), ``energy``, and on inputs ``sum_abs_du`` (Σ|Δu|, summed over ``inputs`` when several
are named; ``normalised = true`` counts each in shares of its range) and ``time_saturated`` (s at
either bound of the plant's input box). Every kind takes a window ``from_s`` … ``to_s`` (s from the
cycle's start, both ends included) and a ``scale`` the value is multiplied by (a unit: ``1/3600``
turns kJ into kWh). Time integrals use the loop's zero-order hold: sample ``i`` holds over
``[t_i, t_{i+1})``.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import model_validator

from tmscal.errors import ConfigError
from tmscal.recipes import Section

KINDS = ("rmse", "time_above", "time_below", "final", "max", "min", "mean", "range", "energy", "sum_abs_du", "time_saturated")


class MetricSpec(Section):
    """One ``[metrics.NAME]`` table (see the module docstring)."""

    kind: Literal[KINDS]
    output: str | None = None
    outputs: list[str] | None = None
    input: str | None = None
    inputs: list[str] | None = None
    normalised: bool = False
    scale: float = 1.0
    limit: float | None = None
    from_s: float = 0.0
    to_s: float | None = None
    description: str = ""

    @model_validator(mode="after")
    def _fields(self):
        if self.kind == "energy":
            if not self.outputs:
                raise ValueError("kind 'energy' needs outputs = [...] (powers in kW)")
        elif self.kind in ("sum_abs_du", "time_saturated"):
            if bool(self.input) == bool(self.inputs):
                raise ValueError(f"kind {self.kind!r} needs input = NAME or inputs = [...]")
        elif not self.output:
            raise ValueError(f"kind {self.kind!r} needs output = NAME")
        if self.kind in ("time_above", "time_below") and self.limit is None:
            raise ValueError(f"kind {self.kind!r} needs limit = VALUE")
        if self.to_s is not None and self.to_s <= self.from_s:
            raise ValueError(f"to_s = {self.to_s} must be after from_s = {self.from_s}")
        return self


def check_metrics(specs: dict, output_names, input_names, reference_names, where: str) -> None:
    """:class:`ConfigError` for a metric naming a signal the plant (or the cycle's references) lacks."""
    for name, m in specs.items():
        for out in [m.output] + list(m.outputs or []):
            if out is not None and out not in output_names:
                raise ConfigError(f"{where}: metric {name!r} names output {out!r}, not one of the plant's {list(output_names)}")
        for inp in [m.input] + list(m.inputs or []):
            if inp is not None and inp not in input_names:
                raise ConfigError(f"{where}: metric {name!r} names input {inp!r}, not one of the plant's {list(input_names)}")
        if m.kind == "rmse" and m.output not in reference_names:
            raise ConfigError(f"{where}: metric {name!r} is an RMSE to the reference of {m.output!r}, which has none "
                              f"(references: {list(reference_names)})")


def evaluate(spec: MetricSpec, t: np.ndarray, y: dict, u: dict, r: dict, u_bounds: dict) -> float | None:
    """The value of one metric (times its ``scale``); None when its window holds no sample."""
    value = _evaluate(spec, t, y, u, r, u_bounds)
    return None if value is None else value * spec.scale


def _evaluate(spec: MetricSpec, t: np.ndarray, y: dict, u: dict, r: dict, u_bounds: dict) -> float | None:
    t = np.asarray(t, dtype=float)
    dt = np.r_[np.diff(t), 0.0]
    sel = (t >= spec.from_s) & (t <= (spec.to_s if spec.to_s is not None else np.inf))
    if not sel.any():
        return None
    k = spec.kind
    if k == "energy":
        power = sum(np.asarray(y[n], dtype=float) for n in spec.outputs)
        return float(np.sum(power[sel] * dt[sel]))
    if k in ("sum_abs_du", "time_saturated"):
        total = 0.0
        for name in [spec.input] if spec.input else spec.inputs:
            v = np.asarray(u[name], dtype=float)[sel]
            lo, hi = u_bounds[name]
            span = hi - lo
            if k == "sum_abs_du":
                total += float(np.sum(np.abs(np.diff(v)))) / (span if spec.normalised else 1.0)
            else:
                at = (v <= lo + 1e-6 * span) | (v >= hi - 1e-6 * span)
                total += float(np.sum(dt[sel][at]))
        return total
    v = np.asarray(y[spec.output], dtype=float)[sel]
    if k == "rmse":
        return float(np.sqrt(np.mean((v - np.asarray(r[spec.output], dtype=float)[sel]) ** 2)))
    if k == "time_above":
        return float(np.sum(dt[sel][v > spec.limit]))
    if k == "time_below":
        return float(np.sum(dt[sel][v < spec.limit]))
    return float({"final": v[-1], "max": v.max(), "min": v.min(), "mean": v.mean(), "range": v.max() - v.min()}[k])
