"""A fitted SINDy-with-control model: terms, coefficients, channels; numeric, CasADi and artifact forms.

The model is

    d x_j / dt = Θ(z) · coef[:, j]            (one column per state),
    y_k        = Θ_y(x, u, d) · output_coef[:, k]   (optional algebraic outputs),

with ``z = [x, u, d, y]``: the state equations may read the algebraic outputs (flows that
follow pumps and valves almost at once, declared as outputs instead of ODE states), which
are substituted by their own equations; the output equations read only ``x, u, d``.

Units. ``coef`` and ``output_coef`` are in the units of the un-normalised terms: if the
regression ran on normalised library columns (``θ_j / ‖θ_j‖``), the map back
(``ξ_j / ‖θ_j‖``) happens **before** this object is built (:mod:`tmscal.identify.sindy.gram` returns
coefficients in those units). Explicit channel rescales
(:class:`~tmscal.signals.scaling.ChannelRescale`, ``z' = factor · z + offset``: flows l/s ->
l/min, pump speed rpm -> rpm/1000, z-scores) stay **inside** this object (``rescales``): the
terms read the rescaled channels (term names use the channel names), a state equation gives
the rescaled rate ``factor · dx/dt`` and an output equation the rescaled output; :meth:`rhs`,
:meth:`algebraic` and :meth:`to_model` take and return physical channels.

Coefficients outside the ``active`` masks are zero. :attr:`theta` is the vector of active
state coefficients (state by state, terms in library order), the unknowns of
:mod:`tmscal.identify.sindy.refine`; ``to_model(parametric=True)`` makes them the model's ``p``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from tmscal.data import units as U
from tmscal.errors import ArtifactError, ConfigError, DataError, UnitError
from tmscal.identify.sindy.terms import Library
from tmscal.models.artifacts import (
    ArraySpec,
    ArtifactSpec,
    ModelRecord,
    _signal_from_json,
    _signal_json,
    load_artifact,
    register_model_kind,
    save_artifact,
    save_model,
)
from tmscal.models.protocol import SignalNames, Model, Signal
from tmscal.signals.scaling import ChannelRescale

TEMPERATURE_BOUNDS_DEGC = (-60.0, 200.0)
"""Default bounds of a temperature state without its own: wide physical limits, so the
simulation's divergence guard stops a model that blows up."""

MODEL_KIND = "sindy"
"""The kind under which :func:`tmscal.models.artifacts.load_model` rebuilds a SINDy model."""

SPEC = ArtifactSpec(
    schema="tmscal.sindy-model",
    version=1,
    keys={
        "states": list,
        "inputs": list,
        "disturbances": list,
        "outputs": list,
        "library": dict,
        "output_library": dict,
        "rescales": list,
        "equations": list,
        "meta": dict,
    },
    arrays={
        "coef": ArraySpec(("n_terms", "n_x")),
        "active": ArraySpec(("n_terms", "n_x")),
        "output_coef": ArraySpec(("n_terms_y", "n_y")),
        "output_active": ArraySpec(("n_terms_y", "n_y")),
    },
    dims={"n_terms": "library.terms", "n_x": "states", "n_terms_y": "output_library.terms", "n_y": "outputs"},
)


def default_bounds(unit: str) -> tuple[float, float]:
    """:data:`TEMPERATURE_BOUNDS_DEGC` in ``unit`` for a temperature, else unbounded."""
    try:
        u = U.lookup(unit)
    except UnitError:
        return -math.inf, math.inf
    if u.quantity != "temperature":
        return -math.inf, math.inf
    lo, hi = ((c - u.offset) / u.scale for c in TEMPERATURE_BOUNDS_DEGC)
    return lo, hi


def _signals(items, what: str, bounded: bool = False) -> tuple[Signal, ...]:
    """Signals from Signals or names; ``bounded`` gives unbounded temperatures default bounds."""
    out = []
    for s in items:
        s = Signal(s) if isinstance(s, str) else s
        if not isinstance(s, Signal):
            raise ConfigError(f"{what}: expected a name or a Signal, got {s!r}")
        if bounded and math.isinf(s.lower) and math.isinf(s.upper):
            s = Signal(s.name, s.unit, *default_bounds(s.unit))
        out.append(s)
    return tuple(out)


def _matrix(a, shape, what: str, dtype=float) -> np.ndarray:
    a = np.asarray(a, dtype=dtype)
    if a.shape != shape:
        raise ConfigError(f"{what} has shape {a.shape}, expected {shape}")
    if dtype is float and not np.isfinite(a).all():
        raise ConfigError(f"{what} holds NaN or inf")
    return a


