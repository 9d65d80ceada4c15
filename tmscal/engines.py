"""The engine store: identified engine models and their calibrations, versioned, never overwritten.

Layout, beside the datasets (``<store>`` is the dataset store: ``--store``, ``$TMSCAL_STORE`` or
``./datasets``; reading also looks in the shipped ``datasets/engines``)::

    <store>/engines/<name>/
        index.json                  every entry, in order: kind, version, files, created, source
        model.json   model.npz      kind "model", version 1: a tmscal.model artifact (JSON + npz)
        model.parameters.json       its parameters with 95 % intervals (tmscal.engine-parameters)
        model-v2.json ...           version 2 of the same kind, and so on
        calibration.json ...        other kinds (the calibration of ``tmscal calibrate``) alike

An entry's files are written once under names no other entry has, and only then is the entry
appended to ``index.json`` (written atomically): a failed write leaves no entry, and nothing
that existed is replaced. ``version`` counts per kind from 1; the first version of a kind has
the plain name ``<kind>.json``, later ones ``<kind>-v<N>.json``.
"""

from __future__ import annotations

import datetime as _dt
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from tmscal.data.atomic import write_json
from tmscal.errors import ArtifactError, ConfigError, ExistsError, NotFoundError
from tmscal.paths import shipped_datasets, store_root

SCHEMA = "tmscal.engine"
SCHEMA_VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")
_KIND = re.compile(r"^[a-z][a-z0-9_]*$")


@dataclass(frozen=True)
class Entry:
    """One versioned entry of an engine.

    Attributes
    ----------
    engine, kind : str
    version : int
    file : Path
        The entry's main JSON file (an artifact).
    meta : dict
        What wrote it: ``created`` (UTC), ``source`` (run, dataset, recipe), and the kind's own facts.
    """

    engine: str
    kind: str
    version: int
    file: Path
    meta: dict


def check_name(name: str) -> str:
    if not _NAME.match(name or ""):
        raise ConfigError(f"engine name {name!r} is not allowed: use letters, digits, '_', '-', '.', starting with a letter or digit")
    return name


def root(store=None) -> Path:
    """Where engines are written: ``<store>/engines``."""
    return store_root(store) / "engines"


def search_path(store=None) -> list[Path]:
    """The engine roots read, in order: the working store's, then the shipped one."""
    paths = [root(store)]
    shipped = shipped_datasets() / "engines"
    if shipped.resolve() != paths[0].resolve():
        paths.append(shipped)
    return paths


def locate(name: str, store=None) -> Path | None:
    """The directory of engine ``name`` (the working store first), or None."""
    for r in search_path(store):
        d = r / check_name(name)
        if (d / "index.json").is_file():
            return d
    return None


def _read_index(directory: Path) -> dict:
    path = directory / "index.json"
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{path}: not a readable engine index ({exc})") from None
    if doc.get("schema") != SCHEMA or not isinstance(doc.get("entries"), list):
        raise ArtifactError(f"{path}: schema {doc.get('schema')!r}, expected {SCHEMA!r} with a list 'entries'")
    if doc.get("schema_version", 0) > SCHEMA_VERSION:
        raise ArtifactError(f"{path}: schema_version {doc['schema_version']} is newer than this tmscal reads")
    return doc


def entries(name: str, store=None) -> list[Entry]:
    """Every entry of engine ``name``, oldest first."""
    d = locate(name, store)
    if d is None:
        known = ", ".join(list_engines(store)) or "none"
        raise NotFoundError(f"engine {name!r} is not in the engine store {root(store)} (known: {known})")
    doc = _read_index(d)
    return [Entry(name, e["kind"], int(e["version"]), d / e["file"], {k: v for k, v in e.items() if k not in ("kind", "version", "file")})
            for e in doc["entries"]]


def latest(name: str, kind: str, store=None) -> Entry:
    """The newest entry of ``kind`` of engine ``name``."""
    found = [e for e in entries(name, store) if e.kind == kind]
    if not found:
        raise NotFoundError(f"engine {name!r} has no {kind!r} entry")
    return max(found, key=lambda e: e.version)


def list_engines(store=None) -> list[str]:
    """Names of every engine in the search path."""
    out = []
    for r in search_path(store):
        if r.is_dir():
            out += [d.name for d in sorted(r.iterdir()) if (d / "index.json").is_file() and d.name not in out]
    return out


def add(name: str, kind: str, write: Callable[[Path], None], meta: dict | None = None, store=None) -> Entry:
    """Add a new version of ``kind`` to engine ``name`` in the working store.

    Parameters
    ----------
    write : callable
        ``write(stem)`` writes the entry's files, the main one at ``stem.with_suffix(".json")``
        (others may share the stem: ``stem.npz``, ``<stem>.parameters.json``). It must not
        replace anything; the stem is new.
    meta : dict, optional
        JSON facts kept in the index (the source run, dataset, recipe, summary figures).

    Returns
    -------
    Entry
    """
    check_name(name)
    if not _KIND.match(kind):
        raise ConfigError(f"engine entry kind {kind!r} is not allowed: lower-case letters, digits and '_'")
    directory = root(store) / name
    directory.mkdir(parents=True, exist_ok=True)
    index = _read_index(directory) if (directory / "index.json").is_file() else {
        "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "name": name, "entries": []}
    version = 1 + max((int(e["version"]) for e in index["entries"] if e["kind"] == kind), default=0)
    stem = directory / (kind if version == 1 else f"{kind}-v{version}")
    taken = [p for p in directory.glob(stem.name + ".*")]
    if taken:
        raise ExistsError(f"engine {name!r}: {taken[0]} exists but is not in the index; refusing to overwrite it")
    write(stem)
    main = stem.with_suffix(".json")
    if not main.is_file():
        raise ArtifactError(f"engine {name!r}: the {kind!r} writer did not write {main}")
    record = {"kind": kind, "version": version, "file": main.name,
              "created": _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ"), **(meta or {})}
    index["entries"].append(record)
    write_json(directory / "index.json", index)
    return Entry(name, kind, version, main, {k: v for k, v in record.items() if k not in ("kind", "version", "file")})
