"""Artifacts: models, calibrations and results as JSON, with large arrays in an ``.npz`` beside it.

An artifact ``NAME.json`` holds::

    {"schema": "tmscal.model", "schema_version": 1, "tmscal_version": "...",
     "payload": {...},
     "arrays": {"file": "NAME.npz", "sha256": "...", "shapes": {"A": [2, 2], ...}}}   # only with arrays

Each kind of artifact declares an :class:`ArtifactSpec` (schema name, version, required and
optional payload keys with their types, arrays with named dimensions and whether NaN may occur).
:func:`save_artifact` validates against it before writing anything; :func:`load_artifact`
validates again and raises :class:`~tmscal.errors.ArtifactError` naming the key at fault.
Nothing is pickled: arrays are read with ``np.load(allow_pickle=False)``. Writes are atomic
(the ``.npz`` first, then the JSON that points at it by hash).

Models: :func:`save_model` stores a :class:`~tmscal.models.protocol.Model`'s signals, parameters
and a ``kind`` with the JSON (and arrays) its builder needs; :func:`load_model` rebuilds the
CasADi functions through the builder registered with :func:`register_model_kind`.
"""

from __future__ import annotations

import hashlib
import importlib
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from tmscal import __version__
from tmscal.data.atomic import atomic_path, write_json
from tmscal.errors import ArtifactError, NotFoundError
from tmscal.models.protocol import Model, Signal

_JSON_TYPES = {str: "a string", int: "an integer", float: "a number", bool: "true/false", list: "a list", dict: "an object"}


@dataclass(frozen=True)
class ArraySpec:
    """An expected array.

    Parameters
    ----------
    shape : tuple of (str or int)
        One entry per dimension: an int is a fixed size, a str a named size that must agree
        across all arrays of the artifact (and with ``ArtifactSpec.dims``).
    allow_nan : bool
        Whether NaN (and ±inf) may appear.
    """

    shape: tuple
    allow_nan: bool = False


@dataclass(frozen=True)
class ArtifactSpec:
    """What an artifact must contain.

    Parameters
    ----------
    schema : str
        Schema name, e.g. ``"tmscal.model"``.
    version : int
        The version this tmscal writes and the newest it reads.
    keys, optional : mapping of str to type or tuple of types
        Required and optional payload keys (dotted paths reach into nested objects) and their
        JSON types (``str``, ``int``, ``float``, ``bool``, ``list``, ``dict``; ``float``
        accepts integers). Top-level payload keys not named here are errors.
    arrays : mapping of str to ArraySpec
        Required arrays.
    extra_arrays : bool
        Whether arrays not named in ``arrays`` are allowed (free numeric arrays, NaN allowed).
    dims : mapping of str to str
        Named dimensions fixed by the length of a payload list, e.g. ``{"n_x": "states"}``.
    min_version : int
        The oldest version this tmscal still reads.
    """

    schema: str
    version: int
    keys: Mapping[str, type | tuple] = field(default_factory=dict)
    optional: Mapping[str, type | tuple] = field(default_factory=dict)
    arrays: Mapping[str, ArraySpec] = field(default_factory=dict)
    extra_arrays: bool = False
    dims: Mapping[str, str] = field(default_factory=dict)
    min_version: int = 1


@dataclass
class Artifact:
    """A loaded, validated artifact."""

    schema: str
    version: int
    payload: dict
    arrays: dict[str, np.ndarray]
    path: Path
    dims: dict[str, int]


