"""The ``fitness-svm`` recipe of ``tmscal calibrate``: sections and their defaults.

Conditions are named by *role*, so one recipe serves every loop of a plant: ``speed``, ``load``,
``water_temperature`` are plant disturbances shared by the loops (``[signals]``), ``water_flow``
is each loop's own cooling-water flow (``[[loops]] water_flow``). Defaults are the paper's where
it states them (Table II ranges, η = 1, τ = 30 s, horizon 10 τ, 10 heater levels over 0-4.5 kW,
steps ΔN = 250 rpm, ΔL = 10 N·m, ΔT_cw = 2 K, ΔW_cw = 0.1 kg/s, γ in [0.05, 0.95]).
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from tmscal.models.reference import ModelRef
from tmscal.recipes import Recipe, Section, parse_threshold, register

ROLES = ("speed", "load", "water_temperature", "water_flow")


class SignalNames(Section):
    """Plant disturbances by role (shared by every loop)."""

    speed: str = "N"
    load: str = "L"
    water_temperature: str = "T_cw_in"


class LoopRecipe(Section):
    """One loop: its output, valve and heater, its cooling-water flow, setpoints and limits."""

    name: str
    output: str
    valve: str
    heater: str
    water_flow: str = Field(description="the loop's cooling-water flow disturbance")
    flow: str | None = Field(default=None, description="model output of the loop flow (heater cut; heat/flow features)")
    setpoint: float = Field(description="nominal setpoint (the other loops are held here while this one is designed)")
    setpoint_range: tuple[float, float] = Field(description="setpoints the map covers (the tests step them)")
    valve_limits: tuple[float, float] = (0.05, 0.95)
    heater_limits: tuple[float, float] = (0.0, 4.5)
    min_heater_flow: float = Field(default=0.1, ge=0, description="heater cut below this flow through it (kg/s)")
    heat: dict[str, str] = Field(default_factory=dict,
                                 description="heat-rejection law (13) of the block this loop cools: a0..a3 -> parameter names")
    flow_per_speed: str | None = Field(default=None, description="parameter of the loop flow per engine speed (W = k N)")


class ConditionSpec(Section):
    """Operating conditions drawn for training and validation (uniform, seeded)."""

    ranges: dict[str, tuple[float, float]] = Field(default_factory=lambda: {
        "speed": (800.0, 6000.0), "load": (0.0, 200.0), "water_temperature": (10.0, 30.0), "water_flow": (0.0, 2.0)})
    n_train: int = Field(default=500, ge=10)
    n_validate: int = Field(default=1000, ge=10)
    seed_train: int = 1
    seed_validate: int = 2
    defaults: dict[str, float] = Field(default_factory=dict, description="other disturbances of the model (by name)")

    @model_validator(mode="after")
    def _roles(self):
        bad = [k for k in self.ranges if k not in ROLES]
        missing = [k for k in ROLES if k not in self.ranges]
        if bad or missing:
            raise ValueError(f"conditions.ranges needs exactly {list(ROLES)}; unknown {bad}, missing {missing}")
        for k, (lo, hi) in self.ranges.items():
            if not lo < hi:
                raise ValueError(f"conditions.ranges.{k}: lower {lo} must be below upper {hi}")
        return self


class FitnessRecipe(Section):
    tau: float = Field(default=30.0, gt=0)
    eta: float = Field(default=1.0, gt=0)
    horizon_taus: float = Field(default=10.0, gt=0)
    dt: float = Field(default=1.0, gt=0)
    levels: int = Field(default=10, ge=3)
    steps: dict[str, float] = Field(default_factory=lambda: {"speed": 250.0, "load": 10.0, "water_temperature": 2.0,
                                                             "water_flow": 0.1})
    directions: dict[str, int] = Field(
        default_factory=lambda: {"speed": 1, "load": 1, "water_temperature": 1, "water_flow": -1},
        description="+1 / -1: the sign of each disturbance's effect on the output; 0: from the weighted gain per candidate")
    jit: bool = True
    chunk: int = Field(default=10, ge=1)


class SVMRecipe(Section):
    """The classifier: features, hyper-parameter grid chosen by cross-validation under a budget."""

    features: Literal["condition", "heat_flow"] = "condition"
    C: list[float] = Field(default_factory=lambda: [10.0, 100.0, 1000.0, 10000.0])
    sigma: list[float] = Field(default_factory=lambda: [1.5, 2.0, 3.0, 5.0])
    folds: int = Field(default=5, ge=2)
    max_stored_values: int = Field(default=204, ge=10)
    fitness_tolerance: float = Field(
        default=0.01, ge=0.0, lt=1.0,
        description="validation also reports the accuracy counting a class whose best candidate is within this share of "
                    "the optimal fitness, and the share of conditions where another class is that close (ambiguous labels)")


class TablesRecipe(Section):
    cells: list[int] = Field(default_factory=lambda: [3, 6, 10])
    n_validate: int = Field(default=1000, ge=10)
    seed_validate: int = 3
    loops: list[str] | None = Field(default=None, description="loops compared (default: the first)")


class FeedbackRecipe(Section):
    condition: dict[str, float] = Field(default_factory=lambda: {"speed": 3000.0, "load": 100.0, "water_temperature": 20.0,
                                                                 "water_flow": 1.0})
    output_weight: float = 1.0
    integral_weight: float = 0.01
    input_weight: float = 100.0
    process_noise: float = 1.0
    measurement_noise: float = 0.04
    band_decades: float = 1.0
    heater_in_feedback: bool = False
    min_delay_margin: float = Field(default=20.0, ge=0, description="s of pure delay the PI + lag loop must tolerate "
                                    "(the model lacks the rig's sensor and valve lags and transport delays)")
    loops: dict[str, dict[str, float]] = Field(default_factory=dict, description="per-loop weight overrides")


class ProofCondition(Section):
    id: str
    speed: float
    load: float
    water_temperature: float
    water_flow: float


class DisturbanceStep(Section):
    t: float = Field(ge=0)
    change: dict[str, float] = Field(description="role -> change added from t on")


class PlantRecipe(Section):
    name: str = "dyno"
    params: dict[str, float] = Field(default_factory=dict)
    perturb: float = Field(default=0.0, ge=0, lt=1)
    seed: int = 0
    noise: float = Field(default=0.2, ge=0, description="thermocouple noise on the controlled temperatures, K")


class ProofRecipe(Section):
    duration: float = Field(default=2400.0, gt=0)
    dt: float = Field(default=1.0, gt=0)
    band: float = Field(default=2.0, gt=0)
    setpoints: dict[str, list[tuple[float, float]]] = Field(
        default_factory=dict, description="loop name -> [[t, setpoint], ...]; default: the nominal setpoint throughout")
    steps: list[DisturbanceStep] = Field(default_factory=list)
    conditions: list[ProofCondition] = Field(default_factory=list)
    sensitivity: float = Field(default=0.2, ge=0, lt=1, description="±share of the §VI sensitivity (0: none)")
    sensitivity_groups: dict[str, list[str]] = Field(
        default_factory=lambda: {"heat_transfer": ["hA_eng_*", "kA_eng_*", "kA_cp"], "masses": ["m_eng_*", "mC_eng*"]},
        description="parameter groups scaled together (glob patterns over the plant's and the model's parameter names)")
    sensitivity_conditions: list[str] | None = Field(default=None, description="proof condition ids (default: all)")
    settle_s: float = Field(default=0.0, ge=0, description="samples before this time are left out of the metrics")


class Fig14Recipe(Section):
    """The before/after trace of §VI (Fig. 14): a setpoint step on one loop at one proof condition."""

    condition: str | None = Field(default=None, description="a proof condition id (default: the first)")
    loop: str | None = Field(default=None, description="default: the first loop")
    setpoints: tuple[float, float] = (100.0, 90.0)
    duration: float = Field(default=900.0, gt=0)
    step_at: float = Field(default=300.0, ge=0)


class RecalibrationRecipe(Section):
    """§VI: recalibrate for a new engine from its closed-loop logs (``--engine new``)."""

    dataset: str | None = Field(default=None, description="closed-loop logs of the new engine (default: the recipe's dataset)")
    baseline: str | None = Field(default=None, description="the old engine (engine store), or its calibration: a "
                                 "calibration.json, a run directory or a recipe stem (its latest run)")
    run: str | None = Field(default=None, description="the baseline as a calibrate recipe's stem (its latest run): "
                            "quickstart runs that recipe first")
    name: str | None = Field(default=None, description="the new engine's name (default: the dataset's)")
    store_engine: bool = Field(default=True, description="register the new engine (model and calibration) in the engine store")
    inlets: dict[str, str] = Field(default_factory=dict, description="loop name -> logged engine inlet temperature")
    burn_in_s: float = Field(default=60.0, ge=0)
    settle_after_speed_s: float = Field(default=20.0, ge=0)
    sensor_lags: list[float] = Field(default_factory=lambda: [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 8.0])
    forgetting: float = Field(default=1.0, gt=0, le=1)
    refine_block: list[str] = Field(default_factory=list, description="block parameters (conductances, masses) re-estimated "
                                    "on the logs before the RLS, where the identified block does not fit them (none: as identified)")
    max_rel_std_error: float = Field(default=0.05, gt=0, description="a coefficient whose standard error is above this "
                                     "share of its value is not determined by the logs: a degrading warning")
    max_rel_error: float = Field(default=0.05, gt=0, description="with the true coefficients in the dataset's provenance "
                                 "(simulated logs): the largest relative error accepted (issue 15: 5 %)")
    max_rmse_over_nominal: float = Field(default=1.10, gt=0, description="closed-loop RMSE after recalibration over the "
                                         "nominal engine's under its own calibration, largest accepted (issue 15: 1.1)")
    figure: Fig14Recipe = Field(default_factory=Fig14Recipe)
    acceptance: dict[str, str] = Field(default_factory=dict, description="the acceptance rules of the --engine new form "
                                       "(on its metrics: a_max_rel_error, rmse_after_over_nominal, rls_residual_rms_K, ...); "
                                       "the recipe's [acceptance] judges the design form")

    @model_validator(mode="after")
    def _rules(self):
        for key, rule in self.acceptance.items():
            parse_threshold(rule, f"recalibration.acceptance.{key}")
        return self


class AnalysisRecipe(Section):
    """§III's coupling analysis (27): which states are the engine block and which feed each loop's inlet."""

    engine_states: list[str] = Field(default_factory=list, description="the engine block's states (the loop outlets among them)")
    inlet_states: dict[str, list[str]] = Field(default_factory=dict,
                                               description="loop name -> the states mixed into its engine inlet")


@register("fitness-svm", "calibrate")
class CalibrateRecipe(Recipe):
    engine: str | None = Field(default=None, description="an engine of the engine store to calibrate (its newest model "
                               "is the design model, the calibration is added to it), or \"new\" to recalibrate from "
                               "logs (dataset) against [recalibration] baseline")
    model: ModelRef | None = Field(default=None, description="the design model; with engine = NAME the engine's newest model")
    plant: PlantRecipe = Field(default_factory=PlantRecipe)
    signals: SignalNames = Field(default_factory=SignalNames)
    loops: list[LoopRecipe]
    conditions: ConditionSpec = Field(default_factory=ConditionSpec)
    fitness: FitnessRecipe = Field(default_factory=FitnessRecipe)
    svm: SVMRecipe = Field(default_factory=SVMRecipe)
    tables: TablesRecipe = Field(default_factory=TablesRecipe)
    feedback: FeedbackRecipe = Field(default_factory=FeedbackRecipe)
    proof: ProofRecipe = Field(default_factory=ProofRecipe)
    analysis: AnalysisRecipe = Field(default_factory=AnalysisRecipe)
    recalibration: RecalibrationRecipe = Field(default_factory=RecalibrationRecipe)

    def acceptance_rules(self) -> dict[str, str]:
        """``[acceptance]`` gates the design run's metrics; ``--engine new`` produces the
        recalibration's metrics instead, gated by ``[recalibration.acceptance]``."""
        return self.recalibration.acceptance if self.engine == "new" else self.acceptance

    @model_validator(mode="after")
    def _loops(self):
        if self.model is None and self.engine is None:
            raise ValueError("give the design model: [model] (run, artifact or plant) or engine = NAME")
        names = [lp.name for lp in self.loops]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"loops must have distinct names, got {names}")
        for key in list(self.proof.setpoints) + list(self.analysis.inlet_states) + list(self.recalibration.inlets):
            if key not in names:
                raise ValueError(f"proof.setpoints.{key}: no such loop (loops: {names})")
        for role_map, what in ((self.fitness.steps, "fitness.steps"), (self.fitness.directions, "fitness.directions"),
                               (self.feedback.condition, "feedback.condition")):
            bad = [k for k in role_map if k not in ROLES]
            if bad:
                raise ValueError(f"{what}: {bad} are not roles ({list(ROLES)})")
        for s in self.proof.steps:
            bad = [k for k in s.change if k not in ROLES]
            if bad:
                raise ValueError(f"proof.steps: {bad} are not roles ({list(ROLES)})")
        return self
