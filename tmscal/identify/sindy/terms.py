"""Candidate terms of a SINDy library, evaluated numerically and symbolically from one description.

A :class:`Term` is the constant ``1`` or a product of factors, each raised to a positive
integer power. A factor is one of

* :class:`Var` ``T_1`` -- a variable;
* :class:`Diff` ``(T_2-T_1)`` -- the difference of two variables;
* :class:`Exchange` ``xchg(m_8,4)`` -- ``m_8*(1-exp(-4/m_8))``, the ε-NTU heat-carrying flow
  of an exchanger against an isothermal sink (saturating in the flow);
* :class:`Inverse` ``1/(T_1+273.15)`` or ``1/max(m_1,0.5)`` -- the inverse of a variable plus
  a stated offset, optionally clipped below at a floor. Inverse terms are allowed only of
  channels that stay positive, and the declaration is part of the term and its name: a
  temperature in degC enters in kelvin (``offset=273.15``, see :func:`kelvin_offset`), a flow
  enters above a floor (``floor=0.5`` gives ``1/max(m_1,0.5)``; a closed valve has zero flow).
  Numeric evaluation of an inverse without a floor raises :class:`~tmscal.errors.DataError`
  on a non-positive denominator instead of returning ``inf``.

A :class:`Library` is an ordered list of terms over named variables (the columns of the
array it evaluates). ``Library.evaluate`` gives ``Θ`` for a chunk of samples with numpy;
``Library.casadi`` gives the same terms from CasADi SX/MX symbols, with the same operations
in the same order (integer powers by repeated multiplication), so both agree to rounding.

Term families (what a recipe declares; each returns a list of terms):

==============================================  ==========================================
:func:`polynomial` ``(vars, degree, bias)``     all monomials up to ``degree`` <= 2, eq. (2.8)
:func:`inverse` ``(vars, offset, floor)``       ``1/(v+offset)`` or ``1/max(v+offset,floor)``
:func:`advection` ``(flows, pairs)``            ``m_k*(T_i-T_j)`` for every flow and pair
:func:`valve_advection` ``(valves, flows, pairs)``  ``V*m_k*(T_i-T_j)``
:func:`exchange` ``(flows, scales, pairs)``     ``m*(1-exp(-a/m))[*(T_i-T_j)]``: an exchanger
:func:`ram_air` ``(temps, ambient, speed)``     ``(T_i-T_amb)*v``
:func:`joule` ``(currents)``                    ``I^2``
:func:`products` ``(a, b)``                     every term of ``a`` times every term of ``b``
==============================================  ==========================================

:func:`combine` concatenates families and drops duplicates: terms with the same factors in
any order, or equal up to sign (``m*(T_1-T_2)`` and ``m*(T_2-T_1)`` are one column up to
sign, which would make the regression singular); the first occurrence is kept.
:func:`family_from_spec` builds a family from a recipe table (``{"kind": "advection", ...}``).
:func:`as_pysindy_library` wraps a library as a pysindy feature library.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import casadi as ca
import numpy as np
from pysindy.feature_library.base import BaseFeatureLibrary, x_sequence_or_item
from pysindy.utils import AxesArray
from sklearn.utils.validation import check_is_fitted

from tmscal.data import units as U
from tmscal.errors import ArtifactError, ConfigError, DataError

MAX_POLYNOMIAL_DEGREE = 2


def _num(x: float) -> str:
    """A float as it appears in a term name: shortest round-tripping form, no trailing ``.0``."""
    return f"{x:.15g}"


def _ipow(v, power: int):
    """``v ** power`` by repeated multiplication (identical in numpy and CasADi)."""
    out = v
    for _ in range(power - 1):
        out = out * v
    return out


# --- factors -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Var:
    """A variable, ``T_1``."""

    name: str

    @property
    def variables(self) -> tuple[str, ...]:
        return (self.name,)

    def label(self, power: int) -> str:
        return self.name if power == 1 else f"{self.name}^{power}"

    def value(self, col: Mapping):
        """The factor from ``col[name]`` (numpy arrays or CasADi expressions)."""
        return col[self.name]

    def key(self, unsigned: bool = False) -> tuple:
        return ("var", self.name)

    def to_dict(self) -> dict:
        return {"kind": "var", "var": self.name}


@dataclass(frozen=True)
class Diff:
    """The difference of two variables, ``(a-b)``."""

    a: str
    b: str

    def __post_init__(self):
        if self.a == self.b:
            raise ConfigError(f"difference ({self.a}-{self.b}) of a variable with itself is zero")

    @property
    def variables(self) -> tuple[str, ...]:
        return (self.a, self.b)

    def label(self, power: int) -> str:
        base = f"({self.a}-{self.b})"
        return base if power == 1 else f"{base}^{power}"

    def value(self, col: Mapping):
        return col[self.a] - col[self.b]

    def key(self, unsigned: bool = False) -> tuple:
        a, b = sorted((self.a, self.b)) if unsigned else (self.a, self.b)
        return ("diff", a, b)

    def to_dict(self) -> dict:
        return {"kind": "diff", "a": self.a, "b": self.b}


@dataclass(frozen=True)
class Inverse:
    """``1/(v+offset)``, or ``1/max(v+offset, floor)`` when a floor is given.

    ``offset`` states the shift that makes the channel positive (273.15 for a temperature in
    degC, i.e. the inverse is of the temperature in K; 0 for a channel that is positive as
    it is); ``floor`` clips it below (for flows, which are zero when a valve closes).
    """

    name: str
    offset: float = 0.0
    floor: float | None = None

    def __post_init__(self):
        if not np.isfinite(self.offset):
            raise ConfigError(f"inverse of {self.name!r}: offset must be finite, got {self.offset}")
        if self.floor is not None and not (np.isfinite(self.floor) and self.floor > 0):
            raise ConfigError(f"inverse of {self.name!r}: floor must be finite and > 0, got {self.floor}")

    @property
    def variables(self) -> tuple[str, ...]:
        return (self.name,)

    def label(self, power: int) -> str:
        shifted = self.name if self.offset == 0 else (
            f"{self.name}{'+' if self.offset > 0 else '-'}{_num(abs(self.offset))}"
        )
        if self.floor is not None:
            base = f"max({shifted},{_num(self.floor)})"
        else:
            base = shifted if self.offset == 0 else f"({shifted})"
        return f"1/{base}" if power == 1 else f"1/{base}^{power}"

    def value(self, col: Mapping):
        v = col[self.name] + self.offset if self.offset != 0 else col[self.name]
        symbolic = isinstance(v, (ca.SX, ca.MX))
        if self.floor is not None:
            v = ca.fmax(v, self.floor) if symbolic else np.maximum(v, self.floor)
        elif not symbolic:
            bad = ~(np.asarray(v) > 0)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                v = np.asarray(v).reshape(-1)
                raise DataError(
                    f"inverse term {self.label(1)}: {self.name}{self.offset:+g} = {v[k]:g} at sample {k} is not "
                    "positive; inverse terms are only for channels that stay positive (declare a floor for flows)",
                    column=self.name,
                )
        return 1.0 / v

    def key(self, unsigned: bool = False) -> tuple:
        return ("inv", self.name, float(self.offset), self.floor)

    def to_dict(self) -> dict:
        return {"kind": "inv", "var": self.name, "offset": float(self.offset), "floor": self.floor}


@dataclass(frozen=True)
class Exchange:
    """``m*(1-exp(-a/m))``: the flow ``m`` as an exchanger against an isothermal sink carries it.

    The ε-NTU heat of a stream of capacity rate ``C = c*m`` through an exchanger of
    conductance ``UA`` against a constant temperature (an evaporating refrigerant, a solid) is
    ``C*(1-exp(-UA/C))*(T_in-T_sink) = c*m*(1-exp(-a/m))*(T_in-T_sink)`` with ``a = UA/c``,
    the conductance in flow units. The factor tends to ``m`` at low flow (the stream leaves
    at the sink temperature) and to ``a`` at high flow (the exchanger limits); a few values
    of ``a`` spanning the plausible conductance give the regression a basis for it.
    ``m <= 0`` gives 0.
    """

    name: str
    scale: float

    def __post_init__(self):
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ConfigError(f"exchange of {self.name!r}: scale must be finite and > 0, got {self.scale}")

    @property
    def variables(self) -> tuple[str, ...]:
        return (self.name,)

    def label(self, power: int) -> str:
        base = f"xchg({self.name},{_num(self.scale)})"
        return base if power == 1 else f"{base}^{power}"

    def value(self, col: Mapping):
        v = col[self.name]
        if isinstance(v, (ca.SX, ca.MX)):
            v = ca.fmax(v, _TINY_FLOW)
            return -v * ca.expm1(-self.scale / v)
        v = np.maximum(v, _TINY_FLOW)
        return -v * np.expm1(-self.scale / v)

    def key(self, unsigned: bool = False) -> tuple:
        return ("xchg", self.name, float(self.scale))

    def to_dict(self) -> dict:
        return {"kind": "xchg", "var": self.name, "scale": float(self.scale)}


_TINY_FLOW = 1e-12
"""Below this an :class:`Exchange` factor's flow counts as zero (``m*(1-exp(-a/m)) -> m``)."""

