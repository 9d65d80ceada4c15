"""The sparse regressions of the pipeline: algebraic outputs, then state derivatives, one model per λ.

Both regressions work from the Gram ``ΘᵀΘ`` accumulated piece by piece
(:mod:`tmscal.identify.sindy.gram`), so Θ is never held whole. The state library reads the outputs
as the *output equations predict them* (noise-free, and exactly what the model sees in free
run), not as measured.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmscal.errors import ConfigError
from tmscal.identify.sindy import terms as T
from tmscal.identify.sindy.gram import Gram, SparseFit, accumulate_gram, lasso_gram, stlsq_sweep
from tmscal.identify.pieces import Piece, Roles
from tmscal.identify.sindy.model import SindyModel
from tmscal.identify.sindy.stability import constrain_row
from tmscal.identify.summary import is_flow, is_temperature, quantity
from tmscal.models.protocol import Signal
from tmscal.signals.scaling import ChannelRescale


@dataclass
class FitSetup:
    """What a fit needs besides the data: channels, libraries, rescales, optimiser settings."""

    roles: Roles
    units: dict
    library: T.Library
    output_library: T.Library
    rescales: list
    optimizer: object
    normalize_columns: bool
    normalize_targets: bool
    relations: list  # LinearRelation among outputs: dependent outputs are reconstructed
    stability: object = None  # StabilitySpec: contraction constraints on the state equations
    bounds: dict = field(default_factory=dict)  # channel -> evaluate.Bound: the models' states' and outputs' bounds


def build_library(spec, variables: list[str], default_vars: list[str]) -> T.Library:
    """A library from a recipe's ``[library]`` table over ``variables``."""
    fams = []
    pvars = spec.vars if spec.vars is not None else default_vars
    unknown = sorted(set(pvars) - set(variables))
    if unknown:
        raise ConfigError(f"library.vars {unknown} are not channels of the model ({variables})")
    if spec.degree > 0 or spec.include_bias:
        fams.append(T.polynomial(pvars, spec.degree, spec.include_bias) if spec.degree > 0 else [T.ONE])
    for inv in spec.inverse:
        fams.append(T.inverse(inv.vars, inv.offset, inv.floor))
    for fam in spec.families:
        fams.append(T.family_from_spec(fam))
    lib = T.library(variables, T.combine(*fams))
    unused = sorted(set(lib.used_variables) - set(variables))
    if unused:
        raise ConfigError(f"library terms read {unused}, which are not channels of the model ({variables})")
    return lib


def rescales_for(recipe_scaling, roles: Roles, units: dict, train: list[Piece]) -> list[ChannelRescale]:
    """Explicit per-channel rescales, then the z-score (eq. 3.3, fitted on training pieces) on top."""
    out = {}
    for name, r in recipe_scaling.rescale.items():
        if name not in roles.all:
            raise ConfigError(f"scaling.rescale.{name}: not a channel of the recipe ({roles.all})")
        if r.factor is None:
            out[name] = ChannelRescale.between_units(name, units[name], r.unit)
        else:
            out[name] = ChannelRescale(name, r.factor, r.offset, r.unit or f"{units[name]}×{r.factor:g}")
    if recipe_scaling.zscore:
        data = _stack(train, roles)
        for k, name in enumerate(roles.all):
            prior = out.get(name, ChannelRescale(name, 1.0, 0.0, units[name]))
            v = prior.apply(data[:, k])
            mu, sd = float(v.mean()), float(v.std())
            if sd == 0:
                continue  # a constant channel stays as it is
            out[name] = ChannelRescale(name, prior.factor / sd, (prior.offset - mu) / sd, "z")
    return [out[n] for n in roles.all if n in out]


def _stack(pieces: list[Piece], roles: Roles) -> np.ndarray:
    return np.vstack([np.hstack([p.x, p.u, p.d, p.y]) for p in pieces])


def _scaled_cols(names: list[str], arrays: list[np.ndarray], rescales) -> dict:
    r = {s.channel: s for s in rescales}
    cols = {}
    for names_k, a in zip(names, arrays):
        for j, n in enumerate(names_k):
            cols[n] = r[n].apply(a[:, j]) if n in r else a[:, j]
    return cols


def _theta(lib: T.Library, cols: dict) -> np.ndarray:
    n = len(next(iter(cols.values())))
    Z = np.column_stack([cols[v] for v in lib.variables]) if lib.variables else np.zeros((n, 0))
    return lib.evaluate(Z)


