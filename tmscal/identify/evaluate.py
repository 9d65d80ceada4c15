"""Free runs of identified models over pieces, the divergence judgement, and the errors tmscal
reports for them (for every identify kind).

A fitted model is anything with ``to_model(name) -> Model`` (or a
:class:`~tmscal.models.protocol.Model` itself); its output map ``h`` must give the recipe's
states and outputs **by name** (it may have more outputs, and latent states of its own). A
*switched* model set is a dict ``{group: model}`` with the case attribute that selects the
group (``None`` for a single global model).

Every free run starts from the piece's first **filtered** state (``initial = "raw"``: its first
raw sample), takes its measured inputs and disturbances, and is compared with the **raw**
measurements. A run **diverges** when a state or output becomes non-finite, or leaves its
divergence bounds (:func:`divergence_bounds`), widened to hold the piece's own measurements;
a diverged run is left out of the error pools.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from tmscal import metrics as M
from tmscal.data import units as UN
from tmscal.identify.pieces import Piece, Roles
from tmscal.models.protocol import Model
from tmscal.models.simulate import simulate

DIVERGENCE_MARGIN = 1.0
"""A channel's divergence bounds reach this many spans (max - min of the fitted data) beyond
its fitted range."""

PHYSICAL_LIMITS = {"temperature": (-273.15, math.inf)}
"""Limits no channel of a quantity can pass, in the quantity's canonical unit."""


def physical_limits(unit: str) -> tuple[float, float]:
    """The physical limits of a channel in ``unit`` (unbounded for quantities without any)."""
    u = UN.UNITS.get(unit)
    if u is None or u.quantity not in PHYSICAL_LIMITS:
        return -math.inf, math.inf
    return tuple((c - u.offset) / u.scale for c in PHYSICAL_LIMITS[u.quantity])


@dataclass(frozen=True)
class Bound:
    """A channel's divergence bounds and the fitted range they come from."""

    lower: float
    upper: float
    data_min: float
    data_max: float

    @property
    def span(self) -> float:
        return self.data_max - self.data_min

    def widened(self, values: np.ndarray, margin: float = DIVERGENCE_MARGIN) -> tuple[float, float]:
        """The bounds widened to hold ``values`` (a piece's own measurements) by ``margin`` spans."""
        if not values.size:
            return self.lower, self.upper
        s = _span(self.data_min, self.data_max)
        return min(self.lower, float(values.min()) - margin * s), max(self.upper, float(values.max()) + margin * s)

    def to_dict(self) -> dict:
        return {"lower": self.lower, "upper": self.upper, "data_min": self.data_min, "data_max": self.data_max}


def _span(lo: float, hi: float) -> float:
    """The range, or for a constant channel a tenth of its magnitude (at least 1)."""
    return hi - lo if hi > lo else max(abs(hi), 1.0) * 0.1


def divergence_bounds(pieces: list[Piece], roles: Roles, units: dict, margin: float = DIVERGENCE_MARGIN) -> dict[str, Bound]:
    """Per state and output, ``[min - margin·span, max + margin·span]`` of the raw measurements
    of ``pieces`` (the data the model is fitted on), within the unit's physical limits."""
    out = {}
    for names, attr in ((roles.states, "x_raw"), (roles.outputs, "y_raw")):
        if not names or not pieces:
            continue
        A = np.vstack([getattr(p, attr) for p in pieces])
        for k, c in enumerate(names):
            lo, hi = float(A[:, k].min()), float(A[:, k].max())
            s = _span(lo, hi)
            plo, phi = physical_limits(units.get(c, ""))
            out[c] = Bound(max(lo - margin * s, plo), min(hi + margin * s, phi), lo, hi)
    return out


@dataclass(frozen=True)
class Judge:
    """What a free run is judged with: the recipe's channels and units, the divergence bounds,
    and where a run starts (``"filtered"`` or ``"raw"`` first sample)."""

    roles: Roles
    units: dict
    bounds: dict = field(default_factory=dict)
    initial: str = "filtered"
    margin: float = DIVERGENCE_MARGIN