Factor = Var | Diff | Inverse | Exchange


def _factor_from_dict(d: Mapping) -> Factor:
    kind = d.get("kind")
    try:
        if kind == "var":
            return Var(str(d["var"]))
        if kind == "diff":
            return Diff(str(d["a"]), str(d["b"]))
        if kind == "inv":
            floor = d.get("floor")
            return Inverse(str(d["var"]), float(d.get("offset", 0.0)), None if floor is None else float(floor))
        if kind == "xchg":
            return Exchange(str(d["var"]), float(d["scale"]))
    except (KeyError, TypeError, ValueError, ConfigError) as e:
        raise ArtifactError(f"term factor {dict(d)}: {e}") from None
    raise ArtifactError(f"term factor {dict(d)}: kind must be 'var', 'diff', 'inv' or 'xchg'")


# --- terms -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Term:
    """A product of factors with positive integer powers; no factors is the constant ``1``.

    Attributes
    ----------
    factors : tuple of (Factor, int)
        In the order of the name; a factor appears at most once (powers are merged).
    """

    factors: tuple[tuple[Factor, int], ...] = ()

    def __post_init__(self):
        seen = set()
        for f, p in self.factors:
            if not isinstance(p, (int, np.integer)) or p < 1:
                raise ConfigError(f"term factor {f.label(1)}: power must be a positive integer, got {p!r}")
            if f in seen:
                raise ConfigError(f"factor {f.label(1)} appears twice in one term; use a power")
            seen.add(f)

    @classmethod
    def of(cls, *factors: Factor | str) -> "Term":
        """The product of ``factors`` (a str is a :class:`Var`); repeated factors become powers."""
        return cls().times(*factors)

    def times(self, *others: "Term | Factor | str") -> "Term":
        """This term times other terms or factors, with equal factors merged into powers."""
        merged: dict[Factor, int] = dict(self.factors)
        for o in others:
            parts = o.factors if isinstance(o, Term) else ((Var(o) if isinstance(o, str) else o, 1),)
            for f, p in parts:
                merged[f] = merged.get(f, 0) + int(p)
        return Term(tuple(merged.items()))

    @property
    def name(self) -> str:
        """Human-readable: ``1``, ``T_1^2``, ``m_3*(T_2-T_1)``, ``1/(T_1+273.15)``."""
        return "*".join(f.label(p) for f, p in self.factors) or "1"

    @property
    def degree(self) -> int:
        return sum(p for _, p in self.factors)

    @property
    def variables(self) -> tuple[str, ...]:
        """The variables the term reads, in order of first use."""
        return tuple(dict.fromkeys(v for f, _ in self.factors for v in f.variables))

    def key(self, unsigned: bool = False) -> tuple:
        """Order-free identity: the multiset of factors. ``unsigned`` identifies ``(a-b)`` with ``(b-a)``."""
        merged: dict[tuple, int] = {}
        for f, p in self.factors:
            k = f.key(unsigned)
            merged[k] = merged.get(k, 0) + p
        return tuple(sorted(merged.items(), key=repr))

    def value(self, col: Mapping, n: int | None = None):
        """The term from ``col`` (name -> numpy column or CasADi expression); the constant is
        ``np.ones(n)`` when ``n`` is given, else the number 1."""
        out = None
        for f, p in self.factors:
            v = _ipow(f.value(col), p)
            out = v if out is None else out * v
        if out is None:
            return np.ones(n) if n is not None else 1.0
        return out

    def to_dict(self) -> dict:
        return {"name": self.name, "factors": [{**f.to_dict(), "power": int(p)} for f, p in self.factors]}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Term":
        """A term from :meth:`to_dict`; :class:`ArtifactError` if malformed or its name does not match."""
        if not isinstance(d, Mapping) or not isinstance(d.get("factors"), list) or not all(isinstance(f, Mapping) for f in d["factors"]):
            raise ArtifactError(f"term {str(d)[:60]!r}: expected an object with a list 'factors' of objects")
        try:
            factors = tuple((_factor_from_dict(f), int(f.get("power", 1))) for f in d["factors"])
            term = cls(factors)
        except (KeyError, TypeError, ValueError, ConfigError) as e:
            raise ArtifactError(f"term {d.get('name', d)!r}: {e}") from None
        if "name" in d and d["name"] != term.name:
            raise ArtifactError(f"term {d['name']!r}: its factors spell {term.name!r}")
        return term


