"""A calibration as an artifact: what the controllers need, as plain JSON (never a pickle).

Per loop: its signals and limits, the feedforward's features and SVM (support vectors, weights,
bias, kernel width, scaling, heater-law thresholds), the valve's PI + lag (and the heater's when
it is in feedback), the baseline's PI gains, and the design points. :func:`controllers` rebuilds
the new controller and the baseline from it; a reloaded calibration predicts what was fitted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmscal.calibrate.feedback import PILag
from tmscal.calibrate.feedforward import FeatureMap, SVMFeedforward
from tmscal.control.pilag import FeedforwardPILag, LoopDesign
from tmscal.control.split_range import SplitRangeLoop, SplitRangePI
from tmscal.errors import ArtifactError, ConfigError, NotFoundError
from tmscal.models.artifacts import ArtifactSpec, load_artifact, save_artifact

SPEC = ArtifactSpec(
    schema="tmscal.calibration",
    version=1,
    keys={"loops": list, "model": dict},
    optional={"engine": str, "notes": list, "recipe": str},
)


@dataclass
class LoopCalibrationData:
    """One loop's stored calibration."""

    name: str
    output: str
    valve: str
    heater: str
    reference: int
    valve_limits: tuple[float, float]
    heater_limits: tuple[float, float]
    features: FeatureMap
    feedforward: SVMFeedforward
    valve_pilag: PILag
    baseline_kp: float
    baseline_ki: float
    heater_pilag: PILag | None = None
    flow_output: str | None = None
    min_heater_flow: float = 0.0
    design: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "name": self.name, "output": self.output, "valve": self.valve, "heater": self.heater, "reference": self.reference,
            "valve_limits": list(self.valve_limits), "heater_limits": list(self.heater_limits),
            "features": self.features.to_dict(), "feedforward": self.feedforward.to_dict(),
            "valve_pilag": self.valve_pilag.to_dict(), "heater_pilag": self.heater_pilag.to_dict() if self.heater_pilag else None,
            "baseline": {"kp": self.baseline_kp, "ki": self.baseline_ki, "units": "normalised split-range output per K"},
            "flow_output": self.flow_output, "min_heater_flow": self.min_heater_flow, "design": self.design,
        }

    @classmethod
    def from_dict(cls, d: dict) -> "LoopCalibrationData":
        try:
            hp = d.get("heater_pilag")
            return cls(
                name=str(d["name"]), output=str(d["output"]), valve=str(d["valve"]), heater=str(d["heater"]),
                reference=int(d["reference"]), valve_limits=tuple(map(float, d["valve_limits"])),
                heater_limits=tuple(map(float, d["heater_limits"])), features=FeatureMap.from_dict(d["features"]),
                feedforward=SVMFeedforward.from_dict(d["feedforward"]), valve_pilag=PILag(**d["valve_pilag"]),
                baseline_kp=float(d["baseline"]["kp"]), baseline_ki=float(d["baseline"]["ki"]),
                heater_pilag=PILag(**hp) if hp else None, flow_output=d.get("flow_output"),
                min_heater_flow=float(d.get("min_heater_flow", 0.0)), design=dict(d.get("design", {})),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"calibration loop {d.get('name', '?')!r}: {exc!r}") from None


@dataclass
class Calibration:
    """All loops of one calibration, with where its model came from."""

    loops: list[LoopCalibrationData]
    model: dict
    engine: str | None = None
    notes: list[str] = field(default_factory=list)

    def design_model(self, out_root="reports", store=None):
        """The model the calibration was designed on (and its controllers predict with), rebuilt
        from its ``[model]`` reference, with the coefficients a recalibration changed."""
        from tmscal.models.protocol import Model
        from tmscal.models.reference import ModelRef, resolve_model

        ref = self.model.get("ref")
        if not ref:
            raise ArtifactError("calibration: no model reference stored (model.ref); cannot rebuild its design model")
        model = resolve_model(ModelRef(**ref), out_root=out_root, store=store).model
        changed = self.model.get("params", {})
        if changed:
            names = [s.name for s in model.params]
            unknown = [k for k in changed if k not in names]
            if unknown:
                raise ArtifactError(f"calibration: model.params names {unknown}, not parameters of {model.name!r}")
            p = model.p.copy()
            for k, v in changed.items():
                p[names.index(k)] = float(v)
            model = Model(model.name, model.states, model.inputs, model.disturbances, model.outputs, model.params, p,
                          model.f, model.h, dict(model.meta))
        return model

    def save(self, path) -> Path:
        payload = {"loops": [lp.to_dict() for lp in self.loops], "model": self.model, "notes": list(self.notes)}
        if self.engine:
            payload["engine"] = self.engine
        return save_artifact(path, SPEC, payload)

    @classmethod
    def load(cls, path) -> "Calibration":
        art = load_artifact(path, SPEC)
        p = art.payload
        return cls([LoopCalibrationData.from_dict(d) for d in p["loops"]], dict(p["model"]), p.get("engine"), list(p.get("notes", [])))

    def controllers(self, x_guess) -> tuple[FeedforwardPILag, SplitRangePI]:
        """The new controller and the baseline (41) of this calibration."""
        new = FeedforwardPILag([
            LoopDesign(lp.output, lp.valve, lp.heater, lp.reference, lp.valve_pilag, heater_pilag=lp.heater_pilag,
                       feedforward=lp.feedforward, features=lp.features, valve_limits=lp.valve_limits,
                       heater_limits=lp.heater_limits, flow_output=lp.flow_output, min_heater_flow=lp.min_heater_flow)
            for lp in self.loops], x_guess=np.asarray(x_guess, dtype=float), name="new")
        base = SplitRangePI([
            SplitRangeLoop(lp.output, lp.valve, lp.heater, lp.reference, lp.baseline_kp, lp.baseline_ki, lp.valve_limits,
                           lp.heater_limits) for lp in self.loops], name="baseline")
        return new, base


def find_calibration(baseline: str, out_root, store=None) -> Path:
    """The old calibration: an engine's newest (engine store), a ``calibration.json``, a run
    directory, or a recipe stem's latest run."""
    from tmscal import engines

    try:
        if engines.locate(baseline, store) is not None:
            return engines.latest(baseline, "calibration", store).file
    except ConfigError:  # not an engine name at all: a path
        pass
    p = Path(baseline)
    candidates = [p] if p.suffix == ".json" else [p / "artifacts" / "calibration.json", p / "calibration.json",
                                                    Path(out_root) / baseline / "latest" / "artifacts" / "calibration.json"]
    for c in candidates:
        if c.is_file():
            return c
    raise NotFoundError(f"baseline calibration {baseline!r}: none of {[str(c) for c in candidates]} exists "
                        f"(run `tmscal calibrate` for the old engine first)")