def _sweep(gram: Gram, thresholds, setup: FitSetup, base: np.ndarray | None = None) -> list[SparseFit]:
    """One sparse fit per threshold; with ``base`` (shape (n_features, n_targets)) the fit is a
    sparse correction of those coefficients, thresholded on the same scale as a full fit."""
    # a term that is zero on every sample (a valve a configuration never opens) cannot be
    # normalised or fitted: it is left out, its coefficient stays zero (or the base's)
    live = np.diag(gram.G) > 0
    if not live.all():
        sub = Gram(gram.G[np.ix_(live, live)], gram.b[live], gram.yy, gram.n_samples)
        fits = _sweep(sub, thresholds, setup, None if base is None else base[live])
        for f in fits:
            coef = np.zeros((f.coef.shape[0], live.size)) if base is None else base.T.copy()
            coef[:, live] = f.coef
            f.coef, f.support = coef, coef != 0
        return fits
    scale = np.ones(gram.b.shape[1])
    if setup.normalize_targets:
        # the rms of what the library can explain (its least-squares fit), not of the noisy
        # target: a slow state's derivative is mostly noise, and would lose every term
        norms = np.sqrt(np.diag(gram.G))
        Gn = gram.G / np.outer(norms, norms)
        xi = np.linalg.lstsq(Gn, gram.b / norms[:, None], rcond=None)[0]
        scale = np.sqrt(np.maximum(np.einsum("pi,pq,qi->i", xi, Gn, xi), 0) / gram.n_samples)
        scale = np.where(scale > 0, scale, 1.0)
    b = gram.b if base is None else gram.b - gram.G @ base
    b = b / scale
    opt = setup.optimizer
    root_n = np.sqrt(gram.n_samples)
    if opt.method == "stlsq":
        fits = stlsq_sweep(gram.G, b, gram.n_samples, [c * root_n for c in thresholds], opt.alpha,
                           max_iter=opt.max_iter, normalize_columns=setup.normalize_columns)
    else:
        fits = [lasso_gram(gram.G, b, gram.n_samples, c, normalize_columns=setup.normalize_columns, unbias=True) for c in thresholds]
    for f in fits:
        f.coef = f.coef * scale[:, None]
        if base is not None:
            f.coef = f.coef + base.T
            f.support = f.coef != 0
    return fits


def _gram(pieces, theta_of, target_of) -> Gram:
    return accumulate_gram((theta_of(p), target_of(p)) for p in pieces)


def output_regression(setup: FitSetup, outputs: list[str]):
    """``(theta_of, target_of)`` of the output equations of ``outputs``: a piece's library
    columns (from its states, inputs and disturbances) and its rescaled output readings."""
    roles, lib = setup.roles, setup.output_library

    def theta_of(p):
        return _theta(lib, _scaled_cols([roles.states, roles.inputs, roles.disturbances], [p.x, p.u, p.d], setup.rescales))

    def target_of(p):
        cols = _scaled_cols([roles.outputs], [p.y], setup.rescales)
        return np.column_stack([cols[n] for n in outputs])

    return theta_of, target_of


def state_regression(setup: FitSetup, out_coef: np.ndarray):
    """``(theta_of, target_of)`` of the state equations: library columns with the outputs as the
    output equations ``out_coef`` predict them, and the (rescaled) state derivatives."""
    roles, lib = setup.roles, setup.library
    probe = _model(setup, np.zeros((len(lib), len(roles.states))), out_coef, {})
    resc = {r.channel: r for r in setup.rescales}
    factor = np.array([resc[n].factor if n in resc else 1.0 for n in roles.states])

    def theta_of(p):
        y_hat = probe.algebraic(p.x, p.u, p.d)
        cols = _scaled_cols([roles.states, roles.inputs, roles.disturbances, roles.outputs], [p.x, p.u, p.d, y_hat], setup.rescales)
        return _theta(lib, cols)

    def target_of(p):
        return p.x_dot * factor

    return theta_of, target_of