ONE = Term()


def _as_terms(items: Iterable) -> list[Term]:
    """Terms from terms, factors or variable names (a single name is a list of one)."""
    if isinstance(items, (str, Term)):
        items = [items]
    return [t if isinstance(t, Term) else Term.of(t) for t in items]


def combine(*families: Iterable[Term]) -> list[Term]:
    """Concatenate term families, dropping duplicates (same factors in any order, or equal up
    to the sign of a difference); the first occurrence of each is kept, in order."""
    out, seen = [], set()
    for fam in families:
        for t in _as_terms(fam):
            k = t.key(unsigned=True)
            if k not in seen:
                seen.add(k)
                out.append(t)
    return out


# --- families -----------------------------------------------------------------------------
def _names(vars: Sequence[str] | str, what: str) -> list[str]:
    vars = [vars] if isinstance(vars, str) else list(vars)
    if not all(isinstance(v, str) and v for v in vars):
        raise ConfigError(f"{what}: expected a list of variable names, got {vars!r}")
    if len(set(vars)) != len(vars):
        raise ConfigError(f"{what}: variable listed twice in {vars}")
    return vars


def _pairs(pairs, what: str) -> list[Diff]:
    out = []
    for p in pairs:
        if isinstance(p, str):
            if p.count("-") != 1:
                raise ConfigError(f"{what}: pair {p!r} must be 'T_i-T_j' or [T_i, T_j]")
            p = p.split("-")
        if len(p) != 2:
            raise ConfigError(f"{what}: pair {p!r} must name two variables")
        out.append(Diff(str(p[0]).strip(), str(p[1]).strip()))
    return out