@dataclass
class FreeRun:
    """One piece's free run: status and, if it did not diverge, the simulated states and outputs."""

    name: str
    status: str
    t_diverged: float | None = None
    state_diverged: str | None = None
    x: np.ndarray | None = None
    y: np.ndarray | None = None
    deriv_sse: np.ndarray | None = None  # per state, Σ (f(x, u, d) - ẋ)² over the piece
    message: str = ""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def model_for(models: dict, attribute: str | None, piece: Piece):
    """The model of a switched set that applies to ``piece`` (the global one without an attribute)."""
    if attribute is None or None in models:
        return models[None]
    key = piece.attrs.get(attribute)
    if key not in models:
        raise KeyError(f"no model for {attribute} = {key!r} (piece {piece.name!r}); models exist for {sorted(map(str, models))}")
    return models[key]


def as_model(model) -> Model:
    """The protocol form of a fitted model."""
    return model if isinstance(model, Model) else model.to_model("free_run")


def free_run_batch(job: tuple) -> list[FreeRun]:
    """Free runs of ``job = (model, pieces, judge)`` or ``(model, pieces, judge, with_derivatives)``
    (module-level, for the executor; the model's CasADi form is built once per batch)."""
    model, pieces, judge, *rest = job
    m = as_model(model)
    return [free_run(model, p, judge, m, with_derivatives=bool(rest and rest[0])) for p in pieces]


def free_run(model, piece: Piece, judge: Judge, m: Model | None = None, *, with_derivatives: bool = False,
             x0: np.ndarray | None = None, simulate_options: dict | None = None) -> FreeRun:
    """Free run of one piece (``m``: the model's protocol form, if already built).

    The model's states start at the piece's first filtered (or raw) sample of the recipe's
    states; a model with states of its own beyond them starts those at its ``x0`` hint
    (``model.meta["x0"]``, else 0). A kind that knows better (a grey box whose unmeasured
    states are quasi-steady) passes the whole initial state ``x0``, shape (n_x,), and its
    integrator in ``simulate_options`` (keywords of :func:`~tmscal.models.simulate.simulate`).
    With ``with_derivatives`` and a model with ``rhs``, also the right-hand side's squared
    error against the derivative estimates (for the reported sets).
    """
    m = m if m is not None else as_model(model)
    roles = judge.roles
    if x0 is None:
        x_start = piece.x[0] if judge.initial == "filtered" else piece.x_raw[0]
        x0 = _initial_state(m, roles, x_start)
    deriv = None
    if with_derivatives and piece.x_dot is not None and hasattr(model, "rhs"):
        deriv = np.sum((model.rhs(piece.x, piece.u, piece.d) - piece.x_dot) ** 2, axis=0)
    res = simulate(m, piece.t, x0, piece.u, piece.d, check_bounds=False, **(simulate_options or {}))
    if not res.success:
        return FreeRun(piece.name, res.status, res.t_diverged, res.state_diverged, deriv_sse=deriv, message=res.message)
    names = m.output_names
    x = res.y[:, [names.index(c) for c in roles.states]]
    y = res.y[:, [names.index(c) for c in roles.outputs]]
    for sim, raw, chans in ((x, piece.x_raw, roles.states), (y, piece.y_raw, roles.outputs)):
        for k, c in enumerate(chans):
            b = judge.bounds.get(c)
            lo, hi = b.widened(raw[:, k], judge.margin) if b is not None else (-math.inf, math.inf)
            bad = np.flatnonzero(~np.isfinite(sim[:, k]) | (sim[:, k] < lo) | (sim[:, k] > hi))
            if bad.size:
                i = int(bad[0])
                why = f"{c!r} = {sim[i, k]:.6g} left its bounds [{lo:.6g}, {hi:.6g}] at t = {piece.t[i]:g} s"
                return FreeRun(piece.name, "diverged", float(piece.t[i]), c, deriv_sse=deriv, message=why)
    return FreeRun(piece.name, "ok", x=x, y=y, deriv_sse=deriv)


