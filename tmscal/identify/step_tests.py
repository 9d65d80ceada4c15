"""Step tests on a plant and the linear model identified from them.

What an engineer does on a test bench before commissioning an MPC: hold the plant at an
operating point until it settles, step each actuator (and each load that can be set) in turn,
record what is measured, and fit a linear model to the responses. Here the plant is any
protocol :class:`~tmscal.models.protocol.Model` (the closed loop's "real system"); the
controller never sees its equations, only these records.

Each excited signal gets its own test from the settled point: a doublet, ``+a`` for ``hold_s``,
``−a`` for ``hold_s``, back to the point for ``hold_s`` (both directions, so the fit straddles the
point instead of leaning to one side of a nonlinearity; the amplitude shrinks where the signal's
bounds would cut it). The model (:func:`tmscal.identify.linear_fit.fit_linear`) takes as states
chosen plant outputs (measured temperatures), as inputs the plant's inputs, and as disturbances
plant disturbances or plant **outputs** the loop measures but no actuator sets directly (the heat
a component rejects: a measured disturbance the MPC feeds forward).

A disturbance measured as an output is known now but not ahead; ``previews`` names, for each,
the plant disturbances (engine torque and speed: the drive cycle's loads) its change is predicted
from over a controller's preview: static gains by least squares over the tests, stored with the
model (``meta["disturbance_preview"]``, read by :class:`tmscal.control.estimate.StateEstimator`).

In a ``closed_loop`` recipe (``[model.step_test]``, :class:`StepTestSpec`) the tests run on the
recipe's plant at each condition's operating point (default: the condition's cycle's mean
disturbances), so a perturbed plant gets its own model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import Field

from tmscal.errors import ConfigError, SolverError
from tmscal.identify.estimate import Case
from tmscal.identify.linear_fit import LinearFit, fit_linear
from tmscal.models.linearise import equilibrium
from tmscal.models.protocol import Model, Signal
from tmscal.models.simulate import simulate
from tmscal.recipes import Section


class StepTestSpec(Section):
    """``[model.step_test]``: identify the prediction model from step tests on the recipe's plant."""

    states: list[str] = Field(description="plant outputs the model predicts (its states), e.g. measured temperatures")
    inputs: list[str] | None = Field(default=None, description="plant inputs the model takes (default: all)")
    disturbances: list[str] = Field(default_factory=list, description="plant disturbances, or plant outputs measured "
                                    "but set by no actuator (heat rejected), the model takes as given")
    u0: dict[str, float] = Field(default_factory=dict, description="the operating point's inputs (default: mid-range)")
    d0: dict[str, float] = Field(default_factory=dict, description="the operating point's plant disturbances "
                                 "(default: the condition's cycle mean)")
    steps: dict[str, float] = Field(default_factory=dict, description="amplitude per excited signal; every model input "
                                    "is stepped (default 25 % of its range), a plant disturbance only when named here")
    previews: dict[str, list[str]] = Field(default_factory=dict, description="per disturbance measured as an output, "
                                           "the stepped plant disturbances its change over a preview is predicted from")
    hold_s: float = Field(default=600.0, gt=0, description="each level of a doublet")
    settle_s: float = Field(default=3000.0, ge=0, description="simulated at the point before the tests")
    refine: bool = Field(default=False, description="refit on the free-run error (output error)")
    segment_s: float = Field(default=300.0, gt=0, description="the output-error refit's segment length")
    n_segments: int = Field(default=60, ge=1)


@dataclass
class StepTests:
    """Recorded step tests.

    Attributes
    ----------
    cases : list of Case
        One per excited signal: ``x`` the model's states (plant outputs), ``u`` its inputs, ``d``
        its disturbances, over ``3·hold_s``.
    loads : list of ndarray, shape (n, n_d_plant)
        The plant's disturbances in each test.
    excited : list of str
    amplitudes : list of float
        As applied (after shrinking to the bounds).
    x_point : ndarray, shape (n_x_plant,)
        The settled plant state the tests start from.
    u_point, d_point : ndarray
        The operating point, plant order.
    """

    cases: list
    loads: list
    excited: list
    amplitudes: list
    x_point: np.ndarray
    u_point: np.ndarray
    d_point: np.ndarray


