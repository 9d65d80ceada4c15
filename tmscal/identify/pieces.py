"""The identification data: a dataset cut into pieces (cases, or time parts of a recording),
each filtered and differentiated on its own, never across a boundary.

A :class:`Piece` keeps the raw measurements (free-run errors are measured against them) beside
the filtered states and outputs and the states' time derivatives (what the regression fits).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tmscal.data.dataset import Dataset
from tmscal.errors import ConfigError, DataError
from tmscal.identify.splits import SETS, split_cases, split_time, subset_cases
from tmscal.signals.derivatives import METHOD_OPTIONS, differentiate
from tmscal.signals.filters import moving_average


@dataclass
class Roles:
    """Channel names by role, in model order."""

    states: list[str]
    inputs: list[str]
    disturbances: list[str]
    outputs: list[str]

    @property
    def all(self) -> list[str]:
        return [*self.states, *self.inputs, *self.disturbances, *self.outputs]


@dataclass
class Piece:
    """One case, or one time part of a recording.

    Attributes
    ----------
    name : str
    attrs : dict
        The case's attributes (configuration, climate, ...).
    t : ndarray, shape (n,)
        Seconds from the piece's start (``t_start + t`` is the time in its case).
    x_raw, x : ndarray, shape (n, n_x)
        Measured and filtered states.
    x_dot : ndarray, shape (n, n_x)
        Time derivatives of the filtered states.
    u : ndarray, shape (n, n_u)
        The inputs the model reads: the commands, or their actuator lags
        (:mod:`tmscal.identify.sindy.input_lags`), then ``u_cmd`` holds the commands.
    d : ndarray, shape (n, n_d)
    y_raw, y : ndarray, shape (n, n_y)
        Measured and filtered algebraic outputs.
    u_lead : ndarray, shape (m, n_u), optional
        The logged inputs of the same case before the piece (a time split's later parts): what
        a state made of the inputs alone, such as a filtered copy, has seen by the piece's start.
    """

    name: str
    attrs: dict
    t: np.ndarray
    x_raw: np.ndarray
    u: np.ndarray
    d: np.ndarray
    y_raw: np.ndarray
    x: np.ndarray = field(default=None)
    x_dot: np.ndarray = field(default=None)
    y: np.ndarray = field(default=None)
    u_cmd: np.ndarray = field(default=None)
    t_start: float = 0.0  # s from the case's start to the piece's first sample (the recording's own time axis)
    u_lead: np.ndarray = field(default=None)

    @property
    def n(self) -> int:
        return len(self.t)


def resolve_roles(ds: Dataset, overrides) -> Roles:
    """The recipe's channel roles, each defaulting to the dataset's channels of that role
    (less those the recipe names for another role: ``states = ["y"]`` takes a measured output
    ``y`` as the state). A dataset with no state and neither states nor outputs named in the
    recipe has its outputs taken as the states.

    Raises
    ------
    ConfigError
        A named channel the dataset does not have, one named twice, or no state.
    """
    out = {}
    pairs = (("states", "state"), ("inputs", "input"), ("disturbances", "disturbance"), ("outputs", "output"))
    explicit = {n for role, _ in pairs for n in (getattr(overrides, role) or [])}
    for role, ds_role in pairs:
        given = getattr(overrides, role)
        # a channel the recipe gives a role explicitly leaves its dataset role's default list
        out[role] = list(given) if given is not None else [n for n in ds.names_by_role(ds_role) if n not in explicit]
    if not out["states"] and overrides.states is None and overrides.outputs is None and out["outputs"]:
        # a recording of inputs and measured outputs only: the outputs are what the model simulates
        out["states"], out["outputs"] = out["outputs"], []
    roles = Roles(**out)
    names = roles.all
    missing = [n for n in names if n not in ds.channel_names]
    if missing:
        raise ConfigError(f"channels {missing} are not in dataset {ds.name!r}; it has {ds.channel_names}")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ConfigError(f"channel {dup[0]!r} is given more than one role")
    if not roles.states:
        raise ConfigError(f"no states: dataset {ds.name!r} has no channel with role 'state'; set channels.states")
    return roles


def _piece(ds: Dataset, roles: Roles, sl: slice, name: str, attrs: dict, lead: slice | None = None) -> Piece:
    """Rows ``sl`` of the dataset's table as a piece (time from the piece's start); rows
    ``lead`` its inputs' lead-in (:attr:`Piece.u_lead`)."""
    block = ds.table.iloc[sl]
    arrays = []
    for names in (roles.states, roles.inputs, roles.disturbances, roles.outputs):
        a = block[names].to_numpy(dtype=float) if names else np.zeros((len(block), 0))
        bad = ~np.isfinite(a)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise DataError(f"dataset {ds.name!r}, case {name!r}: channel {names[c]!r} is not finite at row {r}")
        arrays.append(a)
    t = block["t"].to_numpy(dtype=float)
    u_lead = ds.table.iloc[lead][roles.inputs].to_numpy(dtype=float) if lead is not None and roles.inputs else None
    if u_lead is not None and not np.isfinite(u_lead).all():
        u_lead = None  # a gap before the piece: the copies start at rest instead
    return Piece(name, dict(attrs), t - t[0], *arrays, t_start=float(t[0]), u_lead=u_lead)