def _initial_state(m: Model, roles: Roles, x_start: np.ndarray) -> np.ndarray:
    """The model's initial state: the recipe's states by name, the model's own others from its hint."""
    hint = np.asarray(m.meta.get("x0", np.zeros(m.nx)), dtype=float).reshape(-1)
    x0 = hint.copy() if hint.size == m.nx else np.zeros(m.nx)
    names = m.state_names
    for k, c in enumerate(roles.states):
        if c in names:
            x0[names.index(c)] = x_start[k]
    return x0


def with_bounds(m: Model, bounds: dict) -> Model:
    """``m`` with the divergence bounds as its states' and outputs' bounds (same ``f`` and ``h``)."""
    def sig(s):
        b = bounds.get(s.name)
        return s if b is None else replace(s, lower=b.lower, upper=b.upper)

    return replace(m, states=tuple(sig(s) for s in m.states), outputs=tuple(sig(s) for s in m.outputs))


@dataclass
class SetErrors:
    """Errors of a model over one set of pieces.

    Attributes
    ----------
    names : list of str
        Piece names.
    status : list of str
    rmse : dict
        Channel -> RMSE pooled over the pieces that did not diverge (NaN if all did), in the
        channel's unit.
    nrmse : dict
        Channel -> RMSE over the range (max - min) of the measurements pooled.
    smape : dict
        Channel -> SMAPE (%) pooled likewise (temperatures in K, flows with their floor);
        None for a channel whose measurements change sign (SMAPE means nothing there).
    case_rmse : ndarray, shape (n_pieces, n_channels)
        Per piece and channel, NaN where diverged.
    block_rmse : ndarray, shape (n_blocks, n_channels)
        Per window and channel: each piece's free run cut into consecutive windows (at least
        :data:`N_BLOCKS` in all, see :func:`blocks`), NaN where the piece diverged.
    deriv_rmse : dict
        State -> RMSE of the fitted right-hand side against the derivative estimates.
    channels : list of str
    diverged : list of str
        Names of the pieces whose free run diverged.
    messages : dict
        Piece name -> why its run diverged.
    """

    names: list
    status: list
    rmse: dict
    smape: dict
    case_rmse: np.ndarray
    deriv_rmse: dict
    channels: list
    diverged: list = field(default_factory=list)
    nrmse: dict = field(default_factory=dict)
    messages: dict = field(default_factory=dict)
    block_rmse: np.ndarray | None = None

    @property
    def n_diverged(self) -> int:
        return len(self.diverged)


N_BLOCKS = 8
"""Windows a set's free runs are cut into for :func:`block_scores` (one per piece when there
are at least this many pieces): the spread of a score over them says how much of a
difference between two models is one stretch of the data."""

MIN_BLOCK = 5
"""Samples a window holds at least."""


