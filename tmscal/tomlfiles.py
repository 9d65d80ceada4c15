"""The TOML files users write (recipes, channel maps): read one line of error at a time.

:func:`read_toml` refuses what is not a readable UTF-8 TOML file, and :func:`explain` turns
pydantic's validation errors (several lines each, with a documentation URL) into one line per
error naming the key, what was given and what is allowed.
"""

from __future__ import annotations

import tomllib
import types
import typing
from pathlib import Path

from pydantic import BaseModel, ValidationError

from tmscal.errors import ConfigError

MAX_SHOWN = 3


def read_toml(path: Path, what: str) -> dict:
    """A TOML file's table; :class:`ConfigError` (one line, naming the file) if it cannot be read."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a {what} file")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what} file") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start}); a {what} is a UTF-8 TOML file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None


def explain(exc: ValidationError, model: type[BaseModel] | None = None) -> str:
    """One line for ``exc``: per error the key (``a.b[0].c``), what was given and what is allowed.

    Parameters
    ----------
    exc : ValidationError
    model : BaseModel subclass, optional
        The model validated; for an unknown key, the keys allowed there are listed from it.
    """
    errors = exc.errors()
    parts = [_one(e, model) for e in errors[:MAX_SHOWN]]
    if len(errors) > MAX_SHOWN:
        parts.append(f"and {len(errors) - MAX_SHOWN} more")
    return "; ".join(dict.fromkeys(parts))


def _dotted(loc) -> str:
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _given(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _one(err: dict, model) -> str:
    loc, kind = tuple(err.get("loc", ())), err.get("type", "")
    key = _dotted(loc)
    given = _given(err.get("input"))
    if kind == "extra_forbidden":
        allowed = _fields_at(model, loc[:-1])
        return f"unknown key {key!r}" + (f" (allowed there: {', '.join(allowed)})" if allowed else "")
    if kind == "missing":
        if loc and isinstance(loc[-1], int):
            return f"key {_dotted(loc[:-1])!r}: {given} has too few items (item {loc[-1]} is missing)"
        return f"missing key {key!r}"
    if kind == "literal_error":
        return f"key {key!r}: {given} is not allowed; use {(err.get('ctx') or {}).get('expected', 'another value')}"
    msg = str(err.get("msg", "")).splitlines()[0] if err.get("msg") else kind
    if kind in ("value_error", "assertion_error"):  # a validator's own sentence says what is wrong
        msg = msg.removeprefix("Value error, ").removeprefix("Assertion failed, ")
        return msg if not loc else f"key {key!r}: {msg}"
    if msg.startswith("Input should be "):
        msg = "expected " + msg.removeprefix("Input should be ")
    return f"key {key!r}: {given} given; {msg[:1].lower() + msg[1:]}"


def _fields_at(model, loc) -> list[str]:
    """The field names of the model reached by ``loc`` from ``model``, or [] when unknown."""
    node = model
    for part in loc:
        if node is None:
            return []
        if isinstance(part, int):
            continue  # an item of a list: same model
        if not (isinstance(node, type) and issubclass(node, BaseModel)) or part not in node.model_fields:
            node = _model_in(node)  # a dict's value
            if not (isinstance(node, type) and issubclass(node, BaseModel)) or part not in node.model_fields:
                return []
        node = _model_in(node.model_fields[part].annotation)
    if isinstance(node, type) and issubclass(node, BaseModel):
        return [n for n, f in node.model_fields.items() if not f.exclude]
    return []


def _model_in(annotation):
    """The BaseModel inside an annotation (``X``, ``list[X]``, ``dict[str, X]``, ``X | None``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) in (typing.Union, types.UnionType, list, dict, tuple):
        for a in reversed(args):
            found = _model_in(a)
            if found is not None:
                return found
    return None