def _signals(plant: Model, spec: StepTestSpec) -> tuple[list, list, list]:
    outs = {s.name: s for s in plant.outputs}
    bad = [n for n in spec.states if n not in outs]
    if bad:
        raise ConfigError(f"model.step_test.states {bad} are not outputs of plant {plant.name!r} ({plant.output_names})")
    inputs = plant.input_names if spec.inputs is None else list(spec.inputs)
    bad = [n for n in inputs if n not in plant.input_names]
    if bad:
        raise ConfigError(f"model.step_test.inputs {bad} are not inputs of plant {plant.name!r} ({plant.input_names})")
    dist = {s.name: s for s in plant.disturbances}
    bad = [n for n in spec.disturbances if n not in dist and n not in outs]
    if bad:
        raise ConfigError(f"model.step_test.disturbances {bad} are neither disturbances {plant.disturbance_names} "
                          f"nor outputs of plant {plant.name!r}")
    clash = set(spec.states) & set(spec.disturbances)
    if clash:
        raise ConfigError(f"model.step_test: {sorted(clash)} are both states and disturbances")
    states = [Signal(n, outs[n].unit) for n in spec.states]
    ins = [next(s for s in plant.inputs if s.name == n) for n in inputs]
    ds = [dist[n] if n in dist else Signal(n, outs[n].unit) for n in spec.disturbances]
    return states, ins, ds