def polynomial(vars: Sequence[str], degree: int = 2, include_bias: bool = True) -> list[Term]:
    """All monomials of ``vars`` up to ``degree`` (<= 2), eq. (2.8).

    The order is pysindy's ``PolynomialLibrary`` (and scikit-learn's): ``1`` (if
    ``include_bias``), then ``vars`` in order, then the products ``v_i*v_j`` for ``i <= j``
    in lexicographic order (``x^2, x*y, x*z, y^2, y*z, z^2``).
    """
    vars = _names(vars, "polynomial")
    if not isinstance(degree, (int, np.integer)) or not 0 <= degree <= MAX_POLYNOMIAL_DEGREE:
        raise ConfigError(f"polynomial: degree must be 0, 1 or 2, got {degree!r}")
    out = [ONE] if include_bias else []
    for k in range(1, degree + 1):
        out += [Term.of(*c) for c in itertools.combinations_with_replacement(vars, k)]
    return out


def inverse(vars: Sequence[str], offset: float | None = None, floor: float | None = None) -> list[Term]:
    """``1/(v+offset)`` for each of ``vars`` (the thesis's inverse function), or
    ``1/max(v+offset, floor)`` with a floor.

    Inverse terms are only for channels that stay positive, and the caller declares how:
    ``offset=273.15`` for temperatures in degC (the inverse of the temperature in K; see
    :func:`kelvin_offset`), ``offset=0`` for a channel positive as it is, or a ``floor`` for
    flows. Without either, :class:`ConfigError`.
    """
    vars = _names(vars, "inverse")
    if offset is None and floor is None:
        raise ConfigError(
            f"inverse of {', '.join(vars)}: inverse terms are only for channels that stay positive; "
            "declare offset=273.15 for temperatures in degC (1/K), offset=0 for a positive channel, "
            "or a floor for flows"
        )
    return [Term.of(Inverse(v, float(offset or 0.0), None if floor is None else float(floor))) for v in vars]


