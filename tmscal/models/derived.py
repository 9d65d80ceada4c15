"""Outputs added to a model from formulas over its signals.

An identified model predicts what it was fitted on; a controller may need to price something
it does not output, e.g. the chiller's electrical power from the coolant-side heat
``ρc·m_8·(T_2 − T_3)`` over a COP law, or pump power from speed by the affinity law. A recipe
gives such outputs as formulas::

    [model.derived]
    Q_chil = { expr = "0.0601 * m_8 * (T_2 - T_3)", unit = "kW" }
    Pel_chil = { expr = "fmax(Q_chil, 0) / cop", unit = "kW" }

A formula reads the model's states, inputs, disturbances and outputs by name, earlier derived
outputs, numbers, ``+ - * / **``, comparisons-free functions ``exp log sqrt fabs fmin fmax tanh``,
and nothing else (it is parsed, never evaluated as Python). The new outputs follow the model's
own, so everything built on ``h`` (simulation, linearisation, MPC, NMPC) sees them.
"""

from __future__ import annotations

import ast
import operator

import casadi as ca

from tmscal.errors import ConfigError
from tmscal.models.casadi_tools import symbols
from tmscal.models.protocol import Model, Signal

FUNCTIONS = {"exp": ca.exp, "log": ca.log, "sqrt": ca.sqrt, "fabs": ca.fabs, "fmin": ca.fmin, "fmax": ca.fmax, "tanh": ca.tanh}
_BINARY = {ast.Add: operator.add, ast.Sub: operator.sub, ast.Mult: operator.mul, ast.Div: operator.truediv, ast.Pow: operator.pow}
_UNARY = {ast.USub: operator.neg, ast.UAdd: operator.pos}


def formula(text: str, names: dict, where: str):
    """The CasADi expression of ``text`` over the symbols ``names``; :class:`ConfigError` on anything else."""
    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise ConfigError(f"{where}: {text!r} is not a formula ({exc.msg})") from None

    def ev(node):
        if isinstance(node, ast.Expression):
            return ev(node.body)
        if isinstance(node, ast.Constant) and isinstance(node.value, (int, float)) and not isinstance(node.value, bool):
            return float(node.value)
        if isinstance(node, ast.Name):
            if node.id not in names:
                raise ConfigError(f"{where}: {text!r} names {node.id!r}, which is none of {sorted(names)}")
            return names[node.id]
        if isinstance(node, ast.BinOp) and type(node.op) in _BINARY:
            return _BINARY[type(node.op)](ev(node.left), ev(node.right))
        if isinstance(node, ast.UnaryOp) and type(node.op) in _UNARY:
            return _UNARY[type(node.op)](ev(node.operand))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in FUNCTIONS and not node.keywords:
            return FUNCTIONS[node.func.id](*(ev(a) for a in node.args))
        raise ConfigError(f"{where}: {text!r}: {ast.unparse(node)!r} is not allowed (numbers, names, + - * / **, "
                          f"{', '.join(FUNCTIONS)})")

    return ev(tree)


def with_outputs(model: Model, derived: dict) -> Model:
    """``model`` with the outputs ``derived = {name: (formula, unit)}`` appended, in order.

    Raises
    ------
    ConfigError
        A name the model already has, or a formula that is not one (see :func:`formula`).
    """
    if not derived:
        return model
    x, u, d, p = symbols(model)
    y = model.h(x, u, d, p)
    names = {}
    for group, sym in (("states", x), ("inputs", u), ("disturbances", d)):
        for i, s in enumerate(getattr(model, group)):
            names[s.name] = sym[i]
    for i, s in enumerate(model.outputs):
        names[s.name] = y[i]
    extra, signals = [], []
    for name, (text, unit) in derived.items():
        if name in names:
            raise ConfigError(f"model {model.name!r}: derived output {name!r} is already one of its signals")
        e = formula(str(text), names, f"model {model.name!r} derived output {name!r}")
        e = e if isinstance(e, (ca.SX, ca.MX)) else type(x)(e)
        names[name] = e
        extra.append(e)
        signals.append(Signal(name, unit))
    h = ca.Function(model.h.name(), [x, u, d, p], [ca.vertcat(y, *extra)], ["x", "u", "d", "p"], ["y"])
    out = Model(model.name, model.states, model.inputs, model.disturbances, (*model.outputs, *signals), model.params,
                model.p.copy(), model.f, h, {**model.meta, "derived_outputs": {k: v[0] for k, v in derived.items()}})
    out.check()
    return out
