"""Where an optimiser may go: the plant's limits, the model's trusted range, and a check of the
model over the input box before any optimiser is let loose on it.

**An optimiser exploits model error wherever the model was not fitted.** An identified model has
no input bounds and is right only near its training data; under the plant's full box an OCP on it
drove a coolant node 75 K below the evaporator that cools it. So by default an OCP is bounded to

    plant limits  ∩  training range of the model's configuration, widened by a margin

(:func:`ocp_box`), each interval of the training box widened by ``margin`` times its width on
either side. Inputs, states (temperatures) and algebraic outputs (flows) are all boxed this way;
an actuator state (``<u>_act``, or one the model's ``meta["actuator_states"]`` names) takes its
command's box (:func:`with_actuator_boxes`): a lag of a command inside a box stays inside it, and
the OCP scales the state by it (a pump's speed in rpm left unscaled cost 2.7x the iterations).

Limits are given by channel name or ``fnmatch`` pattern (``"T_*"``); an exact name wins over a
pattern, and among patterns the first listed. The plant's own input bounds (valves 0–1, pumps
0–6000 rpm) apply to any model's inputs of the same names.
"""

from __future__ import annotations

import fnmatch
import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from tmscal.control.ocp import Bounds
from tmscal.models.protocol import Model
from tmscal.models.reference import ACTUATOR_SUFFIX, Box
from tmscal.models.simulate import simulate