# --- save ------------------------------------------------------------------------------------
def save_artifact(path, spec: ArtifactSpec, payload: dict, arrays: Mapping[str, np.ndarray] | None = None) -> Path:
    """Validate ``payload`` and ``arrays`` against ``spec`` and write them; return the JSON path.

    Parameters
    ----------
    path : str or Path
        The ``.json`` file (the suffix is added when missing); arrays go to the same stem ``.npz``.
    spec : ArtifactSpec
    payload : dict
        JSON-able values (numpy scalars are converted); floats must be finite.
    arrays : mapping of str to ndarray, optional
    """
    path = _json_path(path)
    payload = _plain(payload, "payload")
    arrays = {name: np.asarray(a) for name, a in (arrays or {}).items()}
    _validate(spec, payload, arrays, where=f"{path} (not written)")
    doc = {"schema": spec.schema, "schema_version": spec.version, "tmscal_version": __version__, "payload": payload}
    if arrays:
        npz = path.with_suffix(".npz")
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        data = buf.getvalue()
        with atomic_path(npz) as tmp:
            tmp.write_bytes(data)
        doc["arrays"] = {
            "file": npz.name,
            "sha256": hashlib.sha256(data).hexdigest(),
            "shapes": {name: list(a.shape) for name, a in arrays.items()},
        }
    write_json(path, doc)
    return path


def _json_path(path) -> Path:
    path = Path(path)
    return path if path.suffix == ".json" else path.with_name(path.name + ".json")


