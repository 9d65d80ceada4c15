"""Controllers from recipe tables, keyed on ``type``.

A closed-loop recipe's ``[controllers.NAME]`` table has ``type = "pi" | "thermostat" | "mpc" |
"nmpc"`` and that type's settings; :func:`build_controller` makes the controller. A new type adds
its spec class to :data:`SPECS` and its builder to :data:`BUILDERS`; the runner does not change.
Model-based types get their prediction models as :class:`~tmscal.control.predictive.Mode` s
(resolved from the ``[model]`` section by :mod:`tmscal.loop_recipe`).
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field, model_validator

from tmscal.control.base import Controller
from tmscal.control.objective import Objective
from tmscal.identify.step_tests import StepTestSpec
from tmscal.models.reference import ModelRef, ModelSource
from tmscal.recipes import Section


class DerivedOutput(Section):
    """A model output from a formula (:mod:`tmscal.models.derived`)."""

    expr: str
    unit: str = "1"


class ModelSpec(ModelSource):
    """A controller's prediction model: ``[model]`` of :mod:`tmscal.models.reference`, plus what a
    controller needs around it.

    ``configuration`` may list several of a run's per-configuration models: each becomes a mode
    of a predictive controller (:mod:`tmscal.control.predictive`). ``bounds = "trusted"`` bounds
    each mode's inputs to its training data's box widened by ``margin`` (a share of the box's
    width) and intersected with the plant's input box, and its states to that box widened by
    ``state_margin``: wide, since a state bound is there to stop a plan that exploits the model far
    from its data (a coolant node planned below the evaporator), not to constrain a closed loop
    whose state may leave the data's box for reasons no input can undo. ``"full"`` uses the
    plant's input box and no state bounds. ``u_bounds`` narrows inputs further.

    ``step_test`` instead identifies a linear model from step tests on the recipe's own plant at
    each condition's operating point (:mod:`tmscal.identify.step_tests`), in the plant's input box.
    """

    SOURCES: ClassVar[tuple[str, ...]] = (*ModelSource.SOURCES, "step_test")

    configuration: str | list[str] | None = None
    derived: dict[str, DerivedOutput] = Field(default_factory=dict)
    bounds: Literal["trusted", "full"] = "trusted"
    margin: float = Field(default=0.1, ge=0)
    state_margin: float = Field(default=0.5, ge=0)
    u_bounds: dict[str, tuple[float, float]] = Field(default_factory=dict)
    step_test: StepTestSpec | None = None

    def refs(self) -> list[ModelRef]:
        """One :class:`~tmscal.models.reference.ModelRef` per configuration (a run, artifact or plant source)."""
        configs = self.configuration if isinstance(self.configuration, list) else [self.configuration]
        base = self.model_dump(include=set(ModelSource.model_fields) - {"configuration"})
        return [ModelRef(**base, configuration=c) for c in configs]


class ControllerSpec(Section):
    """What every controller table has."""

    type: str
    description: str = ""
    preview: bool = True
    model: ModelSpec | None = None


class PISpec(ControllerSpec):
    """PI with back-calculation anti-windup on one output and one input (:mod:`tmscal.control.pi`)."""

    type: Literal["pi"]
    output: str
    input: str
    kp: float
    ti: float = Field(gt=0)
    tt: float | None = Field(default=None, gt=0)
    u_ff: float = 0.0
    direction: Literal["heating", "cooling"] = "heating"


class SwitchSpec(Section):
    input: str
    signal: str
    on: float
    off: float
    on_value: float = 1.0
    off_value: float = 0.0
    why: str = ""


class ThermostatSpec(ControllerSpec):
    """Hysteresis switches and fixed values (:mod:`tmscal.control.thermostat`)."""

    type: Literal["thermostat"]
    switches: list[SwitchSpec] = Field(default_factory=list)
    fixed: dict[str, float] = Field(default_factory=dict)


class LoopSpec(Section):
    """One loop of ``pi_loops`` (:class:`~tmscal.control.pi_loops.Loop`): gains given, or tuned (``tau_c``)."""

    input: str
    signal: str
    setpoint: float | str = Field(description="a number, or the name of a cycle reference (a condition's references)")
    kp: float | None = None
    ti: float | None = Field(default=None, gt=0)
    tt: float | None = Field(default=None, gt=0)
    u_ff: float | None = None
    tau_c: float | None = Field(default=None, gt=0, description="closed-loop time constant for tune = 'simc', s")
    why: str = ""


class PILoopsSpec(ControllerSpec):
    """PI loops with max selectors (:mod:`tmscal.control.pi_loops`); ``tune = "simc"`` takes the gains
    from the model (``model``: e.g. the step-test model) by the SIMC rule."""

    type: Literal["pi_loops"]
    loops: list[LoopSpec]
    fixed: dict[str, float] = Field(default_factory=dict)
    bounds: dict[str, tuple[float, float]] = Field(default_factory=dict, description="narrower input bounds (minimum speeds)")
    tune: Literal["simc"] | None = None

    @model_validator(mode="after")
    def _gains(self):
        for lp in self.loops:
            if self.tune is None and (lp.kp is None or lp.ti is None):
                raise ValueError(f"loop on {lp.input!r}: give kp and ti, or tune = \"simc\" with tau_c")
            if self.tune is not None and lp.tau_c is None:
                raise ValueError(f"loop on {lp.input!r}: tune = {self.tune!r} needs tau_c (s)")
        return self


class EstimatorSpec(Section):
    process_std: dict[str, float] = Field(default_factory=dict)
    measurement_std: dict[str, float] = Field(default_factory=dict)


class PredictiveSpec(ControllerSpec):
    """What MPC and NMPC share (:mod:`tmscal.control.predictive`)."""

    estimator: Literal["measured", "ekf", "plant"] = "measured"
    ekf: EstimatorSpec = Field(default_factory=EstimatorSpec)
    switch_margin: float = Field(default=0.01, ge=0)
    mode_check_s: float = Field(default=0.0, ge=0, description="solve the other modes every this many s (0: every sample)")
    limits: dict[str, tuple[float | None, float | None]] = Field(default_factory=dict)
    move_weight: float | dict[str, float] = 1.0


class ErrorSpec(Section):
    """A tracked linear error of the MPC (:class:`~tmscal.control.mpc.LinearError`)."""

    name: str
    coefficients: dict[str, float]
    reference: float | str = 0.0
    gain: float = 1.0
    weight: float = 1.0
    active: dict[str, str | float] | None = Field(default=None, description="weighed only while an output is above / below "
                                                  "a value: {output = name, above = x} or {output = name, below = x}")


class SubsystemSpec(Section):
    """A subsystem of the MPC's tracking cost: these errors move with these inputs only (the seed's (S21)-(S23))."""

    errors: list[str]
    inputs: list[str]


class MPCSpec(PredictiveSpec):
    type: Literal["mpc"]
    slack_weight: tuple[float, float] = (100.0, 1000.0)
    prediction_steps: int = Field(default=50, ge=1)
    control_steps: int = Field(default=15, ge=1)
    rate_limits: dict[str, float] = Field(default_factory=dict)
    discretisation: Literal["zoh", "euler"] = "zoh"
    relinearise_s: float = Field(default=0.0, ge=0)
    qp_solver: Literal["daqp", "osqp", "qpoases"] = "daqp"
    qp_settings: dict = Field(default_factory=dict)
    errors: list[ErrorSpec] = Field(default_factory=list)
    terminal_s: float = Field(default=0.0, ge=0)
    subsystems: list[SubsystemSpec] = Field(default_factory=list)
    offset_free_s: float = Field(default=0.0, ge=0, description="offset-free tracking: filter time of the model-error estimate, s")


class NMPCSpec(PredictiveSpec):
    type: Literal["nmpc"]
    horizon_s: float = Field(default=120.0, gt=0)
    intervals: int = Field(default=120, ge=1)
    terminal_s: float = Field(default=0.0, ge=0)
    tail_relinearise: bool = False
    tail_disturbance: Literal["last", "mean", "rms"] = "last"
    substeps: int | None = Field(default=None, ge=1)
    ipopt: dict = Field(default_factory=dict)
    ipopt_warm: dict = Field(default_factory=dict)
    rti: bool = False
    rti_iterations: int = Field(default=3, ge=1)
    jit: bool | Literal["auto"] = "auto"


SPECS = {"pi": PISpec, "thermostat": ThermostatSpec, "mpc": MPCSpec, "nmpc": NMPCSpec, "pi_loops": PILoopsSpec}
"""Controller spec classes by ``type``."""


def parse_spec(name: str, table: dict) -> ControllerSpec:
    """The spec of ``[controllers.NAME]`` by its ``type`` (pydantic errors name the keys)."""
    from tmscal.errors import ConfigError

    kind = table.get("type")
    if kind not in SPECS:
        raise ConfigError(f"controllers.{name}: type {kind!r} is not one of {', '.join(SPECS)}")
    return SPECS[kind].model_validate(table)


def _pi(name, spec: PISpec, objective, modes):
    from tmscal.control.pi import PIController

    c = PIController(spec.output, spec.input, spec.kp, spec.ti, spec.tt, spec.u_ff, spec.direction)
    c.name = name
    return c


def _thermostat(name, spec: ThermostatSpec, objective, modes):
    from tmscal.control.thermostat import Switch, Thermostat

    return Thermostat([Switch(**s.model_dump()) for s in spec.switches], spec.fixed, name=name)


def _common(spec: PredictiveSpec) -> dict:
    return dict(preview=spec.preview, estimator=spec.estimator, estimator_options=spec.ekf.model_dump(),
                switch_margin=spec.switch_margin, mode_check_s=spec.mode_check_s, name=None)


def _mpc(name, spec: MPCSpec, objective, modes):
    from tmscal.control.mpc import MPC, LinearError

    c = MPC(objective, spec.prediction_steps, spec.control_steps, modes,
            errors=[LinearError(**e.model_dump()) for e in spec.errors], move_weight=spec.move_weight,
            subsystems=[(s.errors, s.inputs) for s in spec.subsystems], offset_free_s=spec.offset_free_s,
            rate_limits=spec.rate_limits, limits=spec.limits, slack_weight=spec.slack_weight,
            discretisation=spec.discretisation, relinearise_s=spec.relinearise_s, qp_solver=spec.qp_solver,
            qp_settings=spec.qp_settings, terminal_s=spec.terminal_s, **_common(spec))
    c.name = name
    return c


def _nmpc(name, spec: NMPCSpec, objective, modes):
    from tmscal.control.nmpc import NMPC

    c = NMPC(objective, spec.horizon_s, spec.intervals, modes, move_weight=spec.move_weight, terminal_s=spec.terminal_s,
             tail_relinearise=spec.tail_relinearise, tail_disturbance=spec.tail_disturbance,
             limits=spec.limits, substeps=spec.substeps, ipopt=spec.ipopt, ipopt_warm=spec.ipopt_warm, rti=spec.rti,
             rti_iterations=spec.rti_iterations, jit=spec.jit, **_common(spec))
    c.name = name
    return c


def _pi_loops(name, spec: PILoopsSpec, objective, modes):
    from tmscal.control.pi_loops import Loop, PILoops, tuned
    from tmscal.errors import ConfigError

    loops = [Loop(lp.input, lp.signal, lp.setpoint, lp.kp or 1.0, lp.ti or 1.0, lp.tt, lp.u_ff, lp.why) for lp in spec.loops]
    facts = []
    if spec.tune is not None:
        m = modes[0].model
        if not all(k in m.meta for k in ("x_ref", "u_ref", "d_ref")):
            raise ConfigError(f"controllers.{name}: tune = {spec.tune!r} needs a model with its operating point "
                              "(model.step_test)")
        loops, facts = tuned(loops, [lp.tau_c for lp in spec.loops], m, m.meta["x_ref"], m.meta["u_ref"], m.meta["d_ref"])
    return PILoops(loops, spec.fixed, name=name, tuning=facts, bounds=spec.bounds)


BUILDERS = {"pi": _pi, "thermostat": _thermostat, "mpc": _mpc, "nmpc": _nmpc, "pi_loops": _pi_loops}
"""Controller builders by ``type``: ``fn(name, spec, objective, modes) -> Controller``."""

MODEL_BASED = ("mpc", "nmpc")
"""Types that predict with a model (and so need ``[model]``)."""


def needs_model(spec: ControllerSpec) -> bool:
    """Whether the controller needs a model: a predictive type, or one tuned on a model."""
    return spec.type in MODEL_BASED or getattr(spec, "tune", None) is not None


def build_controller(name: str, spec: ControllerSpec, objective: Objective, modes=None) -> Controller:
    """The controller of ``spec`` named ``name`` (its modes given for a model-based type)."""
    return BUILDERS[spec.type](name, spec, objective, modes)
