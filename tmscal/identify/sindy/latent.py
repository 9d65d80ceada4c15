"""Unmeasured (latent) states: a learned linear memory of the inputs, fitted on free-run error.

A wall's heat flux answers its air temperatures through hours of conduction in nodes nobody
logs; a rig's sensor follows a heater block nobody logs. Filtered input copies
(:mod:`~tmscal.identify.sindy.input_filters`) give a model such a memory with time constants
fixed beforehand. This rung learns it: ``n`` latent states ``z`` with

    ż = A z + B u_c,        ẋ = f(x, u, d) + K z

``u_c`` the logged inputs (the commands), ``f`` the best lower rung's model, ``A`` (n × n),
``B`` (n × n_u) and ``K`` (n_x × n) new parameters. Everything (``f``'s active coefficients too)
is fitted at once by :func:`tmscal.identify.estimate.estimate` on the free-run error of the
measured states over training segments, each segment's ``z`` start estimated with it. The
start is the lower rung itself (``K = 0``; ``A`` diagonal with time constants around the data's
slowest, ``B`` the mean of the inputs), so the fit begins at the lower rung's validation error,
and the rung keeps the fit only when it does better there.

Like a filtered copy, a latent state is made of the inputs alone, so on a time split it starts
where the logged inputs before the piece (:attr:`Piece.u_lead`) have brought it, else at rest
(its steady state for the piece's first input), and the fitted model reads it as an input
column (:func:`apply_latent`); :meth:`SindyModel.to_model` with ``commands=True`` carries it as
a state (``meta["latent"]``), which a caller starts at ``-A⁻¹ B u_c(0)``.
"""

from __future__ import annotations

import time
from dataclasses import replace

import casadi as ca
import numpy as np
from scipy.linalg import expm

from tmscal.errors import ConfigError, TmscalError
from tmscal.identify import evaluate as E
from tmscal.identify.estimate import Case, estimate
from tmscal.identify.pieces import Piece
from tmscal.identify.runner import IdentifyWarning
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.terms import Library, Term
from tmscal.models.protocol import Model, Signal

MAX_ITER = 100
"""Residual evaluations of the latent fit (the refit on train + validation takes half)."""


def latent_names(n: int, taken) -> list[str]:
    """``latent1 .. latentN``, with a trailing ``_`` added while a name is a channel's."""
    out = []
    for i in range(1, n + 1):
        name = f"latent{i}"
        while name in taken:
            name += "_"
        out.append(name)
    return out