def fit_outputs(setup: FitSetup, train: list[Piece], validation: list[Piece], thresholds_given: list | None = None
                ) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Output equations: per output, the λ of the sweep with the least validation RMSE, or the
    λ of ``thresholds_given`` (one per output, as :func:`fit_outputs` chose them before).

    Returns
    -------
    coef : ndarray, shape (n_terms_y, n_y)
    active : ndarray of bool, same shape
    chosen : list of float
        The threshold chosen per output (NaN for an output reconstructed from a relation).
    """
    roles, lib = setup.roles, setup.output_library
    ny = len(roles.outputs)
    coef = np.zeros((len(lib), ny))
    chosen = [float("nan")] * ny
    if ny == 0:
        return coef, coef.astype(bool), chosen
    dependent = {r.target: r for r in setup.relations}
    fit_idx = [k for k, n in enumerate(roles.outputs) if n not in dependent]
    resc = {r.channel: r for r in setup.rescales}
    theta_of, target_of = output_regression(setup, [roles.outputs[k] for k in fit_idx])

    if thresholds_given is not None:
        thresholds = sorted({float(thresholds_given[k]) for k in fit_idx})
        fits = _sweep(_gram(train, theta_of, target_of), thresholds, setup) if fit_idx else []
        for j, k in enumerate(fit_idx):
            coef[:, k] = fits[thresholds.index(float(thresholds_given[k]))].coef[j]
            chosen[k] = float(thresholds_given[k])
    else:
        thresholds = setup.optimizer.thresholds
        fits = _sweep(_gram(train, theta_of, target_of), thresholds, setup)
        val_theta = [theta_of(p) for p in validation]
        val_target = [target_of(p) for p in validation]
        for j, k in enumerate(fit_idx):
            errs = [sum(float(np.sum((th @ f.coef[j] - tg[:, j]) ** 2)) for th, tg in zip(val_theta, val_target)) for f in fits]
            best = int(np.argmin(errs))
            coef[:, k] = fits[best].coef[j]
            chosen[k] = float(thresholds[best])
    # a dependent output's equation is its relation applied to the independent outputs' equations
    for k, name in enumerate(roles.outputs):
        rel = dependent.get(name)
        if rel is None:
            continue
        if any(n in resc for n in (name, *rel.coefs)):
            raise ConfigError(f"output {name!r} is reconstructed from {sorted(rel.coefs)}: rescale none of them, or set structure.use_relations = false")
        coef[:, k] = sum(c * coef[:, roles.outputs.index(n)] for n, c in rel.coefs.items())
    return coef, coef != 0, chosen


def fit_states(setup: FitSetup, train: list[Piece], out_coef: np.ndarray, base: np.ndarray | None = None
               ) -> tuple[list[SparseFit], "Contraction | None"]:
    """State equations, one :class:`SparseFit` per threshold (``coef`` shape (n_x, n_terms)); with
    ``base`` (shape (n_terms, n_x)) as sparse corrections of those coefficients.

    With ``setup.stability.contraction`` each equation is refitted on its support under the
    contraction constraints (``fit.constraints``: one row result per state), and the
    :class:`Contraction` is returned to hold later models (refined ones) to them too; else None.
    """
    gram = _gram(train, *state_regression(setup, out_coef))
    fits = _sweep(gram, setup.optimizer.thresholds, setup, base)
    spec = setup.stability
    if spec is None or not spec.contraction or not train:
        return fits, None
    contraction = Contraction.build(setup, train, out_coef, gram)
    for f in fits:
        coef, f.constraints = contraction.refit(f.coef.T, base)
        f.coef, f.support = coef.T, coef.T != 0
    return fits, contraction


def contraction_for(setup: FitSetup, pieces: list[Piece], out_coef: np.ndarray) -> "Contraction | None":
    """The contraction constraints of ``pieces``' state equations (None without ``[stability] contraction``)."""
    spec = setup.stability
    if spec is None or not spec.contraction or not pieces:
        return None
    return Contraction.build(setup, pieces, out_coef, _gram(pieces, *state_regression(setup, out_coef)))


