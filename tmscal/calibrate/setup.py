"""A recipe's loops on a model: fitness problems, feedforward features, sampled conditions.

Each loop is designed one at a time with the other loops held at their nominal setpoints
(§III: the loops barely interact, which the dynamic analysis checks). A loop's condition is
``(speed, load, water_temperature, water_flow)`` in model names; a condition's other
disturbances come from ``[conditions] defaults``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmscal.calibrate.feedforward import Feature, FeatureMap
from tmscal.calibrate.fitness import FitnessProblem, FitnessSpec, HeldLoop, LoopSpec
from tmscal.calibrate.recipe import ROLES, CalibrateRecipe, LoopRecipe
from tmscal.errors import ConfigError
from tmscal.models.protocol import Model


@dataclass
class LoopSetup:
    """One loop, ready for the fitness grid and the feedforward.

    Attributes
    ----------
    spec : LoopRecipe
    problem : FitnessProblem
    condition : list of str
        Model disturbance names of the condition vector, in role order.
    features : FeatureMap
    """

    spec: LoopRecipe
    problem: FitnessProblem
    condition: list[str]
    features: FeatureMap

    @property
    def name(self) -> str:
        return self.spec.name

    def disturbances(self, values) -> np.ndarray:
        """The model's disturbance vector of a condition (n_condition,)."""
        return self.problem.disturbances(values)

    def feature_matrix(self, conditions, setpoints) -> np.ndarray:
        """Feedforward inputs of many conditions: (n, n_condition), (n,) -> (n, n_features)."""
        D = np.array([self.disturbances(c) for c in np.atleast_2d(conditions)])
        return self.features.many(D, np.broadcast_to(setpoints, (len(D),)))


def condition_names(recipe: CalibrateRecipe, loop: LoopRecipe) -> list[str]:
    s = recipe.signals
    return [s.speed, s.load, s.water_temperature, loop.water_flow]


def role_values(values: dict, what: str) -> np.ndarray:
    """A dict by role as a vector in role order."""
    missing = [r for r in ROLES if r not in values]
    if missing:
        raise ConfigError(f"{what}: missing {missing} (needs {list(ROLES)})")
    return np.array([float(values[r]) for r in ROLES])


def _defaults(model: Model, recipe: CalibrateRecipe, setups_names) -> np.ndarray:
    d = np.zeros(model.nd)
    lo, hi = model.bounds("disturbances")
    unknown = [k for k in recipe.conditions.defaults if k not in model.disturbance_names]
    if unknown:
        raise ConfigError(f"conditions.defaults: {unknown} are not disturbances of model {model.name!r} ({model.disturbance_names})")
    for i, name in enumerate(model.disturbance_names):
        if name in recipe.conditions.defaults:
            d[i] = recipe.conditions.defaults[name]
        elif name not in setups_names:
            mid = 0.5 * (lo[i] + hi[i])
            d[i] = mid if np.isfinite(mid) else 0.0
    return d


def _check_signals(model: Model, loop: LoopRecipe, condition: list[str]) -> None:
    missing = [n for n in [loop.output] + ([loop.flow] if loop.flow else []) if n not in model.output_names]
    missing += [n for n in (loop.valve, loop.heater) if n not in model.input_names]
    missing += [n for n in condition if n not in model.disturbance_names]
    if missing:
        raise ConfigError(
            f"loop {loop.name!r}: {missing} are not signals of model {model.name!r} (outputs {model.output_names}, "
            f"inputs {model.input_names}, disturbances {model.disturbance_names})"
        )