def discrete(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """The exact step of ``ż = A z + B u`` with ``u`` held over ``dt``: ``(Φ, Γ)``."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    E_ = expm(M * dt)
    return E_[:n, :n], E_[:n, n:]


def rest(A: np.ndarray, B: np.ndarray, u0: np.ndarray) -> np.ndarray:
    """The steady state ``-A⁻¹ B u0`` (0 where ``A`` is singular)."""
    try:
        return -np.linalg.solve(A, B @ u0)
    except np.linalg.LinAlgError:
        return np.zeros(A.shape[0])


def commands(p: Piece, n_in: int) -> np.ndarray:
    """The logged inputs of a prepared piece, shape (n, n_in): the commands before any lag."""
    return (p.u_cmd if p.u_cmd is not None else p.u)[:, :n_in]


def latent_series(p: Piece, A: np.ndarray, B: np.ndarray, n_in: int, held: bool = False) -> np.ndarray:
    """``z`` over the piece, shape (n, n_latent), run from rest over the lead-in and the piece:
    at the samples, or (``held``) the mean of each sample's value and the next, the value a
    free run that holds it over the step should read (holding ``z(t_k)`` lags it by half a step)."""
    dt = float(p.t[1] - p.t[0]) if p.n > 1 else 1.0
    u = commands(p, n_in)
    lead = p.u_lead[:, :n_in] if p.u_lead is not None and len(p.u_lead) else np.zeros((0, n_in))
    U = np.vstack([lead, u])
    Phi, Gam = discrete(A, B, dt)
    z = np.empty((len(U) + 1, A.shape[0]))
    z[0] = rest(A, B, U[0])
    drive = U @ Gam.T
    for k in range(len(U)):
        z[k + 1] = Phi @ z[k] + drive[k]
    z = 0.5 * (z[:-1] + z[1:]) if held else z[:-1]
    return z[len(lead):]


def apply_latent(pieces: list[Piece], model: SindyModel) -> list[Piece]:
    """New pieces whose inputs are ``model``'s: the fitted inputs, then its latent states'
    series over each step (from ``meta["latent"]``); the pieces given are not changed."""
    lat = model.meta["latent"]
    A, B, n_in = np.asarray(lat["A"]), np.asarray(lat["B"]), len(lat["sources"])
    n_fit = len(model.inputs) - A.shape[0]
    return [replace(p, u=np.hstack([p.u[:, :n_fit], latent_series(p, A, B, n_in, held=True)])) for p in pieces]


def with_latent(base: SindyModel, A, B, K, names: list[str], sources: list[str], units: list[str]) -> SindyModel:
    """``base`` with latent states ``names`` read as inputs by one linear term each (weights
    ``K``, shape (n_x, n)), their dynamics ``(A, B)`` over the commands ``sources`` in ``meta``."""
    terms = Library([*base.terms.terms, *(Term.of(n) for n in names)], [*base.terms.variables, *names])
    K = np.asarray(K, dtype=float)
    n = len(names)
    unit = units[0] if len(set(units)) == 1 else "1"
    return base._replace(
        terms=terms, inputs=(*base.inputs, *(Signal(nm, unit) for nm in names)),
        coef=np.vstack([base.coef, K.T]), active=np.vstack([base.active, np.ones((n, len(base.states)), bool)]),
        meta={**base.meta, "latent": {"states": list(names), "sources": list(sources), "A": np.asarray(A).tolist(),
                                      "B": np.asarray(B).tolist(), "x0": "steady state -A^-1 B u(0) of the first command"}},
    )


def _parametric(model: SindyModel, n_in: int) -> Model:
    """``model`` in the fit's form: states ``[x; z]``, inputs ``[fitted inputs; commands]``,
    parameters ``[θ; vec(A); vec(B)]`` (row-major), outputs the states."""
    lat = model.meta["latent"]
    n_l, n_x = len(lat["states"]), len(model.states)
    n_fit = len(model.inputs) - n_l
    n_th = int(model.active.sum())
    x = ca.SX.sym("x", n_x + n_l)
    u = ca.SX.sym("u", n_fit + n_in)
    d = ca.SX.sym("d", len(model.disturbances))
    p = ca.SX.sym("p", n_th + n_l * n_l + n_l * n_in)
    z = x[n_x:]
    seen = ca.vertcat(u[:n_fit], z)
    xdot, _ = model._expressions(x[:n_x], seen, d, p[:n_th])
    A = ca.reshape(p[n_th:n_th + n_l * n_l], n_l, n_l).T
    B = ca.reshape(p[n_th + n_l * n_l:], n_in, n_l).T
    zdot = ca.mtimes(A, z) + ca.mtimes(B, u[n_fit:])
    states = (*model.states, *(Signal(nm) for nm in lat["states"]))
    inputs = (*model.inputs[:n_fit], *(Signal(f"{s}_cmd") for s in lat["sources"]))
    p0 = np.concatenate([model.theta, np.ravel(lat["A"]), np.ravel(lat["B"])])
    return Model.from_expressions(
        "latent_fit", x=x, u=u, d=d, p=p, xdot=ca.vertcat(xdot, zdot), y=x, states=states, inputs=inputs,
        disturbances=model.disturbances, outputs=states, params=tuple(Signal(f"p{i}") for i in range(p0.size)),
        p_value=p0,
    )


def _unpack(model: SindyModel, q: np.ndarray) -> SindyModel:
    lat = model.meta["latent"]
    n_l, n_in, n_th = len(lat["states"]), len(lat["sources"]), int(model.active.sum())
    out = model.with_theta(q[:n_th])
    out.meta = {**model.meta, "latent": {**lat, "A": q[n_th:n_th + n_l * n_l].reshape(n_l, n_l).tolist(),
                                         "B": q[n_th + n_l * n_l:].reshape(n_l, n_in).tolist()}}
    return out


def fit(model: SindyModel, pieces: list[Piece], segment_samples: int, n_segments: int, seed: int, max_iter: int,
        ridge: float = 0.0):
    """Fit every parameter of a latent ``model`` (θ, A, B) on the free-run error of its measured
    states over segments of ``pieces`` (prepared for the base model: the fitted inputs without
    the latent columns), each segment's latent start estimated.

    Returns
    -------
    (EstimateResult, SindyModel)
    """
    lat = model.meta["latent"]
    n_l, n_in = len(lat["states"]), len(lat["sources"])
    A, B = np.asarray(lat["A"]), np.asarray(lat["B"])
    n_fit = len(model.inputs) - n_l
    n_x = len(model.states)
    cases = []
    for p in pieces:
        z = latent_series(p, A, B, n_in)
        cases.append(Case(p.t, np.hstack([p.x, z]), np.hstack([p.u[:, :n_fit], commands(p, n_in)]), p.d, p.name, y=p.x))
    L = int(min(segment_samples, max(p.n for p in pieces)))
    pm = _parametric(model, n_in)
    res = estimate(pm, pm.p, cases, outputs=list(range(n_x)), free_x0=list(range(n_x, n_x + n_l)),
                   segment_samples=L, n_segments=n_segments, seed=seed, max_iter=max_iter, ridge=ridge,
                   keep_jacobian=False, what="latent states")
    return res, _unpack(model, res.p)


def strip(model: SindyModel) -> tuple[SindyModel, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """``model`` without its latent states (its last terms and inputs), and their ``A, B, K`` and names."""
    lat = model.meta.get("latent")
    if not lat:
        n_x = len(model.states)
        return model, np.zeros((0, 0)), np.zeros((0, 0)), np.zeros((n_x, 0)), []
    names, m = list(lat["states"]), len(lat["states"])
    terms = Library(model.terms.terms[:-m], [v for v in model.terms.variables if v not in names])
    meta = {k: v for k, v in model.meta.items() if k != "latent"}
    core = model._replace(terms=terms, inputs=model.inputs[:-m], coef=model.coef[:-m], active=model.active[:-m], meta=meta)
    return core, np.asarray(lat["A"]), np.asarray(lat["B"]), model.coef[-m:].T.copy(), names


def start(base: SindyModel, n: int, taus: list[float], sources: list[str], units: list[str]) -> SindyModel:
    """The latent model of ``n`` states that is ``base``: the latent states ``base`` has, as
    fitted, and new ones uncoupled (their weights 0), with the time constants ``taus`` (the
    last ones are used), each following the mean of the commands."""
    core, A0, B0, K0, old = strip(base)
    k = n - len(old)
    if k <= 0:
        raise ConfigError(f"latent.n_states = {n}: the rung it would extend already has {len(old)} latent states")
    taken = {*core.state_names, *(s.name for s in core.inputs), *(s.name for s in core.disturbances), *core.output_names, *old}
    names = old + latent_names(k, taken)
    new_t = np.asarray(taus[-k:])
    A = np.zeros((n, n))
    A[: len(old), : len(old)] = A0
    A[len(old):, len(old):] = np.diag(-1.0 / new_t)
    B = np.vstack([B0.reshape(len(old), len(sources)), np.tile((1.0 / new_t)[:, None], (1, len(sources))) / len(sources)])
    K = np.hstack([K0, np.zeros((len(core.states), k))])
    return with_latent(core, A, B, K, names, sources, units)


START_GRID = 8
"""Time constants tried for the new latent states' start (each a least-squares fit of the
derivatives, then one free run of the training pieces)."""


def start_grid(dt: float, n_min: int) -> list[float]:
    """The time constants a new latent state's start is tried with: geometric from two steps to
    a fifth of the shortest piece (the quick linear fit's time constants are those of the
    measured states: a hidden one may be faster or slower)."""
    hi = max((n_min - 1) * dt / 5, 2 * dt)
    lo = min(2 * dt, hi)
    return sorted({float(f"{v:.4g}") for v in np.geomspace(lo, hi, START_GRID)})


def regressed(model: SindyModel, pieces: list[Piece], targets: list[np.ndarray] | None = None) -> SindyModel | None:
    """``model`` with its active state coefficients (the latent weights ``K`` too) fitted by
    least squares to the pieces' derivative estimates (or ``targets``, one (n, n_x) array per
    piece), the latent series given by its ``(A, B)`` (the pieces without the latent columns);
    None where the fit is singular."""
    lp = apply_latent(pieces, model)
    rows, tg = [], []
    for j, p in enumerate(lp):
        col = model._cols(p.x, p.u, p.d)
        Y = model._algebraic_cols(col, p.n)
        col.update({name: Y[:, k] for k, name in enumerate(model.output_names)})
        scaled = model._scaled(col)
        Z = np.column_stack([scaled[v] for v in model.terms.variables]) if model.terms.variables else np.zeros((p.n, 0))
        rows.append(np.asarray(model.terms.evaluate(Z)))
        tg.append(p.x_dot if targets is None else targets[j])
    Th, Xd = np.vstack(rows), np.vstack(tg)
    coef = np.zeros_like(model.coef)
    for j, name in enumerate(model.state_names):
        r = model._rescale_of(name)
        mask = model.active[:, j]
        sol, *_ = np.linalg.lstsq(Th[:, mask], Xd[:, j] * (r.factor if r is not None else 1.0), rcond=None)
        if not np.all(np.isfinite(sol)):
            return None
        coef[mask, j] = sol
    return model._replace(coef=coef)


# --- the ladder rung ---------------------------------------------------------------------------
def select(recipe, data, earlier: list, executor, progress):
    """The latent rung of ``recipe`` (``latent.n_states``) on the best of the ``earlier`` rungs'
    candidates: fitted on training, kept only where it beats its start on validation."""
    from tmscal.identify import runner as RN
    from tmscal.identify.sindy import pipeline as P

    n = recipe.latent.n_states
    fitted = [(i, c) for i, c in enumerate(earlier) if isinstance(c, P.SindyCandidate) and c.recipe.latent.n_states < n]
    if not fitted:
        raise ConfigError("latent.n_states: the latent rung extends the best of the rungs fitted before it (with fewer "
                          "latent states); list it after them in [[ladder]]")
    _, base = RN._parsimonious(fitted)
    if base.selected.kind != "global":
        raise ConfigError("latent.n_states: the best lower rung is a switched model set; latent states extend one global model")
    t0 = time.perf_counter()
    (opt,) = base.selected.options.values()
    roles, sc = data.roles, data.scales
    sources = list(roles.inputs)
    if not sources:
        raise ConfigError("latent.n_states: the latent states follow the inputs, and the recipe has none")
    units = [data.units[c] for c in sources]
    train, val = base.pieces["train"], base.pieces["validation"]
    lat0, lat_oe, tried = _start(opt.model, n, sc, sources, units, train, base)
    seg_s, n_seg = base.recipe.refine.horizons()[-1]  # the longest horizon: the free runs judged are whole pieces
    L = max(2, round(float(seg_s) / sc.dt) + 1)
    warnings, info = [], {"status": "failed", "message": "", "n_latent": n}
    best, best_err = _option(start(opt.model, n, [sc.tau_slow] * n, sources, units), val, base,
                             "latent start (the lower rung)", None)
    # the fit from the start of least training error among the lower rung and the derivative fits, then (a
    # second basin) from the output-error start: each start and fit kept only where it is better on validation
    for k, s0 in enumerate([lat0, lat_oe]):
        if s0 is None:
            continue
        if k or tried[0][1] > min((v for _, v in tried[1:-1]), default=np.inf):  # a fitted start, not the lower rung
            cand, err = _option(s0, val, base, "latent start (fitted)", None)
            if cand.key < best.key:
                best, best_err = cand, err
        try:
            res, model = fit(s0, train, L, int(n_seg), recipe.seed, MAX_ITER, recipe.refine.ridge)
            rinfo = {**res.to_dict(), "n_latent": n, "segment_s": float(seg_s), "starts": tried,
                     "start": "output error" if k else "lower rung or derivatives"}
            cand, err = _option(model, val, base, "latent refined", rinfo)
            if not k:
                info = rinfo
            if cand.key < best.key or (not k and cand.key <= best.key):
                best, best_err, info = cand, err, rinfo
        except TmscalError as exc:
            info["message"] = str(exc)
            warnings.append(IdentifyWarning("latent_failed", f"the fit of {n} latent state(s) from the "
                                            f"{'output-error' if k else 'first'} start failed ({exc}); the rung "
                                            "keeps the better of its starts and other fit"))
    best.refine = info
    sel = P.Selection("global", {None: best.model}, {None: best}, best_err, best.score)
    pieces = {s: apply_latent(base.pieces[s], best.model) for s in ("train", "validation", "test")}
    stage_s = {**base.stage_s, "latent": time.perf_counter() - t0}
    return replace(base, recipe=base.recipe.model_copy(update={"latent": recipe.latent}), pieces=pieces, sweep=[best],
                   candidates=[sel], selected=sel, stage_s=stage_s, warnings=[*base.warnings, *warnings],
                   auto={**base.auto, "latent start time constants (s)": [float(f"{-1 / v:.4g}") for v in np.diag(lat0.meta["latent"]["A"])],
                         "latent output-error start time constants (s)": [] if lat_oe is None else
                         [float(f"{-1 / v:.4g}") for v in np.diag(lat_oe.meta["latent"]["A"])]})


def _start(model: SindyModel, n: int, sc, sources, units, train: list[Piece], base) -> tuple[SindyModel, SindyModel | None, list]:
    """The start of the latent fit: for each time constant of :func:`start_grid` (the new states
    at it and four times it, ...), the coefficients fitted to the derivatives, free-run over the
    training pieces; the one of least error (the lower rung itself, uncoupled, if none is better).
    And the output-error start (:func:`_oe_start`), a second basin the rung is also fitted from.

    Returns the start, the output-error start (None where its fit failed) and ``[τ, training
    score]`` of each tried (the output-error start last)."""
    scale = base.scale
    k = n - len((model.meta.get("latent") or {}).get("states", []))
    best = start(model, n, [sc.tau_slow] * n, sources, units)
    best_score = _train_score(best, train, base.judge, scale)
    tried = [["lower rung", best_score]]
    for tau in start_grid(sc.dt, sc.n_min):
        cand = regressed(start(model, n, [tau * 4.0**i for i in range(k)], sources, units), train)
        if cand is None:
            continue
        score = _train_score(cand, train, base.judge, scale)
        tried.append([tau, score])
        if score < best_score:
            best, best_score = cand, score
    oe, oe_tau = _oe_start(model, n, sc, sources, units, train)
    tried.append([f"output error (τ {', '.join(f'{v:.4g}' for v in oe_tau)} s)",
                  float("inf") if oe is None else _train_score(oe, train, base.judge, scale)])
    return best, oe, tried


def oe_spreads(n: int, dt: float, n_max: int) -> list[np.ndarray]:
    """The latent time constants the output-error start is tried at: ``n`` of them a factor 8
    apart, the slowest the longest piece's duration, a quarter of it, or a sixteenth (at least
    two steps; the fit moves them, they only pick its basin: the latent states are there for
    the slow memory the measured states cannot hold)."""
    hi = max((n_max - 1) * dt, 4 * dt)
    return [np.maximum(hi / 4.0**s / 8.0 ** np.arange(n), 2 * dt) for s in (0, 1, 2)]


def _oe_start(model: SindyModel, n: int, sc, sources, units, train: list[Piece]) -> tuple[SindyModel | None, list]:
    """``n`` latent states (those ``model`` has replaced) with the dynamics of a linear
    output-error fit of the measured states and ``n`` latent states
    (:func:`tmscal.identify.sindy.latent_oe.fit`), and ``model``'s coefficients with their
    weights regressed on that fit's derivatives along the training pieces (None where it fails),
    and the fit's latent time constants (s)."""
    from tmscal.identify.sindy import latent_oe

    n_in = len(sources)
    oe = latent_oe.fit(train, n_in, n, sc.dt, oe_spreads(n, sc.dt, sc.n_max))
    if oe is None:
        return None, []
    n_x = len(model.states)
    A, B = oe["A"], oe["B"]
    core = strip(model)[0]
    taken = {*core.state_names, *(s.name for s in core.inputs), *(s.name for s in core.disturbances), *core.output_names}
    cand = with_latent(core, A[n_x:, n_x:], B[n_x:, :n_in], np.zeros((n_x, n)), latent_names(n, taken), sources, units)
    targets = []
    for p in train:
        z = latent_series(p, A[n_x:, n_x:], B[n_x:, :n_in], n_in, held=True)
        w = np.hstack([commands(p, n_in), p.d, np.ones((p.n, 1))])
        targets.append(np.hstack([p.x, z]) @ A[:n_x].T + w @ B[:n_x].T)
    return regressed(cand, train, targets), oe["tau"]