@dataclass
class Contraction:
    """The contraction constraints (:mod:`tmscal.identify.sindy.stability`) of one training set's state
    equations: its state-regression Gram, the term Jacobians at sampled points, the norm."""

    setup: FitSetup
    gram: Gram
    D: np.ndarray  # (n_points, n_terms, n_x): ∂θ/∂x, see SindyModel.term_jacobian
    scale: np.ndarray  # (n_x,): s_i of the norm

    @classmethod
    def build(cls, setup: FitSetup, train: list[Piece], out_coef: np.ndarray, gram: Gram) -> "Contraction":
        """Points: evenly spaced training samples, and those where some channel is at its least or greatest."""
        spec = setup.stability
        X, U, Dd = (np.vstack([getattr(p, k) for p in train]) for k in ("x", "u", "d"))
        Z = np.hstack([X, U, Dd])
        idx = np.unique(np.r_[np.linspace(0, len(X) - 1, min(spec.points, len(X))).astype(int), Z.argmin(axis=0), Z.argmax(axis=0)])
        probe = _model(setup, np.zeros((len(setup.library), len(setup.roles.states))), out_coef, {})
        scale = X.std(axis=0) if spec.weights == "std" else np.ones(X.shape[1])
        return cls(setup, gram, probe.term_jacobian(X[idx], U[idx], Dd[idx]), np.where(scale > 0, scale, 1.0))

    def refit(self, coef: np.ndarray, base: np.ndarray | None = None) -> tuple[np.ndarray, list]:
        """Least squares on each equation's support under the constraints: a sparse fit's
        ``coef`` (shape (n_terms, n_x)), or its correction of ``base`` (same shape) when given.

        Returns the coefficients (same shape) and per state a ``ConstrainedRow`` (None for an
        empty equation)."""
        G, b = self.gram.G, self.gram.b
        base = np.zeros_like(coef) if base is None else base
        return self._solve(coef - base, base, lambda i, S: b[S, i] - G[S] @ base[:, i])

    def project(self, coef: np.ndarray) -> tuple[np.ndarray, list]:
        """The coefficients nearest ``coef`` (shape (n_terms, n_x)) in the Gram's metric (the
        least change of the fitted derivatives on the training data) that meet the
        constraints, each equation on its own support."""
        G = self.gram.G
        return self._solve(coef, np.zeros_like(coef), lambda i, S: G[np.ix_(S, S)] @ coef[S, i])

    def _solve(self, free: np.ndarray, fixed: np.ndarray, rhs) -> tuple[np.ndarray, list]:
        spec, G = self.setup.stability, self.gram.G
        resc = {r.channel: r for r in self.setup.rescales}
        # a term that is zero on every training sample (a valve this set never opens) cannot be
        # refitted: it stays as it is, in the fixed part of the row
        live = np.diag(G) > 0
        fixed = fixed + np.where(live[:, None], 0.0, free)
        free = np.where(live[:, None], free, 0.0)
        out, rows = fixed + free, []
        for i, name in enumerate(self.setup.roles.states):
            S = np.flatnonzero(free[:, i])
            if not len(S):
                rows.append(None)
                continue
            factor = resc[name].factor if name in resc else 1.0
            F = np.flatnonzero(fixed[:, i])
            J0 = np.einsum("pkj,k->pj", self.D[:, F, :], fixed[F, i]) / factor if len(F) else None
            norms = np.sqrt(np.diag(G)[S])
            A = G[np.ix_(S, S)] / np.outer(norms, norms) + 1e-10 * np.eye(len(S))
            row = constrain_row(A, rhs(i, S) / norms, free[S, i] * norms, self.D[:, S, :] / (factor * norms[None, :, None]), i,
                                self.scale / self.scale[i], spec.margin, J0, max_rounds=spec.max_rounds)
            out[S, i] = fixed[S, i] + row.coef / norms
            rows.append(row)
        return out, rows


def model_of(setup: FitSetup, coef, out_coef, meta=None) -> SindyModel:
    """The model of coefficients ``coef`` (n_terms, n_x) and ``out_coef`` (n_terms_y, n_y) over
    the setup's libraries and channels (with their divergence bounds)."""
    return _model(setup, coef, out_coef, meta or {})


def _model(setup: FitSetup, coef, out_coef, meta) -> SindyModel:
    roles, units, bounds = setup.roles, setup.units, setup.bounds

    def sig(names):
        return [Signal(n, units[n], *((bounds[n].lower, bounds[n].upper) if n in bounds else ())) for n in names]

    return SindyModel(
        terms=setup.library, coef=coef, states=sig(roles.states), inputs=sig(roles.inputs),
        disturbances=sig(roles.disturbances), outputs=sig(roles.outputs), output_terms=setup.output_library,
        output_coef=out_coef, rescales=setup.rescales, meta=meta,
    )