class SindyModel(SignalNames):
    """A SINDy-with-control model (see the module docstring for the equations and units).

    Parameters
    ----------
    terms : Library
        The state equations' terms; its variables are among the state, input, disturbance
        and output names.
    coef : array_like, shape (n_terms, n_x)
        One column per state (the transpose of pysindy's ``coef_``).
    states, inputs, disturbances : sequence of Signal or str
        Temperature states without bounds get :data:`TEMPERATURE_BOUNDS_DEGC`.
    outputs : sequence of Signal or str
        Algebraic outputs (may be empty).
    output_terms : Library, optional
        The output equations' terms, reading only states, inputs and disturbances.
    output_coef : array_like, shape (n_terms_y, n_y), optional
    active, output_active : array_like of bool, optional
        Active masks, same shapes as the coefficients; ``coef != 0`` when not given.
        Coefficients outside them must be zero.
    rescales : sequence of ChannelRescale
        Channel rescales the terms read (at most one per channel).
    meta : dict, optional
        JSON-able facts (fit settings, λ, provenance).
    """

    def __init__(
        self,
        *,
        terms: Library,
        coef,
        states: Sequence,
        inputs: Sequence = (),
        disturbances: Sequence = (),
        outputs: Sequence = (),
        output_terms: Library | None = None,
        output_coef=None,
        active=None,
        output_active=None,
        rescales: Sequence[ChannelRescale] = (),
        meta: Mapping | None = None,
    ):
        self.states = _signals(states, "states", bounded=True)
        self.inputs = _signals(inputs, "inputs")
        self.disturbances = _signals(disturbances, "disturbances")
        self.outputs = _signals(outputs, "outputs")
        names = [s.name for s in (*self.states, *self.inputs, *self.disturbances, *self.outputs)]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ConfigError(f"SINDy model: channel {dup[0]!r} appears twice among states, inputs, disturbances, outputs")
        self.terms = terms
        self.output_terms = output_terms if output_terms is not None else Library([], names[: -len(self.outputs) or None])
        n_x, n_y = len(self.states), len(self.outputs)
        self.coef = _matrix(coef, (len(terms), n_x), "coef")
        self.output_coef = _matrix(
            np.zeros((len(self.output_terms), n_y)) if output_coef is None else output_coef,
            (len(self.output_terms), n_y), "output_coef",
        )
        self.active = _matrix(self.coef != 0 if active is None else active, self.coef.shape, "active", bool)
        self.output_active = _matrix(
            self.output_coef != 0 if output_active is None else output_active, self.output_coef.shape, "output_active", bool
        )
        for c, a, what in ((self.coef, self.active, "coef"), (self.output_coef, self.output_active, "output_coef")):
            if np.any(c[~a] != 0):
                raise ConfigError(f"{what} is nonzero outside its active mask")
        self.rescales = tuple(rescales)
        self.meta = dict(meta or {})
        self._check_variables(names)

    def _check_variables(self, names: list[str]) -> None:
        for lib, allowed, what in (
            (self.terms, set(names), "state terms may read states, inputs, disturbances and outputs"),
            (self.output_terms, set(names) - set(self.output_names), "output terms may read only states, inputs and disturbances"),
        ):
            bad = [v for v in lib.used_variables if v not in allowed]
            if bad:
                raise ConfigError(f"SINDy model: a term reads {bad[0]!r}, but {what} ({', '.join(sorted(allowed))})")
        seen = set()
        for r in self.rescales:
            if r.channel not in names or r.channel in seen:
                raise ConfigError(f"SINDy model: rescale of {r.channel!r} names no channel, or the channel twice")
            seen.add(r.channel)

    # sizes and names --------------------------------------------------------------

    @property
    def n_active(self) -> int:
        """Active coefficients, state and output equations together."""
        return int(self.active.sum() + self.output_active.sum())

    @property
    def theta(self) -> np.ndarray:
        """The active state coefficients, shape (n_theta,): state by state, terms in library order."""
        return self.coef.T[self.active.T].copy()

    @property
    def theta_names(self) -> list[str]:
        """``"<state>:<term>"`` for each entry of :attr:`theta`."""
        return [f"{self.state_names[j]}:{self.terms.names[i]}" for j, i in zip(*np.nonzero(self.active.T))]

    def with_theta(self, theta) -> "SindyModel":
        """A copy with the active state coefficients replaced by ``theta`` (same masks)."""
        theta = np.asarray(theta, dtype=float).reshape(-1)
        if theta.shape != (int(self.active.sum()),):
            raise ConfigError(f"theta has {theta.size} entries, the model has {int(self.active.sum())} active state terms")
        coef_t = np.zeros(self.coef.T.shape)
        coef_t[self.active.T] = theta
        return self._replace(coef=coef_t.T)

    def _replace(self, **changes) -> "SindyModel":
        kw = dict(
            terms=self.terms, coef=self.coef, states=self.states, inputs=self.inputs, disturbances=self.disturbances,
            outputs=self.outputs, output_terms=self.output_terms, output_coef=self.output_coef, active=self.active,
            output_active=self.output_active, rescales=self.rescales, meta=self.meta,
        )
        kw.update(changes)
        return SindyModel(**kw)

    # evaluation (one code path for numpy columns and CasADi scalars) --------------------
    def _scaled(self, col: dict) -> dict:
        """``col`` (name -> values) with each rescaled channel replaced by ``factor * v + offset``."""
        out = dict(col)
        for r in self.rescales:
            if r.channel in out:
                out[r.channel] = r.factor * out[r.channel] + r.offset
        return out

    def _rescale_of(self, name: str) -> ChannelRescale | None:
        return next((r for r in self.rescales if r.channel == name), None)

    def _check_rows(self, X, U, D):
        """``X, U, D`` as 2-D float arrays with one row per sample (``U``/``D`` may be None when empty)."""
        arrays = []
        for a, sig, what in ((X, self.states, "X"), (U, self.inputs, "U"), (D, self.disturbances, "D")):
            n = arrays[0].shape[0] if arrays else 0
            a = np.zeros((n, 0)) if a is None and not sig else np.asarray(a, dtype=float)
            if a.ndim != 2 or a.shape[1] != len(sig) or (arrays and a.shape[0] != n):
                raise DataError(f"SINDy model: {what} has shape {a.shape}, expected (n, {len(sig)}) with one row per sample")
            arrays.append(a)
        return arrays

    def algebraic(self, X, U=None, D=None) -> np.ndarray:
        """The algebraic outputs ``y``.

        Parameters
        ----------
        X : array_like, shape (n, n_x)
        U : array_like, shape (n, n_u)
        D : array_like, shape (n, n_d)

        Returns
        -------
        ndarray, shape (n, n_y)
        """
        X, U, D = self._check_rows(X, U, D)
        return self._algebraic_cols(self._cols(X, U, D), X.shape[0])

    def _cols(self, X, U, D) -> dict:
        col = {}
        for a, sig in ((X, self.states), (U, self.inputs), (D, self.disturbances)):
            col.update({s.name: np.ascontiguousarray(a[:, k]) for k, s in enumerate(sig)})
        return col

    def _algebraic_cols(self, col: dict, n: int) -> np.ndarray:
        if not self.outputs:
            return np.zeros((n, 0))
        scaled = self._scaled(col)
        Z = np.column_stack([scaled[v] for v in self.output_terms.variables]) if self.output_terms.variables else np.zeros((n, 0))
        Y = self.output_terms.evaluate(Z) @ self.output_coef
        for k, name in enumerate(self.output_names):
            r = self._rescale_of(name)
            if r is not None:
                Y[:, k] = (Y[:, k] - r.offset) / r.factor
        return Y

    def rhs(self, X, U=None, D=None) -> np.ndarray:
        """``dx/dt`` at each sample, outputs substituted by their equations.

        Parameters
        ----------
        X : array_like, shape (n, n_x)
        U : array_like, shape (n, n_u)
        D : array_like, shape (n, n_d)

        Returns
        -------
        ndarray, shape (n, n_x)
        """
        X, U, D = self._check_rows(X, U, D)
        n = X.shape[0]
        col = self._cols(X, U, D)
        Y = self._algebraic_cols(col, n)
        col.update({name: np.ascontiguousarray(Y[:, k]) for k, name in enumerate(self.output_names)})
        scaled = self._scaled(col)
        Z = np.column_stack([scaled[v] for v in self.terms.variables]) if self.terms.variables else np.zeros((n, 0))
        Xdot = self.terms.evaluate(Z) @ self.coef
        for j, name in enumerate(self.state_names):
            r = self._rescale_of(name)
            if r is not None:
                Xdot[:, j] /= r.factor
        return Xdot

    def term_jacobian(self, X, U=None, D=None) -> np.ndarray:
        """``∂θ_k/∂x_j`` of the state library at each sample, outputs substituted by their
        equations, scaled so that ``∂ẋ_i/∂x_j = Σ_k coef[k, i]·J[n, k, j] / factor_i``
        (``factor_i`` the rescale of state ``i``, 1 without one).

        Parameters
        ----------
        X : array_like, shape (n, n_x)
        U : array_like, shape (n, n_u)
        D : array_like, shape (n, n_d)

        Returns
        -------
        ndarray, shape (n, n_terms, n_x)
        """
        X, U, D = self._check_rows(X, U, D)
        x, u, d = (ca.SX.sym(k, a.shape[1]) for k, a in (("x", X), ("u", U), ("d", D)))
        theta_x, _ = self._terms_expr(x, u, d)
        fn = ca.Function("term_jacobian", [x, u, d], [ca.jacobian(theta_x, x)]).map(X.shape[0])
        J = np.asarray(fn(X.T, U.T, D.T))  # (n_terms, n * n_x), sample-major blocks
        return J.reshape(len(self.terms), X.shape[0], len(self.states)).transpose(1, 0, 2)

    def _terms_expr(self, x, u, d):
        """CasADi state-library column ``θ(x, u, d)`` and the output expressions ``y``."""
        col = {s.name: x[k] for k, s in enumerate(self.states)}
        col.update({s.name: u[k] for k, s in enumerate(self.inputs)})
        col.update({s.name: d[k] for k, s in enumerate(self.disturbances)})
        scaled = self._scaled(col)
        y = []
        if self.outputs:
            theta_y = self.output_terms.casadi(scaled)
            for k, name in enumerate(self.output_names):
                yk = _dot(theta_y, self.output_active[:, k], self.output_coef[self.output_active[:, k], k])
                r = self._rescale_of(name)
                yk = (yk - r.offset) / r.factor if r is not None else yk
                y.append(yk)
                col[name] = yk
        return self.terms.casadi(self._scaled(col)), y

    def _expressions(self, x, u, d, theta=None):
        """CasADi ``(xdot, y)`` from symbols ``x, u, d``; ``theta`` (SX/MX) replaces the active
        state coefficients when given."""
        theta_x, y = self._terms_expr(x, u, d)
        xdot, k0 = [], 0
        for j, name in enumerate(self.state_names):
            mask = self.active[:, j]
            n_j = int(mask.sum())
            c = theta[k0 : k0 + n_j] if theta is not None else self.coef[mask, j]
            k0 += n_j
            xj = _dot(theta_x, mask, c)
            r = self._rescale_of(name)
            xdot.append(xj / r.factor if r is not None else xj)
        return ca.vertcat(*xdot) if xdot else type(x)(0, 1), ca.vertcat(*y) if y else type(x)(0, 1)

    def to_model(self, name: str, parametric: bool = False, commands: bool = False) -> Model:
        """The model as a :class:`~tmscal.models.protocol.Model` with CasADi ``f`` and ``h``.

        ``h`` returns the states, then the algebraic outputs. With ``parametric=True`` the
        active state coefficients are the parameters ``p`` (:attr:`theta`, named by
        :attr:`theta_names`), so ``f`` can be differentiated with respect to them; otherwise
        they are constants and ``p`` is empty. The equations read the inputs as fitted: the
        actuator positions when the fit lagged the commands (``meta["input_lags_s"]``). With
        ``commands=True`` the inputs are the commands instead: each filtered copy of an input
        (``meta["input_filters"]``: copy -> (input, τ), :mod:`~tmscal.identify.sindy.input_filters`)
        is a state of its own name, and each lagged input's actuator ``τ·ż = u − z`` a state
        ``<input>_act``, after the model's (start both at the first command), and each latent state
        (``meta["latent"]``, :mod:`~tmscal.identify.sindy.latent`) a state of its own name, last
        (start them at ``-A⁻¹ B u(0)``, their steady state for the first commands).
        """
        lags = {k: float(v) for k, v in self.meta.get("input_lags_s", {}).items() if v > 0} if commands else {}
        filters = {k: (str(v[0]), float(v[1])) for k, v in self.meta.get("input_filters", {}).items()} if commands else {}
        latent = self.meta.get("latent") if commands else None
        hidden = list(latent["states"]) if latent else []
        nx = len(self.states)
        names = [s.name for s in self.inputs]
        real = [k for k, n in enumerate(names) if n not in filters and n not in hidden]
        copies = [k for k, n in enumerate(names) if n in filters]
        lagged = [k for k, s in enumerate(self.inputs) if s.name in lags]
        x = ca.SX.sym("x", nx + len(copies) + len(lagged) + len(hidden))
        u = ca.SX.sym("u", len(real))
        d = ca.SX.sym("d", len(self.disturbances))
        p = ca.SX.sym("p", int(self.active.sum()) if parametric else 0)
        # what each of the fitted inputs is: a command, a filtered copy of one or a latent state (states)
        n0 = nx + len(copies) + len(lagged)
        cmd = ({k: u[i] for i, k in enumerate(real)} | {k: x[nx + i] for i, k in enumerate(copies)}
               | {names.index(h): x[n0 + i] for i, h in enumerate(hidden)})
        act = {k: x[nx + len(copies) + i] for i, k in enumerate(lagged)}
        seen = ca.vertcat(*[act.get(k, cmd[k]) for k in range(len(self.inputs))]) if self.inputs else u
        xdot, y = self._expressions(x[:nx], seen, d, p if parametric else None)
        zdot = []
        if latent:
            src = ca.vertcat(*[cmd[names.index(c)] for c in latent["sources"]])
            zdot = [ca.mtimes(ca.DM(latent["A"]), x[n0:]) + ca.mtimes(ca.DM(latent["B"]), src)]
        xdot = ca.vertcat(xdot, *[(cmd[names.index(filters[names[k]][0])] - cmd[k]) / filters[names[k]][1] for k in copies],
                          *[(cmd[k] - act[k]) / lags[self.inputs[k].name] for k in lagged], *zdot)
        states = tuple(Signal(self.inputs[k].name, self.inputs[k].unit, self.inputs[k].lower, self.inputs[k].upper)
                       for k in copies)
        states += tuple(Signal(f"{self.inputs[k].name}_act", self.inputs[k].unit, self.inputs[k].lower, self.inputs[k].upper)
                        for k in lagged)
        states += tuple(self.inputs[names.index(h)] for h in hidden)
        params = tuple(Signal(n) for n in self.theta_names) if parametric else ()
        return Model.from_expressions(
            name, x=x, u=u, d=d, p=p, xdot=xdot, y=ca.vertcat(x[:nx], y),
            states=self.states + states, inputs=tuple(self.inputs[k] for k in real), disturbances=self.disturbances,
            outputs=self.states + self.outputs, params=params, p_value=self.theta if parametric else [],
            meta={"kind": MODEL_KIND, "integrator": "rk4", "n_active": self.n_active, "parametric": parametric,
                  "input_lags_s": lags, "input_filters": {k: list(v) for k, v in filters.items()},
                  **({"latent": latent} if latent else {})},
        )

    # text ------------------------------------------------------------------------------------
    def equations(self, precision: int = 4) -> list[str]:
        """One equation per state (``dT_1/dt = ...``), then per output (``m_1 = ...``).

        A rescaled channel appears on the left as ``factor*name`` (plus offset for outputs);
        the variables in the terms are the rescaled channels.
        """
        out = []
        for j, s in enumerate(self.states):
            r = self._rescale_of(s.name)
            lhs = f"d{s.name}/dt" if r is None else f"d({_num(r.factor, precision)}*{s.name})/dt"
            out.append(f"{lhs} = {_sum_text(self.coef[:, j], self.active[:, j], self.terms.names, precision)}")
        for k, s in enumerate(self.outputs):
            r = self._rescale_of(s.name)
            lhs = s.name if r is None else f"{_num(r.factor, precision)}*{s.name}" + (
                f"{r.offset:+.{precision}g}" if r.offset else ""
            )
            out.append(f"{lhs} = {_sum_text(self.output_coef[:, k], self.output_active[:, k], self.output_terms.names, precision)}")
        return out

    def __repr__(self) -> str:
        return (
            f"SindyModel({len(self.states)} states, {len(self.inputs)} inputs, {len(self.disturbances)} disturbances, "
            f"{len(self.outputs)} outputs, {self.n_active} active terms)"
        )

    # artifacts -------------------------------------------------------------------------------
    def to_payload(self) -> tuple[dict, dict[str, np.ndarray]]:
        """The JSON payload and arrays of the ``tmscal.sindy-model`` artifact."""
        payload = {
            **{g: [_signal_json(s) for s in getattr(self, g)] for g in ("states", "inputs", "disturbances", "outputs")},
            "library": self.terms.to_dict(),
            "output_library": self.output_terms.to_dict(),
            "rescales": [r.to_dict() for r in self.rescales],
            "equations": self.equations(),
            "meta": self.meta,
        }
        arrays = {"coef": self.coef, "active": self.active, "output_coef": self.output_coef, "output_active": self.output_active}
        return payload, arrays

    @classmethod
    def from_payload(cls, payload: Mapping, arrays: Mapping[str, np.ndarray], where: str = "SINDy model") -> "SindyModel":
        """Rebuild from :meth:`to_payload` output; :class:`ArtifactError` naming what is wrong."""
        try:
            groups = {
                g: tuple(_signal_from_json(s, f"{g}[{i}]", where) for i, s in enumerate(payload[g]))
                for g in ("states", "inputs", "disturbances", "outputs")
            }
            rescales = [ChannelRescale(**r) for r in payload["rescales"]]
            return cls(
                terms=Library.from_dict(payload["library"]),
                output_terms=Library.from_dict(payload["output_library"]),
                coef=arrays["coef"], active=np.asarray(arrays["active"], dtype=bool),
                output_coef=arrays["output_coef"], output_active=np.asarray(arrays["output_active"], dtype=bool),
                rescales=rescales, meta=payload.get("meta", {}), **groups,
            )
        except ArtifactError as e:
            raise e if str(e).startswith(where) else ArtifactError(f"{where}: {e}") from None
        except (KeyError, TypeError, ValueError) as e:
            raise ArtifactError(f"{where}: {type(e).__name__}: {e}") from None

    def save(self, path) -> Path:
        """Write the ``tmscal.sindy-model`` artifact (``.json`` + ``.npz``); returns the JSON path."""
        payload, arrays = self.to_payload()
        return save_artifact(path, SPEC, payload, arrays)

    @classmethod
    def load(cls, path) -> "SindyModel":
        """Read a ``tmscal.sindy-model`` artifact written by :meth:`save`."""
        art = load_artifact(path, SPEC)
        return cls.from_payload(art.payload, art.arrays, where=str(art.path))

    def save_model(self, path, name: str, parametric: bool = False) -> Path:
        """Write :meth:`to_model` as a generic ``tmscal.model`` artifact of kind ``"sindy"``,
        which :func:`tmscal.models.artifacts.load_model` rebuilds."""
        payload, arrays = self.to_payload()
        build = {"sindy": payload, "parametric": parametric, "commands": True}
        return save_model(path, self.to_model(name, parametric, commands=True), MODEL_KIND, build, arrays)