def kelvin_offset(unit: str) -> float:
    """The offset that turns a temperature in ``unit`` (degC or K) into kelvin, for :func:`inverse`."""
    u = U.lookup(unit)
    if u.quantity != "temperature" or u.scale != 1.0:
        raise ConfigError(f"kelvin_offset: {unit!r} is not a temperature in degC or K")
    return 273.15 + u.offset


def advection(flows: Sequence[str], pairs) -> list[Term]:
    """``m_k*(T_i-T_j)`` for every flow ``m_k`` and pair ``(T_i, T_j)`` (flow-major order).

    ``pairs`` holds ``[T_i, T_j]`` lists or ``"T_i-T_j"`` strings. Heat carried by a flow
    from node ``j`` into node ``i``; declare several families for flow-specific pairs.
    """
    flows = _names(flows, "advection")
    return [Term.of(m, p) for m in flows for p in _pairs(pairs, "advection")]


def valve_advection(valves: Sequence[str], flows: Sequence[str], pairs) -> list[Term]:
    """``V*m_k*(T_i-T_j)`` for every valve, flow and pair (valve-major order): the advection a
    valve position splits (cubic in ``[x, u]``, so not in a degree-2 polynomial library)."""
    valves = _names(valves, "valve_advection")
    return [Term.of(v).times(t) for v in valves for t in advection(flows, pairs)]


def exchange(flows: Sequence[str], scales: Sequence[float], pairs=None) -> list[Term]:
    """``xchg(m,a) = m*(1-exp(-a/m))`` for every flow and scale ``a`` (flow-major order), or
    ``xchg(m,a)*(T_i-T_j)`` for every pair when ``pairs`` are given.

    The heat an exchanger of conductance ``a`` (in flow units, ``UA/(ρ·c_p)``) takes from the
    flow ``m`` into an isothermal sink, or from a solid at ``T_i`` into the flow entering at
    ``T_j`` (see :class:`Exchange`): linear in ``m`` at low flow, saturating at high flow,
    which no polynomial in ``m`` follows over both. Without pairs, multiply by temperatures
    with ``products``.
    """
    flows = _names(flows, "exchange")
    scales = [float(a) for a in (scales if isinstance(scales, (list, tuple)) else [scales])]
    if not scales or len(set(scales)) != len(scales):
        raise ConfigError(f"exchange: scales must be a non-empty list of distinct values, got {scales!r}")
    diffs = [None] if pairs is None else _pairs(pairs, "exchange")
    return [Term.of(Exchange(m, a), *([d] if d else [])) for m in flows for a in scales for d in diffs]


def ram_air(temps: Sequence[str], ambient: str, speed: str) -> list[Term]:
    """``(T_i-T_amb)*v`` for each temperature: heat rejected by air the vehicle speed drives."""
    temps = _names(temps, "ram_air")
    return [Term.of(Diff(t, ambient), speed) for t in temps]


def joule(currents: Sequence[str]) -> list[Term]:
    """``I^2`` for each current: Joule heat."""
    return [Term(((Var(c), 2),)) for c in _names(currents, "joule")]


def products(a: Iterable, b: Iterable) -> list[Term]:
    """Every term of ``a`` times every term of ``b`` (a-major order; a tensored library).

    ``a`` and ``b`` are term lists (families) or variable names.
    """
    return [ta.times(tb) for ta in _as_terms(a) for tb in _as_terms(b)]


_FAMILIES = {
    "polynomial": (polynomial, {"vars"}, {"degree", "include_bias"}),
    "inverse": (inverse, {"vars"}, {"offset", "floor"}),
    "advection": (advection, {"flows", "pairs"}, set()),
    "valve_advection": (valve_advection, {"valves", "flows", "pairs"}, set()),
    "exchange": (exchange, {"flows", "scales"}, {"pairs"}),
    "ram_air": (ram_air, {"temps", "ambient", "speed"}, set()),
    "joule": (joule, {"currents"}, set()),
    "products": (products, {"a", "b"}, set()),
}