def _train_score(model: SindyModel, train: list[Piece], judge, scale) -> float:
    pieces = apply_latent(train, model)
    err = E.errors(pieces, E.free_run_batch((model, pieces, judge)), judge)
    return float("inf") if err.n_diverged else float(E.score(err, scale))


def _option(model: SindyModel, val: list[Piece], base, stage: str, info):
    """An :class:`~tmscal.identify.sindy.pipeline.Option` of ``model`` and its validation errors."""
    from tmscal.identify.sindy import pipeline as P

    pieces = apply_latent(val, model)
    runs = E.free_run_batch((model, pieces, base.judge))
    err = E.errors(pieces, runs, base.judge)
    probe = apply_latent(P._sample(base.pieces["train"], P.STABILITY_TRAIN_CASES, base.recipe.seed), model)
    o = P.Option(None, float("nan"), stage, model, runs, err.n_diverged, E.score(err, base.scale), model.n_active, info,
                 P._divergences(model, probe, base.judge))
    return o, err


def refit(cand, executor, progress) -> tuple[dict, dict, list]:
    """The selected latent model fitted again on train + validation from its own parameters (in
    half the iterations); the selected one is kept, with a warning, if the refit fails or diverges
    on more of those pieces. Returns the final models, what was done, warnings."""
    from tmscal.identify.sindy import pipeline as P

    (o,) = cand.selected.options.values()
    info = {"enabled": cand.recipe.split.refit, "fitted_on": "train", "groups": {}}
    if not cand.recipe.split.refit or o.stage != "latent refined":
        return {None: o.model}, info, []
    info["fitted_on"] = "train + validation"
    n_fit = len(o.model.inputs) - len(o.model.meta["latent"]["states"])
    fit_pieces = [replace(p, u=p.u[:, :n_fit]) for p in cand.pieces["train"] + cand.pieces["validation"]]
    warnings, kept, model = [], "refit", o.model
    try:
        res, new = fit(o.model, fit_pieces, o.refine["segment_samples"], o.refine["n_segments"], cand.recipe.seed,
                       MAX_ITER // 2, cand.recipe.refine.ridge)
        rinfo = res.to_dict()
        probe = P._sample(fit_pieces, P.STABILITY_TRAIN_CASES, cand.recipe.seed)
        n_new = P._divergences(new, apply_latent(probe, new), cand.judge)
        n_old = P._divergences(o.model, apply_latent(probe, o.model), cand.judge)
        if n_new > n_old:
            kept = "selected"
            warnings.append(IdentifyWarning("refit_rejected", f"the latent model refitted on train + validation diverges on "
                                            f"{n_new} of {len(probe)} of those pieces, the selected one on {n_old}: the "
                                            "selected model (fitted on training only) is used", degrades=False))
        else:
            model = new
    except TmscalError as exc:
        kept, rinfo = "selected", {"status": "failed", "message": str(exc)}
        warnings.append(IdentifyWarning("refine_failed", f"the refit of the latent model failed ({exc}); the selected "
                                        "model (fitted on training only) is used"))
    info["groups"]["global"] = {"kept": kept, "pieces": len(fit_pieces), "n_active": model.n_active, "refine": rinfo}
    return {None: model}, info, warnings