def blocks(n: int, n_pieces: int) -> list[slice]:
    """The windows of a piece of ``n`` samples in a set of ``n_pieces``: ``ceil(N_BLOCKS /
    n_pieces)`` consecutive slices of (nearly) equal length, fewer where a piece is too short."""
    k = max(1, min(-(-N_BLOCKS // max(n_pieces, 1)), n // MIN_BLOCK))
    edges = np.linspace(0, n, k + 1).round().astype(int)
    return [slice(a, b) for a, b in zip(edges[:-1], edges[1:])]


def block_scores(err: SetErrors, scale: dict) -> np.ndarray:
    """The selection score of each window of ``err``, shape (n_blocks,): the mean over states
    of the window's RMSE / the state's training spread (NaN where the piece diverged)."""
    if err.block_rmse is None or not len(err.block_rmse):
        return np.zeros(0)
    cols = [err.channels.index(s) for s in scale]
    return np.mean(err.block_rmse[:, cols] / np.array([scale[s] for s in scale]), axis=1)


def keeps_sign(values: np.ndarray, unit: str) -> bool:
    """Whether SMAPE means something for ``values``: a temperature (taken in K), or values of one sign."""
    if UN.UNITS.get(unit) is not None and UN.UNITS[unit].quantity == "temperature":
        return True
    return bool(np.all(values > 0) or np.all(values < 0))


def errors(pieces: list[Piece], runs: list[FreeRun], judge: Judge) -> SetErrors:
    """Pool free-run errors of ``runs`` against the raw measurements of ``pieces``."""
    states, outputs, units = judge.roles.states, judge.roles.outputs, judge.units
    channels = [*states, *outputs]
    case_rmse = np.full((len(pieces), len(channels)), np.nan)
    true, pred, block_rmse = [], [], []
    dsse, dn = np.zeros(len(states)), 0
    for i, (p, r) in enumerate(zip(pieces, runs)):
        if r.deriv_sse is not None:
            dsse += r.deriv_sse
            dn += p.n
        windows = blocks(p.n, len(pieces))
        if not r.ok:
            block_rmse += [np.full(len(channels), np.nan)] * len(windows)
            continue
        a, b = np.hstack([p.x_raw, p.y_raw]), np.hstack([r.x, r.y])
        case_rmse[i] = np.sqrt(np.mean((a - b) ** 2, axis=0))
        block_rmse += [np.sqrt(np.mean((a[w] - b[w]) ** 2, axis=0)) for w in windows]
        true.append(a)
        pred.append(b)
    rmse, nrmse, smape = {}, {}, {}
    if true:
        A, B = np.vstack(true), np.vstack(pred)
        for k, c in enumerate(channels):
            rmse[c] = float(M.rmse(A[:, k], B[:, k]))
            rng = float(A[:, k].max() - A[:, k].min())
            nrmse[c] = rmse[c] / rng if rng > 0 else float("nan")
            if not keeps_sign(A[:, k], units[c]):
                smape[c] = None
            elif units[c] in UN.UNITS:
                smape[c] = float(M.smape_for_unit(A[:, k], B[:, k], units[c]))
            else:
                smape[c] = float(M.smape(A[:, k], B[:, k]))
    else:
        rmse = {c: float("nan") for c in channels}
        nrmse = {c: float("nan") for c in channels}
        smape = {c: float("nan") for c in channels}
    deriv = {s: float(np.sqrt(dsse[j] / dn)) if dn else float("nan") for j, s in enumerate(states)}
    return SetErrors([p.name for p in pieces], [r.status for r in runs], rmse, smape, case_rmse, deriv, channels,
                     [p.name for p, r in zip(pieces, runs) if not r.ok], nrmse,
                     {p.name: r.message for p, r in zip(pieces, runs) if not r.ok},
                     np.array(block_rmse).reshape(-1, len(channels)))


def score(err: SetErrors, scale: dict) -> float:
    """Selection score: the mean over states of pooled RMSE / the state's training spread."""
    vals = [err.rmse[s] / scale[s] for s in scale]
    return float(np.mean(vals)) if vals else float("nan")


def evaluate_set(models: dict, attribute: str | None, pieces: list[Piece], judge: Judge, executor, progress=None,
                 label: str = "free run") -> SetErrors:
    """Free-run every piece with the model of its group (in parallel batches) and pool the errors."""
    groups: dict = {}
    for i, p in enumerate(pieces):
        groups.setdefault(id(model_for(models, attribute, p)), []).append(i)
    jobs, order = [], []
    n_batches = max(1, 2 * executor.jobs)
    for idx in groups.values():
        m = model_for(models, attribute, pieces[idx[0]])
        for chunk in np.array_split(np.array(idx), min(n_batches, len(idx))):
            jobs.append((m, [pieces[i] for i in chunk], judge, True))
            order += list(chunk)
    runs_nested = executor.map(free_run_batch, jobs, progress, label)
    runs = [None] * len(pieces)
    for i, r in zip(order, (r for batch in runs_nested for r in batch)):
        runs[i] = r
    return errors(pieces, runs, judge)
