"""Free runs of identified models over pieces, and the errors tmscal reports for them.

A *switched* model is a dict ``{group: SindyModel}`` with the case attribute that selects the
group (``None`` for a single global model). Every free run starts from the piece's first
filtered state, takes its measured inputs and disturbances, and is compared with the **raw**
measurements. A run that diverges (leaves the state bounds, or becomes non-finite) counts as
diverged and is left out of the error pools.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmscal import metrics as M
from tmscal.data.units import UNITS
from tmscal.identify.pieces import Piece
from tmscal.identify.sindy_model import SindyModel
from tmscal.models.simulate import simulate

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

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def model_for(models: dict, attribute: str | None, piece: Piece) -> SindyModel:
    """The model of a switched set that applies to ``piece`` (the global one without an attribute)."""
    if attribute is None or None in models:
        return models[None]
    key = piece.attrs.get(attribute)
    if key not in models:
        raise KeyError(f"no model for {attribute} = {key!r} (piece {piece.name!r}); models exist for {sorted(map(str, models))}")
    return models[key]


def free_run_batch(job: tuple) -> list[FreeRun]:
    """Free runs of ``job = (model, pieces)`` or ``(model, pieces, with_derivatives)`` (module-level,
    for the executor; the model's CasADi form is built once per batch)."""
    model, pieces, *rest = job
    m = model.to_model("free_run")
    return [free_run(model, p, m, with_derivatives=bool(rest and rest[0])) for p in pieces]


def free_run(model: SindyModel, piece: Piece, m=None, *, with_derivatives: bool = False) -> FreeRun:
    """Free run of one piece (``m``: the model's CasADi form, if already built); with
    ``with_derivatives`` also the right-hand side's squared error against the derivative estimates
    (for the reported sets only: the sweep's many free runs do not need it)."""
    m = m if m is not None else model.to_model("free_run")
    res = simulate(m, piece.t, piece.x[0], piece.u, piece.d)
    deriv = None
    if with_derivatives and piece.x_dot is not None:
        deriv = np.sum((model.rhs(piece.x, piece.u, piece.d) - piece.x_dot) ** 2, axis=0)
    if not res.success:
        return FreeRun(piece.name, res.status, res.t_diverged, res.state_diverged, deriv_sse=deriv)
    y = model.algebraic(res.x, piece.u, piece.d)
    return FreeRun(piece.name, "ok", x=res.x, y=y, deriv_sse=deriv)


@dataclass
class SetErrors:
    """Errors of a model over one set of pieces.

    Attributes
    ----------
    names : list of str
        Piece names.
    status : list of str
    rmse : dict
        Channel -> RMSE pooled over the pieces that did not diverge (NaN if all did).
    smape : dict
        Channel -> SMAPE (%) pooled likewise (temperatures in K, flows with their floor).
    case_rmse : ndarray, shape (n_pieces, n_channels)
        Per piece and channel, NaN where diverged.
    deriv_rmse : dict
        State -> RMSE of the fitted right-hand side against the derivative estimates.
    channels : list of str
    """

    names: list
    status: list
    rmse: dict
    smape: dict
    case_rmse: np.ndarray
    deriv_rmse: dict
    channels: list
    diverged: list = field(default_factory=list)

    @property
    def n_diverged(self) -> int:
        return len(self.diverged)


def errors(pieces: list[Piece], runs: list[FreeRun], states: list[str], outputs: list[str], units: dict) -> SetErrors:
    """Pool free-run errors of ``runs`` against the raw measurements of ``pieces``."""
    channels = [*states, *outputs]
    case_rmse = np.full((len(pieces), len(channels)), np.nan)
    true, pred = [], []
    dsse, dn = np.zeros(len(states)), 0
    for i, (p, r) in enumerate(zip(pieces, runs)):
        if r.deriv_sse is not None:
            dsse += r.deriv_sse
            dn += p.n
        if not r.ok:
            continue
        a, b = np.hstack([p.x_raw, p.y_raw]), np.hstack([r.x, r.y])
        case_rmse[i] = np.sqrt(np.mean((a - b) ** 2, axis=0))
        true.append(a)
        pred.append(b)
    rmse, smape = {}, {}
    if true:
        A, B = np.vstack(true), np.vstack(pred)
        for k, c in enumerate(channels):
            rmse[c] = float(M.rmse(A[:, k], B[:, k]))
            smape[c] = float(M.smape_for_unit(A[:, k], B[:, k], units[c])) if units[c] in UNITS else float(M.smape(A[:, k], B[:, k]))
    else:
        rmse = {c: float("nan") for c in channels}
        smape = {c: float("nan") for c in channels}
    deriv = {s: float(np.sqrt(dsse[j] / dn)) if dn else float("nan") for j, s in enumerate(states)}
    return SetErrors([p.name for p in pieces], [r.status for r in runs], rmse, smape, case_rmse, deriv, channels,
                     [p.name for p, r in zip(pieces, runs) if not r.ok])


def score(err: SetErrors, scale: dict) -> float:
    """Selection score: the mean over states of pooled RMSE / the state's training spread."""
    vals = [err.rmse[s] / scale[s] for s in scale]
    return float(np.mean(vals)) if vals else float("nan")


def decoupled(model: SindyModel, j: int) -> SindyModel:
    """State ``j``'s equation alone, the other states read as measured disturbances."""
    others = [s for k, s in enumerate(model.states) if k != j]
    return SindyModel(
        terms=model.terms, coef=model.coef[:, [j]], active=model.active[:, [j]], states=[model.states[j]],
        inputs=model.inputs, disturbances=[*others, *model.disturbances], outputs=model.outputs,
        output_terms=model.output_terms, output_coef=model.output_coef, output_active=model.output_active,
        rescales=model.rescales,
    )


def decoupled_rmse(model: SindyModel, pieces: list[Piece]) -> np.ndarray:
    """Per state, the free-run RMSE of its equation alone (other states measured), pooled over
    ``pieces``; ``inf`` where it diverges on any piece.

    This scores each state's equation on simulation error without the others' errors feeding
    in, so a λ can be chosen per state.

    Returns
    -------
    ndarray, shape (n_x,)
    """
    n_x = len(model.states)
    out = np.zeros(n_x)
    for j in range(n_x):
        sub = decoupled(model, j)
        m = sub.to_model(f"decoupled_{model.state_names[j]}")
        others = [k for k in range(n_x) if k != j]
        sse, n = 0.0, 0
        for p in pieces:
            res = simulate(m, p.t, p.x[:1, j], p.u, np.hstack([p.x[:, others], p.d]))
            if not res.success:
                sse = np.inf
                break
            sse += float(np.sum((res.x[:, 0] - p.x_raw[:, j]) ** 2))
            n += p.n
        out[j] = np.sqrt(sse / n) if np.isfinite(sse) and n else np.inf
    return out
