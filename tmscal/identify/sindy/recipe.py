"""The ``kind = "sindy"`` recipe of ``tmscal identify``: every step of the pipeline, selectable.

The sections every identify kind has (``[filter]``, ``[derivatives]``, ``[split]``,
``[evaluate]``, ``[[ladder]]``, ``[[compare]]``) come from :class:`~tmscal.identify.spec.IdentifyRecipe`;
the rest are SINDy's own.

Sections (all optional except what the dataset cannot supply)::

    kind = "sindy"
    dataset = "bev"
    [channels]        states / inputs / disturbances / outputs (default: the dataset's roles)
    [filter]          moving average: kind "none" | "forward" (eq. 3.2) | "centred", window
    [scaling]         zscore (eq. 3.3), rescale per channel, normalize_columns
    [derivatives]     method "central" | "smoothed_fd" | "spline" | "spectral", options
    [library]         polynomial degree (0-2) over [x, u, d], inverse terms, term families
    [output_library]  the same for the algebraic outputs y = g(x, u, d)
    [optimizer]       "stlsq" with a λ sweep (thresholds), or "lasso"
    [split]           by "case" (stratified 60/20/20) or "time" (leading part to fit)
    [refine]          simulation-error refinement on training segments
    [input_lags]      first-order actuator lags of the inputs, chosen on validation
    [input_filters]   first-order filtered copies of the inputs as extra inputs (a memory)
    [latent]          unmeasured states driven by the inputs, fitted on free-run error (a ladder rung)
    [stability]       contraction constraints on the state equations (opt-in)
    [models]          "global", "per_configuration" or both (chosen on validation)
    [structure]       fixed linear relations among outputs, correlation, state reduction
    [[ladder]]        structures (``--set``-style overrides) tried on validation; the best is refitted
    [[compare]]       variants of this recipe (``--set``-style overrides) fitted on the same split
    [evaluate]        other datasets to free-run the final model on, and where free runs start

Settings that are times or sample counts (filter.window, derivatives.options.window_length,
refine.segment_s and n_segments, input_lags.grid_s, input_filters.tau_s) may be ``"auto"``: read from the data's
scales (:mod:`tmscal.identify.scales`).

Thresholds: with ``normalize_columns`` (default) each library column is divided by its norm
``‖θ_j‖ = √N·rms(θ_j)``, and with ``normalize_targets`` (default) each target by its rms, so
a threshold ``c`` of the recipe means "drop a term whose contribution has an rms below ``c``
times the target's rms"; the λ handed to STLSQ is ``c·√N`` (pysindy's ``normalize_columns``
convention, which scales with √N) and is reported beside ``c``.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from tmscal.identify.spec import AUTO, IdentifyRecipe
from tmscal.recipes import Section


class RescaleSpec(Section):
    factor: float | None = None
    offset: float = 0.0
    unit: str | None = Field(default=None, description="target unit; with factor None, derived from the channel's unit")

    @model_validator(mode="after")
    def _factor_or_unit(self):
        if self.factor is None and self.unit is None:
            raise ValueError("a rescale needs a factor (with the unit it yields) or a target unit")
        if self.factor is not None and self.factor == 0:
            raise ValueError("a rescale factor must be nonzero")
        return self


class ScalingSpec(Section):
    zscore: bool = False
    rescale: dict[str, RescaleSpec] = Field(default_factory=dict)
    normalize_columns: bool = True
    normalize_targets: bool = True


class InverseSpec(Section):
    vars: list[str]
    offset: float | None = None
    floor: float | None = None


class LibrarySpec(Section):
    degree: int = Field(default=2, ge=0, le=2)
    vars: list[str] | None = Field(default=None, description="variables of the polynomial terms; default all of x, u, d")
    include_bias: bool = True
    inverse: list[InverseSpec] = Field(default_factory=list)
    families: list[dict[str, Any]] = Field(default_factory=list)


class OptimizerSpec(Section):
    method: Literal["stlsq", "lasso"] = "stlsq"
    thresholds: list[float] = Field(default_factory=lambda: [0.002, 0.005, 0.01, 0.02, 0.05])
    alpha: float = Field(default=0.05, ge=0)
    max_iter: int = Field(default=20, ge=1)

    @field_validator("thresholds")
    @classmethod
    def _positive(cls, v):
        if not v or any(not x > 0 for x in v):
            raise ValueError("thresholds must be a non-empty list of positive numbers")
        return sorted(v)


class InputLagsSpec(Section):
    channels: list[str] | Literal["all"] = Field(
        default_factory=list,
        description="inputs read through a first-order actuator lag tau*z' = u - z (exact for held commands), "
                    "each tau chosen from grid_s; \"all\": every input",
    )
    grid_s: list[float] | AUTO = Field(
        default_factory=lambda: [0.25 * k for k in range(21)],
        description="time constants (s) tried per channel; each is chosen by the least-squares fit of the output "
                    "equations (the state equations without outputs) on training data, scored on validation; "
                    "\"auto\": 0 and eight from the step to twice the slowest time constant",
    )
    fixed: dict[str, float] = Field(default_factory=dict, description="inputs with a given time constant (s), not chosen")
    sweeps: int = Field(default=2, ge=1, description="coordinate-descent passes over the channels")

    @field_validator("grid_s")
    @classmethod
    def _grid(cls, v):
        if v == "auto":
            return v
        if not v or any(not (np.isfinite(t) and t >= 0) for t in v):
            raise ValueError("input_lags.grid_s must be a non-empty list of time constants >= 0, or \"auto\"")
        return sorted(set(float(t) for t in v))

    @field_validator("fixed")
    @classmethod
    def _fixed(cls, v):
        bad = [k for k, t in v.items() if not (np.isfinite(t) and t >= 0)]
        if bad:
            raise ValueError(f"input_lags.fixed.{bad[0]} must be a time constant >= 0 (s), got {v[bad[0]]}")
        return v


class StabilitySpec(Section):
    contraction: bool = Field(
        default=False,
        description="refit each state equation on its sparse support so that the Jacobian's row log norm "
                    "J_ii + sum_j (s_j/s_i)|J_ij| stays <= margin at sampled training points (tmscal.identify.sindy.stability)",
    )
    margin: float = Field(default=0.0, description="largest row log norm allowed (1/s); 0: non-expansive")
    weights: Literal["equal", "std"] = Field(
        default="equal",
        description="s_i of the norm: 'equal' (states in one unit, such as temperatures) or each state's training std",
    )
    points: int = Field(default=4000, ge=1, description="training samples the constraints are imposed at")
    max_rounds: int = Field(default=60, ge=1, description="cutting-plane rounds per state equation")


class RefineSpec(Section):
    enabled: bool = True
    segment_s: float | list[float] | AUTO = Field(
        default=120.0, description="seconds per segment; a list: each tried, the best on validation kept; \"auto\": five "
                                   "slowest time constants and the longest training piece")
    n_segments: int | list[int] | AUTO = Field(
        default=150, description="segments drawn (one per segment_s when it is a list), or \"auto\": enough to cover the "
                                 "training data twice")
    max_iter: int = Field(default=30, ge=1)
    ridge: float = Field(default=1e-4, ge=0)
    mode: Literal["coupled", "decoupled"] = Field(
        default="coupled",
        description="'coupled': all states' coefficients on the whole model's segment free runs; 'decoupled': each "
                    "state's equation on its own free run with the other states measured (one small problem per state)",
    )
    max_terms: int = Field(default=200, ge=1, description="coupled mode: refine the selected sparse model only up to this many active terms")
    starts: list[Literal["sparse", "relaxation"]] = Field(
        default_factory=lambda: ["sparse"],
        description="where refinement starts: the best sparse fit, and/or 'relaxation' (each state relaxing with the "
                    "data's slowest time constant towards its static least-squares fit on the inputs: stable whatever "
                    "the derivative estimates); each refined model competes on validation")
    @model_validator(mode="after")
    def _positive(self):
        seg = [] if self.segment_s == "auto" else np.atleast_1d(self.segment_s).tolist()
        nseg = [] if self.n_segments == "auto" else np.atleast_1d(self.n_segments).tolist()
        if self.segment_s != "auto" and (not seg or any(not v > 0 for v in seg)):
            raise ValueError(f"refine.segment_s must be > 0 (or a list of such), or \"auto\", got {self.segment_s}")
        if self.n_segments != "auto" and (not nseg or any(v < 1 for v in nseg)):
            raise ValueError(f"refine.n_segments must be >= 1 (or a list of such), or \"auto\", got {self.n_segments}")
        if len(nseg) > 1 and len(nseg) != len(seg):
            raise ValueError(f"refine.n_segments gives {len(nseg)} values for {len(seg)} segment lengths")
        return self

    def horizons(self) -> list[tuple[float, int]]:
        """``(segment_s, n_segments)`` of each refinement tried."""
        seg = np.atleast_1d(self.segment_s).tolist()
        nseg = np.atleast_1d(self.n_segments).tolist()
        return [(float(a), int(nseg[min(i, len(nseg) - 1)])) for i, a in enumerate(seg)]

    prefer: Literal["validation", "refined"] = Field(
        default="validation",
        description="'validation': the refined model competes with the sparse ones on validation error; "
                    "'refined': the refined model is taken whenever refinement succeeds (an output-error fit)",
    )


class ModelsSpec(Section):
    candidates: list[Literal["global", "per_configuration", "switched"]] = Field(
        default_factory=lambda: ["global"],
        description="'switched' takes, per configuration, the better on validation of its own and the global "
                    "model; it needs both 'global' and 'per_configuration' listed",
    )
    attribute: str = "configuration"
    borrow: bool = Field(
        default=True,
        description="fit each configuration's state equations as sparse corrections of the selected global model "
                    "(a configuration with few cases borrows strength from all); needs 'global' listed first",
    )

    @model_validator(mode="after")
    def _switched_needs_both(self):
        if "switched" in self.candidates and not {"global", "per_configuration"} <= set(self.candidates):
            raise ValueError("models.candidates: 'switched' needs 'global' and 'per_configuration' listed too")
        return self


class StructureSpec(Section):
    relations: bool = True
    use_relations: bool = True
    min_r2: float = Field(default=0.995, gt=0, le=1)
    reduce_threshold: float = Field(default=0.98, gt=0, le=1)


class InputFiltersSpec(Section):
    channels: list[str] | Literal["all"] = Field(
        default_factory=list,
        description="inputs whose first-order filtered copies tau*z' = u - z join the inputs (the input itself "
                    "stays): a memory of the inputs the measured states cannot hold (a wall's conduction, a "
                    "thermal mass nobody logged); \"all\": every input",
    )
    tau_s: list[float] | AUTO = Field(
        default_factory=list,
        description="the copies' time constants (s), one copy of each channel per value; \"auto\": three from "
                    "an eighth of the slowest time constant to twice it (at most half the longest piece)",
    )

    @field_validator("tau_s")
    @classmethod
    def _taus(cls, v):
        if v == "auto":
            return v
        if any(not (np.isfinite(t) and t > 0) for t in v):
            raise ValueError("input_filters.tau_s must be a list of time constants > 0 (s), or \"auto\"")
        return sorted(set(float(t) for t in v))


class LatentSpec(Section):
    n_states: int = Field(
        default=0, ge=0, le=4,
        description="latent (unmeasured) states z' = A z + B u, read by the state equations through one linear "
                    "term each, fitted with all coefficients on free-run error "
                    "(:mod:`tmscal.identify.sindy.latent`); a [[ladder]] rung that extends the best rung fitted "
                    "before it; 0: none",
    )


class SindyRecipe(IdentifyRecipe):
    scaling: ScalingSpec = Field(default_factory=ScalingSpec)
    library: LibrarySpec = Field(default_factory=LibrarySpec)
    output_library: LibrarySpec = Field(default_factory=lambda: LibrarySpec(degree=1))
    optimizer: OptimizerSpec = Field(default_factory=OptimizerSpec)
    refine: RefineSpec = Field(default_factory=RefineSpec)
    input_lags: InputLagsSpec = Field(default_factory=InputLagsSpec)
    input_filters: InputFiltersSpec = Field(default_factory=InputFiltersSpec)
    latent: LatentSpec = Field(default_factory=LatentSpec)
    stability: StabilitySpec = Field(default_factory=StabilitySpec)
    models: ModelsSpec = Field(default_factory=ModelsSpec)
    structure: StructureSpec = Field(default_factory=StructureSpec)