def family_from_spec(spec: Mapping) -> list[Term]:
    """A term family from a recipe table, e.g. ``{"kind": "ram_air", "temps": [...],
    "ambient": "T_amb", "speed": "v"}``.

    For ``products``, ``a`` and ``b`` are each a list of variable names or a nested family
    table. Unknown kinds or keys raise :class:`ConfigError`.
    """
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind not in _FAMILIES:
        raise ConfigError(f"term family kind {kind!r}: expected one of {', '.join(_FAMILIES)}")
    fn, required, optional = _FAMILIES[kind]
    missing, unknown = sorted(required - spec.keys()), sorted(spec.keys() - required - optional)
    if missing or unknown:
        raise ConfigError(
            f"term family {kind!r}: missing keys {missing}, unknown keys {unknown}; "
            f"it takes {', '.join(sorted(required))} and optionally {', '.join(sorted(optional)) or 'nothing'}"
        )
    if kind == "products":
        spec = {k: family_from_spec(v) if isinstance(v, Mapping) else v for k, v in spec.items()}
    return fn(**spec)


# --- the library -----------------------------------------------------------------------------
class Library:
    """An ordered list of distinct terms over named variables.

    Parameters
    ----------
    terms : sequence of Term
        Duplicates (see :func:`combine`) raise :class:`ConfigError`.
    variables : sequence of str
        The columns, in order, of the arrays :meth:`evaluate` takes (and of the vector
        :meth:`casadi` takes). Every variable a term reads must be one of them.
    """

    def __init__(self, terms: Sequence[Term], variables: Sequence[str]):
        self.terms = tuple(_as_terms(terms))
        self.variables = tuple(_names(variables, "library variables"))
        seen: dict = {}
        for t in self.terms:
            other = seen.setdefault(t.key(unsigned=True), t)
            if other is not t:
                raise ConfigError(f"library: term {t.name} duplicates {other.name} (up to order or sign)")
        index = {v: k for k, v in enumerate(self.variables)}
        for t in self.terms:
            missing = [v for v in t.variables if v not in index]
            if missing:
                raise ConfigError(
                    f"library: term {t.name} reads {', '.join(missing)}, which is not a variable "
                    f"({', '.join(self.variables)})"
                )
        self._index = index

    def __len__(self) -> int:
        return len(self.terms)

    def __eq__(self, other) -> bool:
        return isinstance(other, Library) and self.terms == other.terms and self.variables == other.variables

    def __repr__(self) -> str:
        return f"Library({len(self.terms)} terms over {', '.join(self.variables)})"

    @property
    def names(self) -> list[str]:
        """The term names, in column order."""
        return [t.name for t in self.terms]

    @property
    def used_variables(self) -> tuple[str, ...]:
        """The variables some term reads, in ``variables`` order."""
        used = {v for t in self.terms for v in t.variables}
        return tuple(v for v in self.variables if v in used)

    def evaluate(self, X, out: np.ndarray | None = None) -> np.ndarray:
        """``Θ`` for a chunk of samples.

        Parameters
        ----------
        X : array_like, shape (n_samples, n_variables)
            Columns in ``variables`` order.
        out : ndarray, shape (n_samples, n_terms), optional
            Written in place (Fortran order is fastest).

        Returns
        -------
        ndarray, shape (n_samples, n_terms)
            Fortran-ordered unless ``out`` is given.

        Raises
        ------
        DataError
            An inverse term without a floor meets a non-positive denominator.
        """
        X = np.asarray(X, dtype=float)
        if X.ndim != 2 or X.shape[1] != len(self.variables):
            raise DataError(f"library: X has shape {X.shape}, expected (n_samples, {len(self.variables)}) "
                            f"with columns {', '.join(self.variables)}")
        n = X.shape[0]
        col = {v: np.ascontiguousarray(X[:, self._index[v]]) for v in self.used_variables}
        if out is None:
            out = np.empty((n, len(self.terms)), order="F")
        elif out.shape != (n, len(self.terms)):
            raise ValueError(f"out has shape {out.shape}, expected {(n, len(self.terms))}")
        cache: dict = {}
        for j, t in enumerate(self.terms):
            if not t.factors:
                out[:, j] = 1.0
                continue
            for i, (f, p) in enumerate(t.factors):
                v = cache.get((f, p))
                if v is None:
                    v = cache[(f, p)] = _ipow(f.value(col), p)
                if i == 0:
                    out[:, j] = v
                else:
                    out[:, j] *= v
        return out

    def casadi(self, v) -> ca.SX | ca.MX:
        """The terms as a CasADi column ``(n_terms, 1)`` from ``v``, an SX/MX vector of the
        ``variables`` (or a mapping name -> scalar expression)."""
        if isinstance(v, Mapping):
            col = {name: v[name] for name in self.used_variables}
            kind = type(next(iter(col.values()))) if col else ca.SX
        else:
            if v.numel() != len(self.variables):
                raise ConfigError(f"library: symbol vector has {v.numel()} entries, expected {len(self.variables)}")
            col = {name: v[self._index[name]] for name in self.used_variables}
            kind = type(v)
        if not self.terms:
            return kind(0, 1)
        return ca.vertcat(*[kind(1) if not t.factors else t.value(col) for t in self.terms])

    def subset(self, keep) -> "Library":
        """The library of the terms where ``keep`` (bool mask or indices) holds."""
        idx = np.flatnonzero(keep) if np.asarray(keep).dtype == bool else np.asarray(keep, dtype=int)
        return Library([self.terms[i] for i in idx], self.variables)

    def to_dict(self) -> dict:
        return {"variables": list(self.variables), "terms": [t.to_dict() for t in self.terms]}

    @classmethod
    def from_dict(cls, d: Mapping) -> "Library":
        """A library from :meth:`to_dict`; :class:`ArtifactError` if malformed."""
        if not isinstance(d, Mapping) or not isinstance(d.get("terms"), list) or not isinstance(d.get("variables"), list):
            raise ArtifactError(f"term library: expected an object with lists 'terms' and 'variables', got {str(d)[:60]!r}")
        try:
            terms = [Term.from_dict(t) for t in d["terms"]]
            return cls(terms, list(d["variables"]))
        except (KeyError, TypeError, ConfigError) as e:
            raise ArtifactError(f"term library: {e}") from None