def limits_for(names, limits: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
    """The limit of each name: its own entry, else the first matching pattern (none: not in the result)."""
    out = {}
    patterns = [k for k in limits if any(c in k for c in "*?[")]
    for n in names:
        if n in limits:
            out[n] = tuple(float(v) for v in limits[n])
        else:
            hit = next((p for p in patterns if fnmatch.fnmatchcase(n, p)), None)
            if hit is not None:
                out[n] = tuple(float(v) for v in limits[hit])
    return out


def _boxed_names(model: Model) -> list[str]:
    return [n for n in (*model.state_names, *model.input_names, *model.output_names) if not n.endswith(ACTUATOR_SUFFIX)]


def full_box(model: Model, limits: dict, plant: Model | None = None) -> dict[str, tuple[float, float]]:
    """The plant's limits for ``model``'s channels: ``limits`` by name or pattern, and the plant's
    input bounds for inputs of the same names (``plant`` default ``model``)."""
    box = limits_for(_boxed_names(model), limits)
    src = plant or model
    for s in src.inputs:
        if s.name in model.input_names:
            lo, hi = box.get(s.name, (-math.inf, math.inf))
            box[s.name] = (max(lo, s.lower), min(hi, s.upper))
    return box


def ocp_box(model: Model, full: dict, trusted: Box | None, margin: float) -> tuple[dict, list[str]]:
    """``full ∩ trusted.widened(margin)`` over ``model``'s channels, and a line per channel the
    trusted range narrowed (for the report). Without a trusted range: ``full``."""
    out = dict(full)
    if trusted is None:
        return out, []
    wide = trusted.widened(margin)
    notes = []
    for n in _boxed_names(model):
        got = wide.get(n)
        if got is None:
            continue
        lo, hi = out.get(n, (-math.inf, math.inf))
        new = (max(lo, got[0]), min(hi, got[1]))
        if new[0] > new[1]:
            new = (lo, hi)  # a training range outside the limits: the limits win
            notes.append(f"{n}: training range [{got[0]:.4g}, {got[1]:.4g}] lies outside the limits [{lo:g}, {hi:g}]; limits kept")
        elif new != (lo, hi):
            notes.append(f"{n}: [{_f(lo)}, {_f(hi)}] -> [{new[0]:.4g}, {new[1]:.4g}]")
        out[n] = new
    return out, notes


def _f(v: float) -> str:
    return "-inf" if v == -math.inf else "inf" if v == math.inf else f"{v:.4g}"


def with_actuator_boxes(model: Model, box: dict) -> dict:
    """``box`` with each actuator state boxed as its command."""
    out = dict(box)
    for k, i in actuator_states(model).items():
        if model.input_names[i] in box:
            out[model.state_names[k]] = box[model.input_names[i]]
    return out


def bounds_of(model: Model, box: dict) -> Bounds:
    """:class:`~tmscal.control.ocp.Bounds` of ``model`` within ``box`` (and the model's own bounds),
    actuator states boxed as their commands."""
    return Bounds.from_names(model, with_actuator_boxes(model, box))


# --- the check over the input box -------------------------------------------------------------
@dataclass
class CornerRun:
    """One constant-input simulation at a corner of the input box."""

    inputs: dict
    status: str
    t_diverged: float | None
    state_diverged: str | None
    extremes: dict  # state -> [min, max]
    max_gap_to_plant: float | None = None  # K: largest |model − plant| over shared temperatures
    gap_channel: str | None = None
    gap_t: float | None = None

    def to_dict(self) -> dict:
        return {"inputs": self.inputs, "status": self.status, "t_diverged": self.t_diverged,
                "state_diverged": self.state_diverged, "extremes": self.extremes,
                "max_gap_to_plant": self.max_gap_to_plant, "gap_channel": self.gap_channel, "gap_t": self.gap_t}


@dataclass
class InputBoxCheck:
    """The model free-run with its inputs held at every corner of an input box.

    Attributes
    ----------
    box : dict
        Input name -> (lo, hi).
    corners : list of CornerRun
    n_diverged : int
    outside : list of str
        Where a temperature left the range ``[lo, hi]`` given to :func:`check_input_box`, or a
        corner diverged: one line each, for the report.
    worst_gap : CornerRun or None
        The corner where the model departs furthest from the plant.
    """

    box: dict
    corners: list
    n_diverged: int
    outside: list = field(default_factory=list)
    worst_gap: CornerRun | None = None

    def to_dict(self) -> dict:
        return {"box": {k: list(v) for k, v in self.box.items()}, "n_corners": len(self.corners),
                "n_diverged": self.n_diverged, "outside": self.outside,
                "worst_gap": self.worst_gap.to_dict() if self.worst_gap else None,
                "corners": [c.to_dict() for c in self.corners]}


def check_input_box(model: Model, x0, t, d, u_lo, u_hi, *, plausible: dict | None = None,
                    plant: Model | None = None, plant_x0=None) -> InputBoxCheck:
    """Free-run ``model`` from ``x0`` over ``t`` with disturbances ``d`` (n_t, n_d) and the inputs held
    at each of the ``2**n_u`` corners of ``[u_lo, u_hi]``; with ``plant`` (and its ``plant_x0``), the
    plant too, and the gap between them on the temperatures they share.

    ``plausible`` maps state names to a range the states should stay in (e.g. the coldest sink to
    the hottest source); a corner that leaves it is listed in :attr:`InputBoxCheck.outside`.
    """
    u_lo, u_hi = np.asarray(u_lo, float), np.asarray(u_hi, float)
    shared = [n for n in model.output_names if plant is not None and n in plant.output_names and n in model.state_names]
    corners, outside = [], []
    n_div = 0
    for combo in itertools.product((0, 1), repeat=model.nu):
        u = np.where(np.array(combo, dtype=bool), u_hi, u_lo)
        U = np.repeat(u[None, :], len(t), axis=0)
        x_start = _with_actuators(model, x0, u)
        sim = simulate(model, t, x_start, U, d)
        ext = {n: [float(sim.x[:, k].min()), float(sim.x[:, k].max())] for k, n in enumerate(model.state_names)
               if not n.endswith(ACTUATOR_SUFFIX)} if len(sim.t) else {}
        run = CornerRun({n: float(v) for n, v in zip(model.input_names, u)}, sim.status, sim.t_diverged, sim.state_diverged, ext)
        label = ", ".join(f"{n}={v:g}" for n, v in run.inputs.items())
        if sim.status != "ok":
            n_div += 1
            outside.append(f"{label}: {sim.message}")
        for n, (lo, hi) in (plausible or {}).items():
            if n in ext and (ext[n][0] < lo or ext[n][1] > hi):
                outside.append(f"{label}: {n} reaches [{ext[n][0]:.1f}, {ext[n][1]:.1f}] (plausible [{lo:.1f}, {hi:.1f}])")
        if plant is not None and shared and sim.status == "ok":
            ps = simulate(plant, t, _with_actuators(plant, plant_x0, u), U, d)
            if ps.status == "ok":
                gap = np.abs(sim.y[:, [model.output_names.index(n) for n in shared]]
                             - ps.y[:, [plant.output_names.index(n) for n in shared]])
                i, j = np.unravel_index(int(np.argmax(gap)), gap.shape)
                run.max_gap_to_plant, run.gap_channel, run.gap_t = float(gap[i, j]), shared[j], float(t[i])
        corners.append(run)
    gaps = [c for c in corners if c.max_gap_to_plant is not None]
    worst = max(gaps, key=lambda c: c.max_gap_to_plant) if gaps else None
    box = {n: (float(a), float(b)) for n, a, b in zip(model.input_names, u_lo, u_hi)}
    return InputBoxCheck(box, corners, n_div, outside, worst)


def actuator_states(model: Model) -> dict[int, int]:
    """State index -> input index of each actuator state: ``<u>_act`` by name, or as the model's
    ``meta["actuator_states"]`` (state name -> input name) declares (the BEV plant's positions)."""
    declared = model.meta.get("actuator_states", {})
    out = {}
    for k, n in enumerate(model.state_names):
        inp = declared.get(n) or (n[: -len(ACTUATOR_SUFFIX)] if n.endswith(ACTUATOR_SUFFIX) else None)
        if inp in model.input_names:
            out[k] = model.input_names.index(inp)
    return out


def _with_actuators(model: Model, x0, u) -> np.ndarray:
    """``x0`` with each actuator state at its command ``u`` (at rest)."""
    x = np.asarray(x0, float).copy()
    for k, i in actuator_states(model).items():
        x[k] = u[i]
    return x