def _plain(value, key: str):
    """``value`` as plain JSON types; numpy scalars and arrays converted; non-finite floats rejected."""
    if isinstance(value, dict):
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise ArtifactError(f"key {key}.{bad[0]!r}: object keys must be strings")
        return {k: _plain(v, f"{key}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{key}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist(), key)
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        raise ArtifactError(f"key {key!r} is {value}; JSON has no NaN or infinity (store it in an array)")
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    raise ArtifactError(f"key {key!r} is a {type(value).__name__}, which is not JSON (str, number, bool, list, object)")


# --- load ------------------------------------------------------------------------------------
def load_artifact(path, spec: ArtifactSpec) -> Artifact:
    """Read and validate an artifact written by :func:`save_artifact`.

    Raises
    ------
    NotFoundError
        No such file.
    ArtifactError
        Not JSON, another schema, a newer (or too old) version, a missing or mistyped key, a
        missing, mis-shaped or NaN-holding array, an ``.npz`` that does not match its hash.
    """
    path = _json_path(path)
    if not path.is_file():
        raise NotFoundError(f"artifact {path} does not exist")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except (OSError, ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ArtifactError(f"{path}: not a valid JSON artifact ({type(exc).__name__}: {exc})") from None
    if not isinstance(doc, dict):
        raise ArtifactError(f"{path}: expected a JSON object at the top level")
    schema, version = doc.get("schema"), doc.get("schema_version")
    if schema != spec.schema:
        raise ArtifactError(f"{path}: schema is {schema!r}, expected {spec.schema!r}")
    if not isinstance(version, int) or isinstance(version, bool):
        raise ArtifactError(f"{path}: key 'schema_version' is {version!r}, expected an integer")
    if version > spec.version:
        raise ArtifactError(
            f"{path}: written by a newer tmscal ({doc.get('tmscal_version', '?')}) with {spec.schema} "
            f"schema_version {version}; this tmscal ({__version__}) reads up to version {spec.version}: upgrade tmscal"
        )
    if version < spec.min_version:
        raise ArtifactError(
            f"{path}: {spec.schema} schema_version {version} is older than this tmscal reads "
            f"(>= {spec.min_version}); re-create the artifact"
        )
    payload = doc.get("payload")
    if not isinstance(payload, dict):
        raise ArtifactError(f"{path}: missing key 'payload' (an object)")
    arrays = _read_arrays(path, doc.get("arrays"))
    dims = _validate(spec, payload, arrays, where=str(path))
    return Artifact(schema=schema, version=version, payload=payload, arrays=arrays, path=path, dims=dims)


def _reject_constant(name):
    raise ValueError(f"{name} is not JSON")


def _read_arrays(path: Path, info) -> dict[str, np.ndarray]:
    if info is None:
        return {}
    if not isinstance(info, dict) or not isinstance(info.get("file"), str) or not isinstance(info.get("sha256"), str):
        raise ArtifactError(f"{path}: key 'arrays' must hold 'file' and 'sha256'")
    npz = path.parent / info["file"]
    if npz.parent != path.parent or not info["file"] or info["file"] in (".", ".."):
        raise ArtifactError(f"{path}: key 'arrays.file' must name a file beside the artifact, got {info['file']!r}")
    if not npz.is_file():
        raise ArtifactError(f"{path}: its arrays file {npz.name} is missing")
    data = npz.read_bytes()
    if hashlib.sha256(data).hexdigest() != info["sha256"]:
        raise ArtifactError(f"{path}: {npz.name} does not match the sha256 recorded in key 'arrays.sha256'")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except ValueError as exc:  # object arrays need pickle: refused
        raise ArtifactError(f"{path}: {npz.name} cannot be read without pickle ({exc})") from None
    except Exception as exc:  # not a zip (BadZipFile), truncated (EOFError, zlib.error), a bad member
        raise ArtifactError(f"{path}: {npz.name} is not a readable .npz archive ({type(exc).__name__}: {exc})") from None


# --- validation ------------------------------------------------------------------------------
def _validate(spec: ArtifactSpec, payload: dict, arrays: dict, where: str) -> dict[str, int]:
    """Check ``payload`` and ``arrays`` against ``spec``; return the named dimensions."""
    known_top = {k.split(".")[0] for k in (*spec.keys, *spec.optional)}
    for key in payload:
        if key not in known_top:
            raise ArtifactError(f"{where}: unexpected key {key!r} (known: {', '.join(sorted(known_top))})")
    for table, required in ((spec.keys, True), (spec.optional, False)):
        for key, types in table.items():
            found, value = _lookup(payload, key)
            if not found:
                if required:
                    raise ArtifactError(f"{where}: missing key {key!r}")
                continue
            _check_type(value, types, key, where)
    dims: dict[str, int] = {}
    for dim, key in spec.dims.items():
        found, value = _lookup(payload, key)
        if found and isinstance(value, list):
            dims[dim] = len(value)
    for name, aspec in spec.arrays.items():
        if name not in arrays:
            raise ArtifactError(f"{where}: missing array {name!r}")
        _check_array(name, arrays[name], aspec, dims, where)
    extra = sorted(set(arrays) - set(spec.arrays))
    if extra and not spec.extra_arrays:
        raise ArtifactError(f"{where}: unexpected array {extra[0]!r}")
    for name in extra:
        _check_numeric(name, arrays[name], where)
    return dims


def _lookup(payload: dict, dotted: str):
    node = payload
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _check_type(value, types, key: str, where: str) -> None:
    types = types if isinstance(types, tuple) else (types,)
    ok = any(
        isinstance(value, t) and not (isinstance(value, bool) and t in (int, float))
        or (t is float and isinstance(value, int) and not isinstance(value, bool))
        or (t is type(None) and value is None)
        for t in types
    )
    if not ok:
        expected = " or ".join(_JSON_TYPES.get(t, "null" if t is type(None) else t.__name__) for t in types)
        raise ArtifactError(f"{where}: key {key!r} is {type(value).__name__} {value!r:.60}, expected {expected}")


def _check_numeric(name: str, a: np.ndarray, where: str) -> None:
    if a.dtype.kind not in "fiub":
        raise ArtifactError(f"{where}: array {name!r} has dtype {a.dtype}, expected numbers")


def _check_array(name: str, a: np.ndarray, aspec: ArraySpec, dims: dict, where: str) -> None:
    _check_numeric(name, a, where)
    if a.ndim != len(aspec.shape):
        raise ArtifactError(f"{where}: array {name!r} has shape {a.shape}, expected {_shape_text(aspec.shape)}")
    for axis, (size, want) in enumerate(zip(a.shape, aspec.shape)):
        if isinstance(want, str):
            want_size = dims.setdefault(want, size)
        else:
            want_size = want
        if size != want_size:
            raise ArtifactError(
                f"{where}: array {name!r} has shape {a.shape}, expected {_shape_text(aspec.shape)} "
                f"with {want} = {want_size} (axis {axis} has {size})"
            )
    if not aspec.allow_nan and a.dtype.kind == "f":
        bad = ~np.isfinite(a)
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ArtifactError(f"{where}: array {name!r} has {a[index]} at index {index}, where NaN/inf is not allowed")


def _shape_text(shape) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


# --- models ----------------------------------------------------------------------------------
MODEL_SPEC = ArtifactSpec(
    schema="tmscal.model",
    version=1,
    keys={
        "name": str,
        "kind": str,
        "states": list,
        "inputs": list,
        "disturbances": list,
        "outputs": list,
        "params": list,
        "build": dict,
        "meta": dict,
    },
    arrays={"p": ArraySpec(("n_p",))},
    extra_arrays=True,
    dims={"n_p": "params"},
)

_SIGNAL_GROUPS = ("states", "inputs", "disturbances", "outputs", "params")


@dataclass
class ModelRecord:
    """What a model builder gets back from a model artifact.

    Attributes
    ----------
    name, kind : str
    states, inputs, disturbances, outputs, params : tuple of Signal
    p : ndarray, shape (n_p,)
    build : dict
        The JSON the kind's builder asked to keep (structure, hyper-parameters, ...).
    arrays : dict of str to ndarray
        The kind's own arrays (coefficients, ...), ``p`` excluded.
    meta : dict
    """

    name: str
    kind: str
    states: tuple[Signal, ...]
    inputs: tuple[Signal, ...]
    disturbances: tuple[Signal, ...]
    outputs: tuple[Signal, ...]
    params: tuple[Signal, ...]
    p: np.ndarray
    build: dict
    arrays: dict[str, np.ndarray]
    meta: dict


_MODEL_KINDS: dict[str, Callable[[ModelRecord], Model]] = {}

MODEL_KINDS = {"sindy": "tmscal.identify.sindy.model:model_from_record", "linear": "tmscal.models.linear:model_from_record",
               "dyno": "tmscal.plants.dyno:model_from_record"}
"""Builders of the shipped model kinds, ``kind -> "module:function"``, imported on first use, so
:func:`load_model` rebuilds any of them in a fresh process without a prior import."""

MODEL_SCHEMAS = {"tmscal.sindy-model": "tmscal.identify.sindy.model:model_from_artifact"}
"""Artifacts that store a model's equations in their own schema, ``schema -> "module:function"``;
the function takes ``(path, *, commands)`` and returns the :class:`Model`."""


def register_model_kind(kind: str, build: Callable[[ModelRecord], Model]) -> None:
    """Register the builder that turns a :class:`ModelRecord` of ``kind`` back into a Model."""
    _MODEL_KINDS[kind] = build


def _lazy(target: str) -> Callable:
    module, func = target.split(":")
    return getattr(importlib.import_module(module), func)


def _model_builder(kind: str):
    """The builder of ``kind``: registered, else imported from :data:`MODEL_KINDS`, else None."""
    if kind not in _MODEL_KINDS and kind in MODEL_KINDS:
        _MODEL_KINDS[kind] = _lazy(MODEL_KINDS[kind])
    return _MODEL_KINDS.get(kind)


def artifact_schema(path) -> str | None:
    """The ``schema`` an artifact file declares, or None when it is not a JSON object with one."""
    path = _json_path(path)
    if not path.is_file():
        raise NotFoundError(f"artifact {path} does not exist")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError):
        return None
    schema = doc.get("schema") if isinstance(doc, dict) else None
    return schema if isinstance(schema, str) else None


def save_model(path, model: Model, kind: str, build: dict | None = None, arrays: Mapping[str, np.ndarray] | None = None) -> Path:
    """Save ``model`` as a ``tmscal.model`` artifact that :func:`load_model` can rebuild.

    Parameters
    ----------
    path : str or Path
    model : Model
    kind : str
        The registered kind whose builder rebuilds ``f`` and ``h``.
    build : dict, optional
        JSON the builder needs.
    arrays : mapping, optional
        Arrays the builder needs (``p`` is stored already).
    """
    arrays = dict(arrays or {})
    if "p" in arrays:
        raise ArtifactError("save_model: array name 'p' is reserved for the model's parameters")
    payload = {
        "name": model.name,
        "kind": kind,
        **{group: [_signal_json(s) for s in getattr(model, group)] for group in _SIGNAL_GROUPS},
        "build": dict(build or {}),
        "meta": dict(model.meta),
    }
    return save_artifact(path, MODEL_SPEC, payload, {"p": model.p, **arrays})


def load_model(path, *, commands: bool | None = None) -> Model:
    """Rebuild a Model from a model artifact, in any process, without a prior import.

    A ``tmscal.model`` artifact is rebuilt through its kind's builder (registered, or the shipped
    ones of :data:`MODEL_KINDS`); an artifact of a schema in :data:`MODEL_SCHEMAS` (the SINDy
    runner's ``tmscal.sindy-model``) through that schema's loader. The rebuilt model must declare
    the stored signals (names, units, bounds) and takes the stored ``p``.

    Parameters
    ----------
    path : str or Path
    commands : bool, optional
        For models fitted on lagged actuator positions: True takes the commands as inputs and
        carries each actuator lag as a state, False the positions. None: as the artifact holds
        it (a ``tmscal.model`` as saved; a SINDy model's own artifact as fitted, on positions).
        A ``tmscal.model`` saved in one form cannot be loaded in the other.
    """
    schema = artifact_schema(path)
    if schema in MODEL_SCHEMAS:
        return _lazy(MODEL_SCHEMAS[schema])(path, commands=commands)
    art = load_artifact(path, MODEL_SPEC)
    pl = art.payload
    kind = pl["kind"]
    build = _model_builder(kind)
    if build is None:
        known = ", ".join(sorted({*_MODEL_KINDS, *MODEL_KINDS})) or "none registered"
        raise ArtifactError(f"{art.path}: key 'kind' is {kind!r}, not a registered model kind ({known})")
    saved = pl["build"].get("commands")
    if commands is not None and bool(commands) != bool(saved):
        raise ArtifactError(
            f"{art.path}: this model was saved with commands={bool(saved)}; it loads only as saved "
            f"(asked for commands={bool(commands)})"
        )
    groups = {g: tuple(_signal_from_json(s, f"{g}[{i}]", art.path) for i, s in enumerate(pl[g])) for g in _SIGNAL_GROUPS}
    record = ModelRecord(
        name=pl["name"], kind=kind, p=art.arrays["p"].astype(float), build=pl["build"], meta=pl["meta"],
        arrays={k: v for k, v in art.arrays.items() if k != "p"}, **groups,
    )
    try:
        model = build(record)
    except ArtifactError:
        raise
    except (ValueError, KeyError, IndexError, TypeError, AttributeError, RuntimeError) as exc:
        # a payload that passed the schema but not the builder (CasADi raises RuntimeError)
        raise ArtifactError(f"{art.path}: the {kind!r} builder could not rebuild the model ({type(exc).__name__}: {exc})") from None
    for group in _SIGNAL_GROUPS:
        if tuple(getattr(model, group)) != groups[group]:
            raise ArtifactError(f"{art.path}: the {kind!r} builder made {group} that differ from the stored key {group!r}")
    model.p = record.p.copy()
    model.check()
    return model


def _signal_json(s: Signal) -> dict:
    """A Signal as JSON; an infinite bound is ``null``."""
    bound = lambda v: None if math.isinf(v) else v  # noqa: E731
    return {"name": s.name, "unit": s.unit, "lower": bound(s.lower), "upper": bound(s.upper)}


def _signal_from_json(d, key: str, path) -> Signal:
    if not isinstance(d, dict) or not isinstance(d.get("name"), str) or not isinstance(d.get("unit"), str):
        raise ArtifactError(f"{path}: key {key!r} must be an object with 'name' and 'unit' strings")
    for side in ("lower", "upper"):
        if d.get(side) is not None:
            _check_type(d[side], float, f"{key}.{side}", str(path))
    lower = -math.inf if d.get("lower") is None else float(d["lower"])
    upper = math.inf if d.get("upper") is None else float(d["upper"])
    return Signal(d["name"], d["unit"], lower, upper)