def library(variables: Sequence[str], *families: Iterable[Term]) -> Library:
    """A :class:`Library` over ``variables`` of the combined, de-duplicated ``families``."""
    return Library(combine(*families), variables)


# --- pysindy --------------------------------------------------------------------------------
class TermFeatureLibrary(BaseFeatureLibrary):
    """A pysindy feature library of a :class:`Library`'s terms (for checks against pysindy).

    Its input columns are the library's ``variables`` in order: with ``SINDy.fit(x, u=u)``,
    pysindy passes ``[x, u]``, so ``variables`` must be the state names then the control
    (input and disturbance) names. ``get_feature_names`` returns the term names whatever
    ``input_features`` it is given (the names are bound to ``variables``).

    Parameters
    ----------
    terms : tuple of Term
    variables : tuple of str
    """

    def __init__(self, terms=(), variables=()):
        self.terms = terms
        self.variables = variables

    @x_sequence_or_item
    def fit(self, x_full, y=None):
        n_features = x_full[0].shape[x_full[0].ax_coord]
        if n_features != len(self.variables):
            raise ValueError(f"x has {n_features} columns, the library reads {len(self.variables)}: {self.variables}")
        self.library_ = Library(self.terms, self.variables)
        self.n_features_in_ = n_features
        self.n_output_features_ = len(self.library_)
        return self

    @x_sequence_or_item
    def transform(self, x_full):
        check_is_fitted(self)
        out = []
        for x in x_full:
            if x.shape[-1] != self.n_features_in_:
                raise ValueError("x shape does not match training shape")
            flat = np.asarray(x).reshape(-1, self.n_features_in_)
            theta = np.ascontiguousarray(self.library_.evaluate(flat)).reshape(*x.shape[:-1], self.n_output_features_)
            out.append(AxesArray(theta, x.axes))
        return out

    def get_feature_names(self, input_features=None) -> list[str]:
        check_is_fitted(self)
        return self.library_.names


def as_pysindy_library(lib: Library) -> TermFeatureLibrary:
    """A pysindy feature library whose ``transform`` is ``lib.evaluate`` and whose
    ``get_feature_names`` is ``lib.names`` (see :class:`TermFeatureLibrary`)."""
    return TermFeatureLibrary(lib.terms, lib.variables)
