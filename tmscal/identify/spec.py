"""The recipe sections every identify kind shares, and their base recipe.

An identify recipe has the data's preprocessing (``[filter]``, ``[derivatives]``), the
``[split]`` into train / validation / test (with the refit on train + validation), the
``[evaluate]`` datasets and where free runs start, the ``[[ladder]]`` of structures chosen on
validation and the ``[[compare]]`` variants beside the recipe. A kind's recipe class derives
from :class:`IdentifyRecipe` and adds its own sections.

Settings that are times or sample counts may be ``"auto"`` (:data:`AUTO`), read from the data's
scales (:mod:`tmscal.identify.scales`) by the kind.
"""

from __future__ import annotations

import copy
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator, model_validator

from tmscal.recipes import Recipe, Section, set_dotted

AUTO = Literal["auto"]
"""A setting read from the data's scales (:mod:`tmscal.identify.scales`)."""


class FilterSpec(Section):
    kind: Literal["none", "forward", "centred"] = "none"
    window: int | AUTO = Field(default=1, description="samples averaged, or \"auto\": about a tenth of the fastest time constant")
    channels: list[str] | None = Field(default=None, description="default: states and outputs")

    @model_validator(mode="after")
    def _odd_centred(self):
        if self.window != "auto" and self.window < 1:
            raise ValueError(f"filter.window must be >= 1 or \"auto\", got {self.window}")
        if self.kind == "centred" and self.window != "auto" and self.window % 2 == 0:
            raise ValueError(f"a centred moving average needs an odd window, got {self.window}")
        return self


class DerivativeSpec(Section):
    method: Literal["central", "smoothed_fd", "spline", "spectral"] = "central"
    options: dict[str, Any] = Field(default_factory=dict)


class SplitSpec(Section):
    by: Literal["case", "time"] = "case"
    fractions: tuple[float, float, float] = (0.6, 0.2, 0.2)
    stratify: list[str] = Field(default_factory=lambda: ["configuration", "climate"])
    subset: int | None = Field(default=None, ge=3, description="use only this many cases, spread over the stratify groups "
                                                              "(a quick run on part of a large dataset)")
    refit: bool = Field(default=True, description="after selection on validation, fit the chosen structure again on "
                                                  "train + validation; test stays untouched")

    @field_validator("fractions")
    @classmethod
    def _sum_one(cls, v):
        if any(f <= 0 for f in v) or abs(sum(v) - 1) > 1e-9:
            raise ValueError(f"split fractions must be three positive numbers summing to 1, got {list(v)}")
        return v


class CompareSpec(Section):
    """A variant of the recipe: ``--set``-style overrides, fitted on the same split."""

    name: str
    set: dict[str, Any] = Field(default_factory=dict, description="dotted key -> value, as --set")


class LadderSpec(CompareSpec):
    """A structure of the ladder: overrides of the recipe, chosen among the rungs on validation."""


class EvaluateSpec(Section):
    datasets: list[str] = Field(default_factory=list, description="other datasets to free-run the final model on")
    initial_state: Literal["filtered", "raw"] = Field(
        default="filtered", description="where every free run starts: the piece's first filtered sample, or its first raw one")


class IdentifyRecipe(Recipe):
    """The base of every ``tmscal identify`` recipe kind."""

    filter: FilterSpec = Field(default_factory=FilterSpec)
    derivatives: DerivativeSpec = Field(default_factory=DerivativeSpec)
    split: SplitSpec = Field(default_factory=SplitSpec)
    evaluate: EvaluateSpec = Field(default_factory=EvaluateSpec)
    ladder: list[LadderSpec] = Field(default_factory=list, description="structures tried, the best on validation wins")
    compare: list[CompareSpec] = Field(default_factory=list)

    @model_validator(mode="after")
    def _variants_valid(self):
        """Every ``[[ladder]]`` and ``[[compare]]`` variant is a valid recipe (a typo fails here, not mid-run)."""
        for what, items in (("ladder", self.ladder), ("compare", self.compare)):
            for v in items:
                try:
                    self.variant(v.set, f"[[{what}]] {v.name!r}", keep_ladder=what == "compare")
                except ValidationError as exc:
                    errs = "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in exc.errors())
                    raise ValueError(f"[[{what}]] {v.name!r} sets an invalid recipe: {errs}") from None
        return self

    def variant(self, sets: dict, what: str = "variant", *, keep_ladder: bool = False) -> "IdentifyRecipe":
        """This recipe with dotted overrides, without its comparisons, evaluation datasets and
        acceptance (and without its ladder, unless ``keep_ladder``: a comparison varies the
        whole recipe, a ladder rung is one structure of it).

        Raises
        ------
        pydantic.ValidationError
            The overrides make an invalid recipe.
        """
        data = copy.deepcopy(self.model_dump(mode="json", exclude={"compare", "acceptance"}))
        data["evaluate"] = {"initial_state": self.evaluate.initial_state}
        if not keep_ladder:
            data["ladder"] = []
        for key, value in sets.items():
            set_dotted(data, key, value, f"{what}: {key}")
        out = type(self).model_validate({**data, "compare": []})
        out.name, out.path = self.name, self.path
        return out

    def compared(self, variant: CompareSpec) -> "IdentifyRecipe":
        """The whole recipe again with a ``[[compare]]`` variant's overrides (its ladder kept),
        named ``<recipe>:<variant>``."""
        out = self.variant(variant.set, f"[[compare]] {variant.name!r}", keep_ladder=True)
        out.name = f"{self.name}:{variant.name}"
        return out