def copy_raw(pieces: list[Piece]) -> list[Piece]:
    """New pieces over the same raw arrays, without the filtered states, derivatives and lags
    (a second fit of the same data with other settings)."""
    return [Piece(p.name, dict(p.attrs), p.t, p.x_raw, p.u if p.u_cmd is None else p.u_cmd, p.d, p.y_raw, t_start=p.t_start,
                  u_lead=p.u_lead) for p in pieces]


def check_uniform(ds: Dataset) -> None:
    """Raise :class:`DataError` unless every case is sampled on one uniform step."""
    if ds.dt is not None:
        return
    for cid, sl in zip(ds.case_ids(), ds.case_slices()):
        d = np.diff(ds.table["t"].to_numpy()[sl])
        if d.size and d.max() - d.min() > 1e-6 * np.median(d):
            raise DataError(
                f"dataset {ds.name!r}, case {cid}: the sample times are not uniform (steps from {d.min():.6g} to "
                f"{d.max():.6g} s); identification needs one step: ingest again with --resample STEP "
                f"(e.g. --resample {float(np.median(d)):.3g}s)"
            )


def _attrs(ds: Dataset) -> list[dict]:
    return [dict(a) for a in ds.cases] if ds.cases else [{} for _ in ds.case_ids()]


def whole_cases(ds: Dataset, roles: Roles) -> list[Piece]:
    """Every case of the dataset as one piece (raw arrays only)."""
    return [_piece(ds, roles, sl, _label(a, cid), a) for a, cid, sl in zip(_attrs(ds), ds.case_ids(), ds.case_slices())]


def cut(ds: Dataset, roles: Roles, split, seed: int) -> dict[str, list[Piece]]:
    """The dataset's pieces for train / validation / test (raw arrays only).

    ``split.by = "case"`` deals whole cases (:func:`split_cases`); ``"time"`` cuts every case
    at the fractions of its length (:func:`split_time`). With ``split.subset = N`` only N cases,
    spread over the ``stratify`` groups (:func:`subset_cases`), are used.
    """
    check_uniform(ds)
    pieces: dict[str, list[Piece]] = {s: [] for s in SETS}
    case_ids, attrs, slices = ds.case_ids(), _attrs(ds), ds.case_slices()
    if split.subset is not None:
        keep = subset_cases(attrs, split.subset, split.stratify, seed)
        case_ids, attrs, slices = [case_ids[i] for i in keep], [attrs[i] for i in keep], [slices[i] for i in keep]
    if split.by == "case":
        for s, idx in split_cases(attrs, split.fractions, split.stratify, seed).items():
            pieces[s] = [_piece(ds, roles, slices[i], _label(attrs[i], case_ids[i]), attrs[i]) for i in idx]
        return pieces
    for a, cid, sl in zip(attrs, case_ids, slices):
        for s, part in split_time(sl.stop - sl.start, split.fractions).items():
            sub = slice(sl.start + part.start, sl.start + part.stop)
            pieces[s].append(_piece(ds, roles, sub, f"{_label(a, cid)}:{s}", a, lead=slice(sl.start, sub.start)))
    return pieces


def _label(attrs: dict, case_id) -> str:
    return str(attrs.get("label", f"case{case_id}"))


def preprocess(pieces: list[Piece], roles: Roles, filt, deriv) -> None:
    """Filter states and outputs and differentiate the filtered states, piece by piece (in place)."""
    targets = set(filt.channels) if filt.channels is not None else set(roles.states) | set(roles.outputs)
    unknown = targets - set(roles.states) - set(roles.outputs)
    if unknown:
        raise ConfigError(f"filter.channels {sorted(unknown)} are not states or outputs of the recipe")

    def smooth(a, names, piece):
        if filt.kind == "none" or filt.window == 1 or a.shape[1] == 0:
            return a.copy()
        if filt.window > len(a):
            raise DataError(f"piece {piece.name!r} has {len(a)} samples, fewer than filter.window = {filt.window}; "
                            "lower filter.window or set it to \"auto\"")
        out = a.copy()
        cols = [k for k, n in enumerate(names) if n in targets]
        if cols:
            out[:, cols] = moving_average(a[:, cols], filt.window, filt.kind)
        return out

    for p in pieces:
        p.x = smooth(p.x_raw, roles.states, p)
        p.y = smooth(p.y_raw, roles.outputs, p)
        try:
            p.x_dot = differentiate(p.x, p.t, deriv.method, **deriv.options)
        except ValueError as exc:
            keys = ", ".join(f"derivatives.options.{k}" for k in METHOD_OPTIONS.get(deriv.method, {})) or "derivatives.options"
            raise DataError(f"piece {p.name!r} ({p.n} samples): {exc}; change derivatives.method or {keys} "
                            "(a window_length of \"auto\" fits it to the data), or give the piece more samples "
                            "(split.fractions)") from None