def fit_models(setup: FitSetup, train: list[Piece], validation: list[Piece], base: np.ndarray | None = None,
               output_thresholds: list | None = None) -> tuple[list[SindyModel], "Contraction | None", list[float]]:
    """One model per threshold of the sweep, with the outputs fitted once (their λ chosen on
    ``validation``, or given as ``output_thresholds``); the state equations as sparse corrections
    of ``base`` (shape (n_terms, n_x)) when given.

    Returns
    -------
    models : list of SindyModel
        Each with its :class:`SparseFit` summary in ``meta["optimizer"]``.
    contraction : Contraction or None
        The constraints the state equations were fitted under (see :func:`fit_states`).
    output_thresholds : list of float
    """
    out_coef, _, chosen = fit_outputs(setup, train, validation, output_thresholds)
    fits, contraction = fit_states(setup, train, out_coef, base)
    models = [
        _model(setup, f.coef.T, out_coef, {"threshold": t, "lambda": f.threshold, "optimizer": f.to_dict()})
        for t, f in zip(setup.optimizer.thresholds, fits)
    ]
    return models, contraction, chosen


def canonical_units(ds, roles: Roles) -> dict:
    """Unit of each channel of the recipe, as the dataset states it."""
    return {n: ds.channel(n).unit for n in roles.all}


def physics_families(roles: Roles, units: dict) -> list[dict]:
    """The physics term families the channels' units allow (``library.families = [{kind =
    "physics"}]``): heat carried by each flow between each state temperature and every other
    temperature (advection), heat rejected by air a speed drives (ram air, against the first
    temperature disturbance as the ambient), Joule heat of each current, and the power of each
    voltage (``V²``: an input in V drives a heater)."""
    temps = [c for c in roles.all if is_temperature(units[c])]
    states_t = [c for c in roles.states if is_temperature(units[c])]
    flows = [c for c in [*roles.inputs, *roles.disturbances, *roles.outputs] if is_flow(units[c])]
    speeds = [c for c in [*roles.inputs, *roles.disturbances] if quantity(units[c]) == "speed"]
    currents = [c for c in [*roles.inputs, *roles.disturbances] if quantity(units[c]) == "current"]
    voltages = [c for c in [*roles.inputs, *roles.disturbances] if quantity(units[c]) == "voltage"]
    ambient = next((c for c in roles.disturbances if is_temperature(units[c])), None)
    out = []
    pairs = [[a, b] for a in states_t for b in temps if b != a and not (b in states_t and b < a)]
    if flows and pairs:
        out.append({"kind": "advection", "flows": flows, "pairs": pairs})
    others = [c for c in states_t if c != ambient]
    if speeds and ambient and others:
        out += [{"kind": "ram_air", "temps": others, "ambient": ambient, "speed": v} for v in speeds]
    if currents:
        out.append({"kind": "joule", "currents": currents})
    if voltages:  # a voltage drives a heater: its power is V²/R
        out.append({"kind": "products", "a": voltages, "b": voltages})
    return out


def physics_replaces(roles: Roles, units: dict) -> list[str]:
    """The inputs and disturbances whose physics term replaces their linear term: a voltage or a
    current heats through its square."""
    return [c for c in [*roles.inputs, *roles.disturbances] if quantity(units[c]) in ("voltage", "current")]


def relaxation_start(setup: FitSetup, train: list[Piece], tau: float) -> np.ndarray | None:
    """A stable first guess for output-error refinement: each state relaxing with time constant
    ``tau`` towards its static least-squares fit on the library terms that read no state or
    output (the inputs, disturbances and their functions: ``u``, ``u²``, the constant),
    ``ẋ_j = (Σ_k K_jk·φ_k(u, d) − x_j)/τ`` (in the rescaled channels the terms read).

    Returns
    -------
    ndarray, shape (n_terms, n_x), or None
        None when the state library lacks a linear term of a state, or every term reads a state.
    """
    roles, lib = setup.roles, setup.library
    names = lib.names
    if any(x not in names for x in roles.states):
        return None
    dynamic = set(roles.states) | set(roles.outputs)
    static = [k for k, t in enumerate(lib.terms) if not set(t.variables) & dynamic]
    if not static:
        return None
    chans = [roles.states, roles.inputs, roles.disturbances]
    Phi, X = [], []
    for p in train:
        cols = _scaled_cols(chans, [p.x, p.u, p.d], setup.rescales)
        theta = _theta(lib, {**cols, **{o: np.zeros(p.n) for o in roles.outputs}})
        Phi.append(theta[:, static])
        X.append(np.column_stack([cols[x] for x in roles.states]))
    K = np.linalg.lstsq(np.vstack(Phi), np.vstack(X), rcond=None)[0]  # (n_static, n_x)
    coef = np.zeros((len(names), len(roles.states)))
    for j, x in enumerate(roles.states):
        coef[names.index(x), j] = -1.0 / tau
        coef[static, j] = K[:, j] / tau
    return coef