def _dot(theta, mask: np.ndarray, c):
    """``Σ_i c_i θ_i`` over the active ``i`` (CasADi)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return ca.SX(0) if isinstance(theta, ca.SX) else ca.MX(0)
    return ca.dot(theta[idx.tolist()], c if not isinstance(c, np.ndarray) else ca.DM(c))


def _num(x: float, precision: int) -> str:
    return f"{x:.{precision}g}"


def _sum_text(c: np.ndarray, mask: np.ndarray, names: list[str], precision: int) -> str:
    parts = []
    for i in np.flatnonzero(mask):
        mag = _num(abs(c[i]), precision)
        name = names[i]
        body = mag if name == "1" else f"{mag}{name[1:]}" if name.startswith("1/") else f"{mag}*{name}"
        sign = "-" if c[i] < 0 else "+"
        parts.append((sign, body))
    if not parts:
        return "0"
    first = ("-" if parts[0][0] == "-" else "") + parts[0][1]
    return " ".join([first] + [f"{s} {b}" for s, b in parts[1:]])


def model_from_record(record: ModelRecord) -> Model:
    """The ``load_model`` builder of kind ``"sindy"``."""
    model = SindyModel.from_payload(record.build["sindy"], record.arrays, where=f"model {record.name!r}")
    return model.to_model(record.name, parametric=bool(record.build.get("parametric", False)),
                          commands=bool(record.build.get("commands", False)))


def model_from_artifact(path, *, commands: bool | None = None) -> Model:
    """The protocol :class:`Model` of a ``tmscal.sindy-model`` artifact (what the SINDy runner
    saves), named by the file's stem; ``commands`` as in :meth:`SindyModel.to_model` (None: False)."""
    path = Path(path)
    return SindyModel.load(path).to_model(path.stem if path.suffix == ".json" else path.name, commands=bool(commands))


register_model_kind(MODEL_KIND, model_from_record)
