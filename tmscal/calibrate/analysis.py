"""Dynamic analysis of §III: how strongly the loops couple, and how fast each actuator acts.

* **Coupling** (27): the engine block with the loops' inlet temperatures as inputs and their
  outlet temperatures as outputs, a linear subsystem at constant flows. From the model
  linearised at a steady state, the engine states ``E`` keep their own dynamics ``A_EE``; a loop's
  inlet temperature enters where the loop's other states feed the engine (``A_ER``), and since
  the inlet is a convex mix of those states (mixing valve (1)), a unit rise of the inlet is a unit
  rise of each of them: the loop's input column is the row sum of ``A_ER`` over its states.
  Reported: Bode magnitudes of the four channels and the smallest ratio of a diagonal to the
  off-diagonal entries in its row over the frequency range.
* **Actuator authority** (Fig. 6): valve and heater to the loop's outlet temperature, each input
  normalised by its span, at three actuator settings.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmscal.calibrate.trim import Trim
from tmscal.errors import ConfigError, SolverError
from tmscal.models.linearise import linearise
from tmscal.models.protocol import Model


@dataclass
class Coupling:
    """The 2x2 (or n x n) engine transfer matrix (27) at one operating point.

    Attributes
    ----------
    loops : list of str
    w : ndarray, shape (n_w,)
        rad/s.
    magnitude : ndarray, shape (n_loops, n_loops, n_w)
        ``|G_ij(jω)|``: outlet ``i`` per inlet ``j`` (K/K).
    min_diagonal_ratio : list of float
        Per row ``i``: ``min_ω |G_ii| / max_{j≠i} |G_ij|``.
    """

    loops: list[str]
    w: np.ndarray
    magnitude: np.ndarray
    min_diagonal_ratio: list[float]
    dc_gain: np.ndarray = field(default_factory=lambda: np.zeros((0, 0)))


@dataclass
class Authority:
    """Fig. 6: normalised valve and heater responses of one loop's outlet at actuator settings.

    Attributes
    ----------
    settings : list of (str, float, float)
        ``(label, heater, valve)``.
    w : ndarray, shape (n_w,)
    valve, heater : ndarray, shape (n_settings, n_w)
        ``|G(jω)|`` in K per full-span move.
    ratio_at_high : list of float
        Valve over heater magnitude at the top frequency, per setting.
    """

    loop: str
    settings: list[tuple[str, float, float]]
    w: np.ndarray
    valve: np.ndarray
    heater: np.ndarray
    ratio_at_high: list[float]


def _frequency_response(A, B, C, w):
    n = A.shape[0]
    out = np.empty((C.shape[0], B.shape[1], len(w)), dtype=complex)
    for k, wk in enumerate(w):
        out[:, :, k] = C @ np.linalg.solve(1j * wk * np.eye(n) - A, B)
    return out


def engine_coupling(model: Model, x, u, d, engine_states, loop_outputs, loop_states, loop_names, w) -> Coupling:
    """The engine subsystem's transfer matrix (27) at ``(x, u, d)``.

    Parameters
    ----------
    engine_states : list of str
        States of the engine block (the loops' outlet temperatures among them).
    loop_outputs : list of str
        Each loop's outlet-temperature state (one of ``engine_states``).
    loop_states : list of list of str
        Per loop, the states whose mix feeds the engine inlet (exchanger and heater outlets).
    """
    names = model.state_names
    missing = [n for n in list(engine_states) + list(loop_outputs) + [s for ss in loop_states for s in ss] if n not in names]
    if missing:
        raise ConfigError(f"coupling analysis: {missing} are not states of model {model.name!r} ({names})")
    lin = linearise(model, x, u, d)
    iE = [names.index(n) for n in engine_states]
    A_EE = lin.A[np.ix_(iE, iE)]
    B = np.column_stack([lin.A[np.ix_(iE, [names.index(s) for s in ss])].sum(axis=1) for ss in loop_states])
    C = np.zeros((len(loop_outputs), len(iE)))
    for i, n in enumerate(loop_outputs):
        C[i, engine_states.index(n)] = 1.0
    mag = np.abs(_frequency_response(A_EE, B, C, w))
    ratios = []
    for i in range(len(loop_outputs)):
        off = np.max(np.delete(mag[i], i, axis=0), axis=0) if len(loop_outputs) > 1 else np.full(len(w), np.nan)
        ratios.append(float(np.min(mag[i, i] / off)))
    dc = C @ np.linalg.solve(-A_EE, B)
    return Coupling(list(loop_names), np.asarray(w), mag, ratios, dc)


def actuator_authority(model: Model, trim: Trim, loop_name, output, valve, heater, spans, d, targets, settings, w,
                       x_guess) -> Authority:
    """Fig. 6 for one loop: at each ``(label, heater, valve)`` setting (the other loops trimmed to
    their ``targets[1:]``), the steady state and the normalised responses of ``output``."""
    m = model
    iy, iv, ih = m.output_names.index(output), m.input_names.index(valve), m.input_names.index(heater)
    V, H, ratio = [], [], []
    for label, q, g in settings:
        u = np.asarray(trim.model.bounds("inputs")[0], dtype=float).copy()
        u = np.where(np.isfinite(u), u, 0.0)
        u[ih], u[iv] = q, g
        x, s, _, ok, _ = trim.held_state(u, d, targets, x_guess)
        if not ok:
            raise SolverError(f"actuator authority: no steady state at setting {label} (heater {q:g}, valve {g:g})")
        uu = trim._inputs(u, g, s)
        lin = linearise(m, x, uu, d)
        G = _frequency_response(lin.A, lin.B[:, [iv, ih]], lin.C[[iy], :], w)[0]
        V.append(np.abs(G[0]) * spans[0])
        H.append(np.abs(G[1]) * spans[1])
        ratio.append(float(V[-1][-1] / H[-1][-1]))
    return Authority(loop_name, list(settings), np.asarray(w), np.array(V), np.array(H), ratio)
