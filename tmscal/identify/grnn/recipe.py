"""The ``kind = "grnn"`` recipe of ``tmscal identify``: a static map fitted by a GRNN (seed eq. S15).

::

    kind = "grnn"
    dataset = "hetv-bench"        # a dataset whose cases are points (or any dataset: every sample is a point)
    [channels]                    # inputs (default: the dataset's inputs and disturbances), outputs
    [split]                       # fractions of the cases, seeded by the recipe's seed, stratified by attributes; subset
    [grnn]                        # sigma, select ("per_dimension" | "one" | "none"), per_output, sigma_bounds
    [evaluate]                    # datasets = [...]: other datasets the fitted GRNN is tested on
    [[compare]]                   # variants (name, set = {"grnn.select" = "none"}) fitted on the same split

The recipe is an identify recipe (:class:`~tmscal.identify.spec.IdentifyRecipe`: the shared
``[split]``, ``[evaluate]`` and ``[[compare]]``); what only time series have (``[filter]``,
``[derivatives]``, ``[[ladder]]``, ``split.by = "time"``, ``split.refit = false``,
``evaluate.initial_state``) is refused: a point has no time axis, and σ is always chosen and
the centres taken on train + validation.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from tmscal.identify.spec import DerivativeSpec, EvaluateSpec, FilterSpec, IdentifyRecipe
from tmscal.recipes import Section, register


class GRNNSpec(Section):
    sigma: float | list[float] = Field(default=0.13, description="σ in standard deviations of each input: the fixed "
                                       "value with select = \"none\", the start otherwise (Table S2: 0.13)")
    select: Literal["per_dimension", "one", "none"] = "per_dimension"
    per_output: bool = Field(default=False, description="a σ vector per output instead of one kernel for all outputs")
    sigma_bounds: tuple[float, float] = (1e-3, 1e3)
    max_iter: int = Field(default=200, ge=1)
    loo_points: int | None = Field(default=5000, ge=3, description="choose σ on at most this many of the fitting points "
                                   "(a seeded subsample; every point stays a centre): the search costs n² per evaluation")

    @field_validator("sigma")
    @classmethod
    def _positive(cls, v):
        values = v if isinstance(v, list) else [v]
        if not values or any(s <= 0 for s in values):
            raise ValueError(f"sigma must be positive, got {v}")
        return v


_POINTS = "a GRNN's data are points, not time series"


@register("grnn", "identify")
class GRNNRecipe(IdentifyRecipe):
    grnn: GRNNSpec = Field(default_factory=GRNNSpec)

    @model_validator(mode="after")
    def _points_only(self):
        refused = [what for what, given in (
            ("[filter]", self.filter != FilterSpec()), ("[derivatives]", self.derivatives != DerivativeSpec()),
            ("[[ladder]]", bool(self.ladder)), ('split.by = "time"', self.split.by != "case"),
            ("split.refit = false", not self.split.refit),
            ("evaluate.initial_state", self.evaluate.initial_state != EvaluateSpec().initial_state)) if given]
        if refused:
            raise ValueError(f"kind \"grnn\" takes no {', '.join(refused)}: {_POINTS} (σ is chosen by leave-one-out "
                             "on train + validation, whose points are the centres)")
        return self