def loop_setups(model: Model, recipe: CalibrateRecipe, params: dict[str, float] | None = None) -> list[LoopSetup]:
    """Every loop of ``recipe`` on ``model``, each with the others held at their nominal setpoints."""
    f = recipe.fitness
    spec = FitnessSpec(tau=f.tau, eta=f.eta, horizon_taus=f.horizon_taus, dt=f.dt, jit=f.jit)
    lo, hi = model.bounds("inputs")
    u_default = np.where(np.isfinite(lo), lo, 0.0)
    all_condition = {n for lp in recipe.loops for n in condition_names(recipe, lp)}
    d_default = _defaults(model, recipe, all_condition)
    for lp in recipe.loops:  # a held loop's own cooling flow: its default, else the middle of its range
        i = model.disturbance_names.index(lp.water_flow) if lp.water_flow in model.disturbance_names else None
        if i is not None and lp.water_flow not in recipe.conditions.defaults:
            a, b = recipe.conditions.ranges["water_flow"]
            d_default[i] = 0.5 * (a + b)
    out = []
    for lp in recipe.loops:
        names = condition_names(recipe, lp)
        _check_signals(model, lp, names)
        held = tuple(HeldLoop(o.output, o.valve, o.heater, o.setpoint, tuple(o.valve_limits), tuple(o.heater_limits))
                     for o in recipe.loops if o.name != lp.name)
        loop = LoopSpec(
            output=lp.output, fast=lp.valve, slow=lp.heater, fast_limits=tuple(lp.valve_limits),
            slow_limits=tuple(lp.heater_limits), condition=tuple(names),
            steps=tuple(float(f.steps.get(r, 0.0)) for r in ROLES),
            directions=tuple(int(f.directions.get(r, 0)) for r in ROLES), slow_levels=f.levels, held=held,
        )
        problem = FitnessProblem(model, loop, spec, u_default=u_default, d_default=d_default)
        out.append(LoopSetup(lp, problem, names, feature_map(model, recipe, lp, params)))
    return out


def feature_map(model: Model, recipe: CalibrateRecipe, loop: LoopRecipe, params: dict[str, float] | None = None) -> FeatureMap:
    """The feedforward's inputs for ``recipe.svm.features``.

    ``"condition"``: the paper's ``(N, L, T_cw, W_cw)`` and the setpoint. ``"heat_flow"``: §VI's
    engine-independent recast, the heat the engine rejects into the block this loop cools
    (13, from the model's coefficients ``loop.heat``), the loop flow (``loop.flow_per_speed``
    times speed), the cooling-water flow and the setpoint's margin over the cooling water.
    ``params`` overrides the model's parameter values (a new engine's coefficients)."""
    names = model.disturbance_names
    cond = condition_names(recipe, loop)
    if recipe.svm.features == "condition":
        return FeatureMap.of(names, cond + ["setpoint"])
    p = {s.name: float(v) for s, v in zip(model.params, model.p)}
    p.update(params or {})
    need = {"a0", "a1", "a2", "a3"}
    if set(loop.heat) != need or loop.flow_per_speed is None:
        raise ConfigError(
            f"loop {loop.name!r}: svm.features = 'heat_flow' needs heat = {{a0 = ..., a1 = ..., a2 = ..., a3 = ...}} "
            f"(parameter names of its heat-rejection law) and flow_per_speed"
        )
    missing = [v for v in list(loop.heat.values()) + [loop.flow_per_speed] if v not in p]
    if missing:
        raise ConfigError(f"loop {loop.name!r}: {missing} are not parameters of model {model.name!r}")
    i_n, i_l = names.index(cond[0]), names.index(cond[1])
    a = tuple(p[loop.heat[k]] for k in ("a0", "a1", "a2", "a3"))
    return FeatureMap((
        Feature("heat", "bilinear", i_n, i_l, a),
        Feature("flow", "bilinear", i_n, i_l, (0.0, p[loop.flow_per_speed], 0.0, 0.0)),
        Feature(cond[3], "disturbance", names.index(cond[3])),
        Feature("setpoint_margin", "margin", names.index(cond[2])),
    ))


def sample_conditions(recipe: CalibrateRecipe, loop: LoopRecipe, n: int, seed: int, setpoint: float | None = None):
    """``n`` conditions drawn uniformly over ``[conditions] ranges`` and setpoints over the loop's
    setpoint range (or fixed at ``setpoint``): ``(conditions (n, 4), setpoints (n,))``."""
    rng = np.random.default_rng(seed)
    lo = np.array([recipe.conditions.ranges[r][0] for r in ROLES])
    hi = np.array([recipe.conditions.ranges[r][1] for r in ROLES])
    cond = rng.uniform(lo, hi, size=(n, len(ROLES)))
    sp = rng.uniform(*loop.setpoint_range, size=n) if setpoint is None else np.full(n, float(setpoint))
    return cond, sp