def operating_point(plant: Model, spec: StepTestSpec, d_cycle: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """``(u0, d0)`` in plant order: the spec's values over mid-range inputs and the cycle's mean disturbances."""
    lo, hi = plant.bounds("inputs")
    u0 = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    for n, v in spec.u0.items():
        if n not in plant.input_names:
            raise ConfigError(f"model.step_test.u0 names {n!r}, not an input of plant {plant.name!r} ({plant.input_names})")
        u0[plant.input_names.index(n)] = v
    if d_cycle is not None and len(d_cycle):
        d0 = np.asarray(d_cycle, dtype=float).mean(axis=0)
    else:
        dlo, dhi = plant.bounds("disturbances")
        both = np.isfinite(dlo) & np.isfinite(dhi)
        d0 = np.zeros(plant.nd)
        d0[both] = 0.5 * (dlo[both] + dhi[both])
    for n, v in spec.d0.items():
        if n not in plant.disturbance_names:
            raise ConfigError(f"model.step_test.d0 names {n!r}, not a disturbance of plant {plant.name!r} "
                              f"({plant.disturbance_names})")
        d0[plant.disturbance_names.index(n)] = v
    return u0, d0


def run_step_tests(plant: Model, spec: StepTestSpec, x0, u0, d0, dt: float) -> StepTests:
    """Settle ``plant`` at ``(u0, d0)`` from ``x0``, then one doublet per excited signal (module docstring)."""
    states, inputs, dists = _signals(plant, spec)
    u0, d0 = np.asarray(u0, dtype=float), np.asarray(d0, dtype=float)
    x = np.asarray(x0, dtype=float)
    n_settle = int(round(spec.settle_s / dt))
    if n_settle > 0:
        t = np.arange(n_settle + 1) * dt
        sim = simulate(plant, t, x, np.tile(u0, (len(t), 1)), np.tile(d0, (len(t), 1)))
        if sim.status != "ok":
            raise SolverError(f"step tests: plant {plant.name!r} does not settle at the operating point ({sim.message})")
        x = sim.x[-1]
    x = equilibrium(plant, x, np.arange(plant.nx), u0, d0)
    excited = [s.name for s in inputs] + [n for n in spec.steps if n in plant.disturbance_names]
    bad = [n for n in spec.steps if n not in excited]
    if bad:
        raise ConfigError(f"model.step_test.steps names {bad}: neither model inputs {[s.name for s in inputs]} "
                          f"nor plant disturbances {plant.disturbance_names}")
    n_hold = max(2, int(round(spec.hold_s / dt)))
    t = np.arange(3 * n_hold) * dt
    cases, loads, amps = [], [], []
    u_lo, u_hi = plant.bounds("inputs")
    d_lo, d_hi = plant.bounds("disturbances")
    for name in excited:
        is_u = name in plant.input_names
        j = (plant.input_names if is_u else plant.disturbance_names).index(name)
        lo, hi, v0 = (u_lo[j], u_hi[j], u0[j]) if is_u else (d_lo[j], d_hi[j], d0[j])
        a = spec.steps.get(name, 0.25 * (hi - lo) if np.isfinite(hi - lo) else None)
        if a is None:
            raise ConfigError(f"model.step_test.steps: give the amplitude of {name!r} (its range is not finite)")
        a = float(min(abs(a), hi - v0, v0 - lo))
        if not a > 0:
            raise ConfigError(f"model.step_test: {name!r} sits at a bound of its range at the operating point ({v0:g}); "
                              "move the point (u0 / d0) inside")
        level = np.repeat([a, -a, 0.0], n_hold)
        U, D = np.tile(u0, (len(t), 1)), np.tile(d0, (len(t), 1))
        (U if is_u else D)[:, j] += level
        sim = simulate(plant, t, x, U, D)
        if sim.status != "ok":
            raise SolverError(f"step tests: plant {plant.name!r} diverged in the test of {name!r} ({sim.message})")
        Y = dict(zip(plant.output_names, sim.y.T))
        Dd = dict(zip(plant.disturbance_names, D.T))
        xs = np.column_stack([Y[s.name] for s in states])
        us = U[:, [plant.input_names.index(s.name) for s in inputs]]
        ds = np.column_stack([Dd[s.name] if s.name in Dd else Y[s.name] for s in dists]) if dists else np.zeros((len(t), 0))
        cases.append(Case(t, xs, us, ds, f"step {name}", y=xs))
        loads.append(D)
        amps.append(a)
    return StepTests(cases, loads, excited, amps, x, u0, d0)


def preview_gains(plant: Model, spec: StepTestSpec, tests: StepTests) -> dict:
    """``{disturbance: {plant disturbance: gain}}``: each measured-output disturbance's change against the
    named plant disturbances' changes, least squares over every test (see the module docstring)."""
    out = {}
    for name, sources in spec.previews.items():
        if name not in spec.disturbances or name in plant.disturbance_names:
            raise ConfigError(f"model.step_test.previews: {name!r} is not one of the model's disturbances measured as "
                              f"plant outputs ({[n for n in spec.disturbances if n not in plant.disturbance_names]})")
        bad = [s for s in sources if s not in tests.excited or s not in plant.disturbance_names]
        if bad:
            raise ConfigError(f"model.step_test.previews.{name}: {bad} are not stepped plant disturbances "
                              f"(add them to steps); stepped: {[s for s in tests.excited if s in plant.disturbance_names]}")
        j = spec.disturbances.index(name)
        cols = [plant.disturbance_names.index(s) for s in sources]
        Y = np.concatenate([c.d[:, j] - c.d[0, j] for c in tests.cases])
        X = np.vstack([L[:, cols] - L[0, cols] for L in tests.loads])
        gains, *_ = np.linalg.lstsq(X, Y, rcond=None)
        out[name] = dict(zip(sources, map(float, gains)))
    return out


_CACHE: dict = {}
CACHE_SIZE = 8
"""Identifications kept per process: the controllers of one condition (an MPC and a baseline tuned on
the same model) run the same tests once."""


def identify_from_steps(plant: Model, spec: StepTestSpec, x0, d_cycle, dt: float, name: str = "step_test",
                        seed: int = 0) -> tuple[LinearFit, StepTests]:
    """Run the step tests at the spec's operating point and fit the linear model to them (cached per
    process on the plant's equations and parameters, the spec, the start and the operating point)."""
    u0, d0 = operating_point(plant, spec, d_cycle)
    import hashlib

    from tmscal.models.casadi_tools import fingerprint

    key = hashlib.sha1(b"|".join([fingerprint(plant.f).encode(), np.asarray(plant.p, float).tobytes(),
                                  spec.model_dump_json().encode(), np.asarray(x0, float).tobytes(), u0.tobytes(),
                                  d0.tobytes(), repr((float(dt), name, seed)).encode()])).hexdigest()
    if key in _CACHE:
        return _CACHE[key]
    out = _identify(plant, spec, x0, u0, d0, dt, name, seed)
    if len(_CACHE) >= CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = out
    return out


def _identify(plant, spec, x0, u0, d0, dt, name, seed):
    tests = run_step_tests(plant, spec, x0, u0, d0, dt)
    states, inputs, dists = _signals(plant, spec)
    meta = {"identified_from": f"step tests on plant {plant.name!r}", "excited": tests.excited,
            "amplitudes": tests.amplitudes, "hold_s": spec.hold_s}
    if spec.previews:
        meta["disturbance_preview"] = preview_gains(plant, spec, tests)
    fit = fit_linear(tests.cases, states, inputs, dists, name=name, refine=spec.refine,
                     segment_samples=max(2, int(round(spec.segment_s / dt))), n_segments=spec.n_segments, seed=seed,
                     meta=meta)
    return fit, tests


def step_test_mode(ms, plant: Model, cycle, x0):
    """A closed loop's prediction model from ``[model.step_test]`` (``ms``: a ModelSpec): the linear model
    identified on ``plant`` from ``x0`` at ``cycle``'s operating point, with ``ms.derived`` outputs, as one
    :class:`~tmscal.control.predictive.Mode` in the plant's input box narrowed by ``ms.u_bounds``.

    Returns
    -------
    mode : Mode
    provenance : dict
        JSON-able: the fit (:meth:`LinearFit.to_dict`) and the tests.
    notes : list of str
    """
    from tmscal.control.predictive import Mode
    from tmscal.models.derived import with_outputs

    spec = ms.step_test
    fit, tests = identify_from_steps(plant, spec, x0, None if cycle is None else cycle.d, 1.0 if cycle is None else cycle.dt,
                                     name=f"{plant.name}_step_test")
    m = with_outputs(fit.model, {k: (v.expr, v.unit) for k, v in ms.derived.items()})
    lo, hi = plant.bounds("inputs")
    idx = [plant.input_names.index(n) for n in m.input_names]
    u_lo, u_hi = lo[idx].copy(), hi[idx].copy()
    for n, (a, b) in ms.u_bounds.items():
        if n not in m.input_names:
            raise ConfigError(f"model.u_bounds names {n!r}, not an input of the step-test model ({m.input_names})")
        i = m.input_names.index(n)
        u_lo[i], u_hi[i] = max(u_lo[i], a), min(u_hi[i], b)
    worst = max(fit.rmse, key=lambda k: fit.rmse[k] / max(fit.rmse_hold[k], 1e-12))
    note = (f"linear model from {len(tests.cases)} step tests on the plant ({', '.join(tests.excited)}); free-run RMSE "
            + ", ".join(f"{k} {fit.rmse[k]:.2f} (hold {fit.rmse_hold[k]:.2f})" for k in fit.rmse))
    notes = [note] + list(fit.notes)
    if fit.status != "ok":
        notes.append(f"the identified model is {fit.status}: {fit.message}")
    if fit.rmse[worst] >= fit.rmse_hold[worst]:
        notes.append(f"the identified model predicts {worst} no better than holding its value")
    mode = Mode("step_test", m, u_lo, u_hi, np.full(m.nx, -np.inf), np.full(m.nx, np.inf),
                "the plant's input box" + (f" narrowed by u_bounds {dict(ms.u_bounds)}" if ms.u_bounds else ""))
    provenance = {"source": "step_test", "fit": fit.to_dict(), "excited": tests.excited, "amplitudes": tests.amplitudes,
                  "disturbance_preview": fit.model.meta.get("disturbance_preview", {}),
                  "operating_point": {"u": dict(zip(plant.input_names, tests.u_point.tolist())),
                                      "d": dict(zip(plant.disturbance_names, tests.d_point.tolist()))}}
    return mode, provenance, notes
