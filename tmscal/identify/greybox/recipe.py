"""The ``kind = "greybox"`` recipe of ``tmscal identify``: Vermillion's two-step identification of the dyno TMS.

Sections (all optional)::

    kind = "greybox"
    dataset = "dyno"
    [campaigns]     the case attribute and its values for steady, transient and validation data
    [fluids]        the fluids and the temperatures their specific heats are taken at
    [steady_state]  detection window and slope thresholds
    [exchanger]     starts of the conductances; the filter pole of the mass step
    [heater]        the filter pole of the transfer-function step
    [engine]        starts of the conductances and masses; the filter pole of the mass step
    [refine]        the optional joint output-error refinement from the two-step estimates
    [engine_store]  register the identified engine model in ``<store>/engines/<name>/``

The dataset's channels are the dyno's names (:data:`tmscal.plants.dyno.OUTPUTS`, inputs and
disturbances); a real rig's log gets them from the channel map at ingest.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from tmscal.recipes import Recipe, Section, register


class CampaignSpec(Section):
    attribute: str = "campaign"
    steady: list[str] = Field(default_factory=lambda: ["steady"], description="cases searched for steady points")
    transient: list[str] = Field(default_factory=lambda: ["transient"],
                                 description="cases at constant speed and bypass ratios (constant heater flows)")
    validation: list[str] = Field(default_factory=lambda: ["validation"], description="cases only simulated")


class FluidSpec(Section):
    coolant: Literal["meg50", "water", "engine_oil"] = "meg50"
    oil: Literal["meg50", "water", "engine_oil"] = "engine_oil"
    water: Literal["meg50", "water", "engine_oil"] = "water"
    T_ref_coolant: float = 90.0
    T_ref_oil: float = 100.0
    T_ref_water: float = 20.0


class SteadySpec(Section):
    window_s: float = Field(default=120.0, gt=0, description="the trailing window a slope is fitted over")
    slope_K_s: float | Literal["auto"] = Field(
        default="auto", description="largest |slope| of every temperature, K/s; \"auto\": `significance` slope sds "
                                    "of each channel's measured noise over the window, at least `slope_floor_K_s`")
    significance: float = Field(default=3.0, gt=0, description="with slope_K_s = \"auto\": a slope above this many "
                                                                "sds of what the channel's noise gives is a drift")
    slope_floor_K_s: float = Field(default=1e-6, gt=0, description="with slope_K_s = \"auto\": the smallest limit, K/s "
                                                                    "(noise-free data)")
    slope_gamma_s: float = Field(default=1e-4, gt=0, description="largest |slope| of the bypass ratios, 1/s")
    held: list[str] = Field(default_factory=lambda: ["N", "L", "Q_ht_c", "Q_ht_o"],
                            description="channels that must be constant over the window")
    min_points: int = Field(default=12, ge=1, description="fewer steady points than this is an error")

    @field_validator("slope_K_s")
    @classmethod
    def _positive(cls, v):
        if v != "auto" and not v > 0:
            raise ValueError(f"slope_K_s must be \"auto\" or a positive number of K/s, got {v!r}")
        return v


class ExchangerSpec(Section):
    start_c: dict[str, float] = Field(default_factory=lambda: {"hA_hot": 0.5, "kA_hot": 0.05, "hA_cold": 1.0, "kA_cold": 0.1})
    start_o: dict[str, float] = Field(default_factory=lambda: {"hA_hot": 0.5, "kA_hot": 0.05, "hA_cold": 1.0, "kA_cold": 0.1})
    filter_pole: float = Field(default=0.5, gt=0, description="λ of the first-order filter 1/(s+λ) of the mass step, 1/s")

    @field_validator("start_c", "start_o")
    @classmethod
    def _keys(cls, v):
        need = {"hA_hot", "kA_hot", "hA_cold", "kA_cold"}
        if set(v) != need:
            raise ValueError(f"exchanger starts need exactly {sorted(need)}, got {sorted(v)}")
        return v


class HeaterSpec(Section):
    filter_pole: float = Field(default=0.05, gt=0, description="λ of the filter 1/(s+λ)² of (20), 1/s")
    input_smoothing_s: float = Field(default=0.0, ge=0, description="centred moving average of the heater inlet "
                                                                     "(an input measured with noise) before the fit, s")


class EngineSpec(Section):
    start_conductances: dict[str, float] = Field(default_factory=lambda: {
        "hA_eng_c": 0.5, "kA_eng_c": 0.2, "hA_eng_o": 0.3, "kA_eng_o": 0.05, "kA_cp": 0.05})
    start_masses: dict[str, float] = Field(default_factory=lambda: {
        "m_eng_c": 3.0, "m_eng_o": 3.0, "mC_eng1": 30.0, "mC_eng2": 30.0})
    filter_pole: float = Field(default=0.05, gt=0, description="λ of the filter 1/(s+λ)⁴ of (56), 1/s")


class LoopSpec(Section):
    enabled: bool = Field(default=True, description="fit the assembled model's equilibria to every steady point "
                                                     "(films and the engine's 13 together) after the component steps")
    prior_sd: float = Field(default=0.3, gt=0, description="relative sd of the prior about the component estimates")
    max_nfev: int = Field(default=50, ge=1)


class GreyboxRefineSpec(Section):
    enabled: bool = Field(default=False, description="refine every parameter jointly on simulation error "
                                                      "(tmscal.identify.estimate), from the two-step estimates")
    campaigns: list[str] = Field(default_factory=lambda: ["steady", "transient"])
    parameters: Literal["all", "slow"] | list[str] = Field(
        default="slow", description="'slow': every parameter but the fluid properties, the flows and the fluid masses "
                                    "(residence times of a second); 'all'; or a list of names")
    segment_s: float = Field(default=400.0, gt=1)
    n_segments: int = Field(default=16, ge=1)
    max_iter: int = Field(default=20, ge=1)
    ridge: float = Field(default=1e-3, ge=0, description="pull toward the two-step estimates (relative)")
    outputs: list[str] = Field(default_factory=lambda: ["T_eng_out_c", "T_eng_out_o", "T_hex_c", "T_hex_o", "T_ht_c", "T_ht_o"])
    prefer: Literal["validation", "refined"] = Field(
        default="validation",
        description="'validation': keep the refined parameters only if they simulate the transient data better "
                    "than the two-step ones; 'refined': always keep them when the fit succeeds")


class StructureSpec(Section):
    name: Literal["dyno", "steam_exchanger"] = Field(
        default="dyno", description="'dyno': the two-step identification of the dyno TMS; 'steam_exchanger': the "
                                    "exchanger structure (2), (4) against a constant-temperature side, fitted whole on "
                                    "output error to a time split of each recording")
    input: str = Field(default="q", description="the flow channel (structures other than dyno)")
    output: str = Field(default="th", description="the outlet-temperature channel (structures other than dyno)")
    fit_fraction: float = Field(default=0.7, gt=0, lt=1, description="leading share of each recording fitted; the rest is free-run")
    start: dict[str, float] = Field(default_factory=dict, description="starting parameter values (default: from the data)")
    baseline: Literal["first_order"] = "first_order"
    max_iter: int = Field(default=100, ge=1)
    step_window_s: float = Field(default=20.0, gt=0, description="largest lag (s) at which the free-run error is correlated "
                                                                  "with the input's changes")


class EngineStoreSpec(Section):
    save: bool = True
    name: str | None = Field(default=None, description="the engine's name (default: the dataset's)")


@register("greybox", "identify")
class GreyboxRecipe(Recipe):
    structure: StructureSpec = Field(default_factory=StructureSpec)
    loops: list[Literal["c", "o"]] = Field(default_factory=lambda: ["c", "o"])
    campaigns: CampaignSpec = Field(default_factory=CampaignSpec)
    fluids: FluidSpec = Field(default_factory=FluidSpec)
    steady_state: SteadySpec = Field(default_factory=SteadySpec)
    exchanger: ExchangerSpec = Field(default_factory=ExchangerSpec)
    heater: HeaterSpec = Field(default_factory=HeaterSpec)
    engine: EngineSpec = Field(default_factory=EngineSpec)
    loop: LoopSpec = Field(default_factory=LoopSpec)
    refine: GreyboxRefineSpec = Field(default_factory=GreyboxRefineSpec)
    engine_store: EngineStoreSpec = Field(default_factory=EngineStoreSpec)
