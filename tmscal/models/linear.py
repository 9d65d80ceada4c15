"""Linear state-space models of the protocol, with their entries as parameters.

A model of this kind is::

    dx/dt = A (x − x̄) + B (u − ū) + E (d − d̄) + c,        y = x

about a reference point ``(x̄, ū, d̄)`` (where it was identified), with the states themselves as
outputs: the measured signals it predicts. Its parameters ``p`` are the entries of ``A``, ``B``,
``E`` (row by row) and ``c``, so the generic estimator (:func:`tmscal.identify.estimate.estimate`)
can fit them and linearisation (MPC) gives them back exactly. Saved as a ``tmscal.model`` artifact
of kind ``"linear"`` (the point in its build JSON, the entries in ``p``).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tmscal.errors import ConfigError
from tmscal.models.protocol import Model, Signal

KIND = "linear"


def parameter_names(states, inputs, disturbances) -> list[str]:
    """``A[x_i,x_j]``, ``B[x_i,u_j]``, ``E[x_i,d_j]``, ``c[x_i]`` in the order of ``p``."""
    out = []
    for mat, cols in (("A", states), ("B", inputs), ("E", disturbances)):
        out += [f"{mat}[{r},{c}]" for r in states for c in cols]
    return out + [f"c[{r}]" for r in states]


def pack(A, B, E, c) -> np.ndarray:
    """``p`` (n_x² + n_x·n_u + n_x·n_d + n_x,) from the matrices."""
    return np.concatenate([np.asarray(M, dtype=float).ravel() for M in (A, B, E, c)])


def unpack(p, nx: int, nu: int, nd: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, E, c)`` from ``p``."""
    p = np.asarray(p, dtype=float).ravel()
    sizes = np.cumsum([nx * nx, nx * nu, nx * nd])
    if p.size != sizes[-1] + nx:
        raise ConfigError(f"linear model: p has {p.size} entries, expected {sizes[-1] + nx}")
    A, B, E, c = np.split(p, [*sizes])
    return A.reshape(nx, nx), B.reshape(nx, nu), E.reshape(nx, nd), c


def linear_model(name: str, states, inputs, disturbances, A, B, E, c, x_ref, u_ref, d_ref, meta: dict | None = None) -> Model:
    """The :class:`Model` ``dx/dt = A(x − x̄) + B(u − ū) + E(d − d̄) + c``, ``y = x``.

    Parameters
    ----------
    name : str
    states, inputs, disturbances : sequence of Signal
    A : array_like, shape (n_x, n_x)
    B : array_like, shape (n_x, n_u)
    E : array_like, shape (n_x, n_d)
    c : array_like, shape (n_x,)
    x_ref, u_ref, d_ref : array_like
        The reference point ``x̄, ū, d̄``.
    meta : dict, optional
    """
    states, inputs, disturbances = tuple(states), tuple(inputs), tuple(disturbances)
    nx, nu, nd = len(states), len(inputs), len(disturbances)
    p_value = pack(A, B, E, c)
    unpack(p_value, nx, nu, nd)  # checks the sizes
    x_ref, u_ref, d_ref = (np.asarray(v, dtype=float).reshape(-1) for v in (x_ref, u_ref, d_ref))
    for what, v, n in (("x_ref", x_ref, nx), ("u_ref", u_ref, nu), ("d_ref", d_ref, nd)):
        if v.size != n:
            raise ConfigError(f"linear model {name!r}: {what} has {v.size} entries, expected {n}")
    x, u, d = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("d", nd)
    p = ca.SX.sym("p", p_value.size)
    k = 0
    mats = []
    for rows, cols in ((nx, nx), (nx, nu), (nx, nd)):
        mats.append(ca.reshape(p[k:k + rows * cols], cols, rows).T)  # row-major entries
        k += rows * cols
    cvec = p[k:k + nx]
    xdot = mats[0] @ (x - x_ref) + mats[1] @ (u - u_ref) + mats[2] @ (d - d_ref) + cvec
    names = parameter_names([s.name for s in states], [s.name for s in inputs], [s.name for s in disturbances])
    outputs = tuple(Signal(s.name, s.unit) for s in states)
    info = {"kind": KIND, "x_ref": x_ref.tolist(), "u_ref": u_ref.tolist(), "d_ref": d_ref.tolist(), **(meta or {})}
    return Model.from_expressions(name, x=x, u=u, d=d, p=p, xdot=xdot, y=x, states=states, inputs=inputs,
                                  disturbances=disturbances, outputs=outputs, params=[Signal(n) for n in names],
                                  p_value=p_value, meta=info)


def matrices(model: Model) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, E, c)`` of a linear model at its current ``p``."""
    return unpack(model.p, model.nx, model.nu, model.nd)


def save_linear(path, model: Model):
    """Save a linear model as a ``tmscal.model`` artifact of kind ``"linear"``."""
    from tmscal.models.artifacts import save_model

    meta = model.meta
    build = {"x_ref": meta["x_ref"], "u_ref": meta["u_ref"], "d_ref": meta["d_ref"]}
    return save_model(path, model, KIND, build)


def model_from_record(record) -> Model:
    """The artifact builder of kind ``"linear"`` (:data:`tmscal.models.artifacts.MODEL_KINDS`)."""
    b = record.build
    nx, nu, nd = len(record.states), len(record.inputs), len(record.disturbances)
    A, B, E, c = unpack(record.p, nx, nu, nd)
    meta = {k: v for k, v in record.meta.items() if k not in ("x_ref", "u_ref", "d_ref", "kind")}
    return linear_model(record.name, record.states, record.inputs, record.disturbances, A, B, E, c,
                        b["x_ref"], b["u_ref"], b["d_ref"], meta)
