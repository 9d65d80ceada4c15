"""The ``kind = "grnn"`` recipe of ``tmscal identify``: a static map fitted by a GRNN (seed eq. S15).

::

    kind = "grnn"
    dataset = "hetv-bench"        # a dataset whose cases are points (or any dataset: every sample is a point)
    [channels]                    # inputs (default: the dataset's inputs and disturbances), outputs
    [split]                       # fractions of the cases, seeded by the recipe's seed, stratified by attributes
    [grnn]                        # sigma, select ("per_dimension" | "one" | "none"), per_output, sigma_bounds
    [evaluate]                    # datasets = [...]: other datasets the fitted GRNN is tested on
    [[compare]]                   # variants (name, set = {"grnn.select" = "none"}) fitted on the same split
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from tmscal.recipes import CompareSpec, Recipe, Section, register


class PointSplit(Section):
    fractions: tuple[float, float, float] = (0.6, 0.2, 0.2)
    stratify: list[str] = Field(default_factory=list, description="case attributes split alike")

    @field_validator("fractions")
    @classmethod
    def _sum_to_one(cls, v):
        if any(f <= 0 for f in v) or abs(sum(v) - 1.0) > 1e-9:
            raise ValueError(f"split fractions must be three positive numbers summing to 1, got {list(v)}")
        return v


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


class PointEvaluate(Section):
    datasets: list[str] = Field(default_factory=list, description="other datasets to test the fitted GRNN on")


@register("grnn", "identify")
class GRNNRecipe(Recipe):
    split: PointSplit = Field(default_factory=PointSplit)
    grnn: GRNNSpec = Field(default_factory=GRNNSpec)
    evaluate: PointEvaluate = Field(default_factory=PointEvaluate)
    compare: list[CompareSpec] = Field(default_factory=list)
