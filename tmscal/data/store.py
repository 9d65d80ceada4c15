"""The dataset store: ``<store>/<name>/data.parquet`` + ``dataset.json``.

Reading looks in the working store (``--store``, ``$TMSCAL_STORE`` or ``./datasets``) first,
then in the datasets shipped at the repo root. Writing goes to the working store only, through
a temporary directory renamed into place, and never replaces a dataset without ``force``.

A writer holds the dataset's lock, ``<store>/.<name>.lock`` (an exclusive ``flock`` that the
kernel drops when its process dies; the file names the owner's pid and host), from the moment
it reserves the name to the rename: a second writer of the same name is refused at once with
the owner named, and a lock or temporary left by a killed writer is recognised as stale and
cleared. On load, ``dataset.json`` is checked key by key and ``data.parquet`` against the
sha256 recorded for it (``data_sha256``, a hash of the file; for datasets written before it
existed, ``content_sha256``, a hash of the table), so a damaged or edited dataset is an error
naming the file, not a crash later on.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import math
import os
import shutil
import socket
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from tmscal import __version__, interrupt
from tmscal.data.dataset import Channel, Dataset, table_sha256
from tmscal.errors import ArtifactError, ConfigError, ExistsError, NotFoundError, TmscalError
from tmscal.paths import check_name as _check_path_name, shipped_datasets, store_root

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX: no locking, the rename still refuses to mix
    fcntl = None

SCHEMA = "tmscal.dataset"
SCHEMA_VERSION = 1
_TEMP = "~"  # in temporary names: a character no dataset name has, so globs match one dataset only


def check_name(name: str) -> str:
    return _check_path_name(name, "dataset name")


def search_path(store=None) -> list[Path]:
    """The stores searched for a dataset, in order."""
    paths = [store_root(store)]
    shipped = shipped_datasets()
    if shipped.resolve() not in {p.resolve() for p in paths if p.exists()}:
        paths.append(shipped)
    return paths


def locate(name: str, store=None) -> Path | None:
    """The directory of dataset ``name`` (one holding a ``dataset.json``), or None."""
    for root in search_path(store):
        d = root / name
        if (d / "dataset.json").is_file():
            return d
    return None


def metadata(ds: Dataset) -> dict:
    return {
        "schema": SCHEMA,
        "schema_version": SCHEMA_VERSION,
        "name": ds.name,
        "dt": ds.dt,
        "n_samples": int(len(ds.table)),
        "content_sha256": ds.content_sha256(),
        "channels": [c.to_dict() for c in ds.channels],
        "cases": ds.cases,
        "provenance": ds.provenance,
    }


def check_free(name: str, store=None, *, force: bool = False) -> Path:
    """The directory dataset ``name`` would be saved to; :class:`ExistsError` if taken and not ``force``."""
    target = store_root(store) / check_name(name)
    if target.exists() and not force:
        raise ExistsError(f"dataset {name!r} exists at {target}; pass --force to replace it")
    return target


class DatasetWriter:
    """What :func:`writing` yields: stage a dataset under a temporary name, then commit it.

    A commit keeps the dataset it replaced aside until :func:`writing` ends: an exception
    before then (a run that fails to finish, a signal) puts the old dataset back.
    """

    def __init__(self, target: Path, force: bool):
        self.target, self.force = target, force
        self.staged: Path | None = None
        self.committed = False
        self.old = target.with_name(f".{target.name}{_TEMP}old")

    def stage(self, ds: Dataset) -> Path:
        """Write ``ds`` beside the target under a temporary name; returns that directory."""
        if ds.name != self.target.name:
            raise ConfigError(f"dataset {ds.name!r} staged for {self.target.name!r}")
        self._discard_staged()
        ds.provenance.setdefault("tmscal_version", __version__)
        meta = metadata(ds)
        tmp = Path(tempfile.mkdtemp(prefix=f".{self.target.name}{_TEMP}", suffix=".tmp", dir=self.target.parent))
        self.staged = tmp
        table = pa.Table.from_pandas(ds.table, preserve_index=False)
        pq.write_table(table, tmp / "data.parquet", compression="zstd")
        meta["data_sha256"] = _file_sha256(tmp / "data.parquet")
        (tmp / "dataset.json").write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n")
        interrupt.step(f"stage dataset {ds.name}")
        return tmp

    def commit(self) -> Path:
        """Rename the staged dataset into place; an existing one (under ``force``) is moved aside."""
        if self.staged is None:
            raise ConfigError(f"dataset {self.target.name!r}: nothing staged to commit")
        interrupt.step(f"commit dataset {self.target.name}")
        if self.target.exists():
            if not self.force:
                raise ExistsError(f"dataset {self.target.name!r} exists at {self.target}; pass --force to replace it")
            shutil.rmtree(self.old, ignore_errors=True)
            os.replace(self.target, self.old)
        os.replace(self.staged, self.target)
        self.staged, self.committed = None, True
        return self.target

    def _discard_staged(self) -> None:
        if self.staged is not None:
            shutil.rmtree(self.staged, ignore_errors=True)
            self.staged = None

    def _finalise(self) -> None:
        self._discard_staged()
        shutil.rmtree(self.old, ignore_errors=True)

    def _roll_back(self) -> None:
        self._discard_staged()
        if self.committed:
            shutil.rmtree(self.target, ignore_errors=True)
            if self.old.is_dir():
                os.replace(self.old, self.target)
            self.committed = False


@contextlib.contextmanager
def writing(name: str, store=None, *, force: bool = False):
    """Reserve dataset ``name`` in the working store for this process; yields a :class:`DatasetWriter`.

    Checks the name and that it is free (or ``force``) before any work, takes the dataset's
    lock and clears what a killed writer left. Leaving normally keeps what was committed;
    leaving by an exception (or signal) removes what was staged and undoes a commit, so the
    store holds the old dataset or none, never a half-written one.

    Raises
    ------
    ConfigError
        A name that is not allowed.
    ExistsError
        The dataset exists (without ``force``), or another live process is writing it.
    """
    target = check_free(name, store, force=force)
    made = [d for d in (target.parent, *target.parent.parents) if not d.exists()]
    target.parent.mkdir(parents=True, exist_ok=True)
    try:
        with _locked(target):
            _clear_stale(target)
            check_free(name, store, force=force)  # again, now that no one else can write it
            writer = DatasetWriter(target, force)
            try:
                yield writer
            except BaseException:
                writer._roll_back()
                raise
            writer._finalise()
    finally:
        for d in made:  # a store made for a write that failed: leave nothing
            try:
                d.rmdir()
            except OSError:
                break


def save(ds: Dataset, store=None, *, force: bool = False) -> Path:
    """Write ``ds`` to the working store; return its directory."""
    with writing(ds.name, store, force=force) as w:
        w.stage(ds)
        return w.commit()


def _lock_path(target: Path) -> Path:
    return target.with_name(f".{target.name}.lock")


@contextlib.contextmanager
def _locked(target: Path):
    path = _lock_path(target)
    if fcntl is None:  # pragma: no cover
        yield
        return
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = _read_owner(fd)
            os.close(fd)
            raise ExistsError(
                f"dataset {target.name!r} is being written by another process ({owner}; lock {path}); "
                f"wait for it to finish, or choose another --dataset name"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.fstat(fd).st_ino == os.stat(path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder before us removed the file we locked: lock the new one
    try:
        os.ftruncate(fd, 0)
        started = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")
        os.write(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": started}).encode())
        yield
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)
        os.close(fd)


def _read_owner(fd: int) -> str:
    try:
        owner = json.loads(os.pread(fd, 4096, 0) or b"{}")
        return f"pid {int(owner['pid'])} on {owner.get('host', '?')}, since {owner.get('started', '?')}"
    except (OSError, ValueError, KeyError, TypeError):
        return "owner unknown"


def _clear_stale(target: Path) -> None:
    """With the lock held: remove temporaries a killed writer left, restore a dataset it had
    moved aside mid-replace."""
    for tmp in target.parent.glob(f".{target.name}{_TEMP}*.tmp"):
        shutil.rmtree(tmp, ignore_errors=True)
    old = target.with_name(f".{target.name}{_TEMP}old")
    if old.is_dir():
        if target.exists():
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(old, target)


def _file_sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


_CHANNEL_KEYS = {"name": str, "unit": str, "role": str, "quantity": str, "source": str, "source_unit": str,
                 "difference": bool, "interpolation": str}


def read_metadata(path: Path) -> dict:
    """``dataset.json`` of the dataset in directory ``path``, checked key by key.

    Raises
    ------
    ArtifactError
        Not JSON, another schema or a newer version, a missing key or one of the wrong type,
        naming the file and the key.
    """
    file = path / "dataset.json"
    try:
        meta = json.loads(file.read_text(encoding="utf-8"), parse_constant=_reject_constant)
    except (OSError, ValueError) as exc:
        raise ArtifactError(f"{file}: not a readable dataset description ({exc})") from None
    if not isinstance(meta, dict):
        raise ArtifactError(f"{file}: expected a JSON object, found {type(meta).__name__}")
    if meta.get("schema") != SCHEMA:
        raise ArtifactError(f"{file}: schema is {meta.get('schema')!r}, expected {SCHEMA!r}")
    version = meta.get("schema_version", 0)
    if not isinstance(version, int) or isinstance(version, bool):
        raise ArtifactError(f"{file}: key 'schema_version' is {version!r}, expected an integer")
    if version > SCHEMA_VERSION:
        raise ArtifactError(
            f"{file}: schema_version {meta['schema_version']} is newer than this tmscal "
            f"({__version__}) reads (≤ {SCHEMA_VERSION}); upgrade tmscal"
        )
    for key in ("name", "channels", "cases"):
        if key not in meta:
            raise ArtifactError(f"{file}: missing key {key!r}")
    _check(file, "name", meta["name"], str)
    _check(file, "channels", meta["channels"], list)
    _check(file, "cases", meta["cases"], list)
    for key, types in (("dt", (int, float, type(None))), ("n_samples", int), ("content_sha256", str),
                       ("data_sha256", str), ("provenance", dict)):
        if key in meta:
            _check(file, key, meta[key], types)
    if meta.get("dt") is not None and not (math.isfinite(meta["dt"]) and meta["dt"] > 0):
        raise ArtifactError(f"{file}: key 'dt' is {meta['dt']!r}, expected a step > 0 s or null")
    names = set()
    for i, c in enumerate(meta["channels"]):
        where = f"channels[{i}]"
        _check(file, where, c, dict)
        for key in ("name", "unit"):
            if key not in c:
                raise ArtifactError(f"{file}: key {where!r} has no {key!r}")
        for key, value in c.items():
            if key not in _CHANNEL_KEYS:
                raise ArtifactError(f"{file}: key {where + '.' + key!r} is unknown (known: {', '.join(_CHANNEL_KEYS)})")
            _check(file, f"{where}.{key}", value, _CHANNEL_KEYS[key])
        if c["name"] in names or c["name"] in ("case", "t"):
            raise ArtifactError(f"{file}: key {where + '.name'!r}: channel {c['name']!r} is repeated or reserved")
        names.add(c["name"])
        try:
            Channel(**c)
        except TmscalError as exc:
            raise ArtifactError(f"{file}: key {where!r}: {exc}") from None
    for i, c in enumerate(meta["cases"]):
        _check(file, f"cases[{i}]", c, dict)
    return meta


def _reject_constant(name):
    raise ValueError(f"{name} is not JSON")


def _check(file: Path, key: str, value, types) -> None:
    types = types if isinstance(types, tuple) else (types,)
    if isinstance(value, bool) and bool not in types or not isinstance(value, types):
        expected = " or ".join({str: "a string", int: "an integer", float: "a number", bool: "true/false",
                                list: "a list", dict: "an object", type(None): "null"}[t] for t in types)
        raise ArtifactError(f"{file}: key {key!r} is {type(value).__name__} {str(value)[:40]!r}, expected {expected}")


def load(name: str, store=None, *, columns: list[str] | None = None) -> Dataset:
    """Read dataset ``name`` (optionally only some channels).

    Raises
    ------
    NotFoundError
        No such dataset (or no such channel in it).
    ArtifactError
        A damaged dataset: ``dataset.json`` malformed, ``data.parquet`` unreadable, missing a
        column, of the wrong type, or not what its recorded sha256 says.
    """
    path = locate(check_name(name), store)
    if path is None:
        where = ", ".join(str(p) for p in search_path(store))
        raise NotFoundError(f"no dataset {name!r} in {where}; `tmscal datasets list` shows what there is")
    meta = read_metadata(path)
    channels = [Channel(**c) for c in meta["channels"]]
    if columns is not None:
        unknown = [c for c in columns if c not in {ch.name for ch in channels}]
        if unknown:
            raise NotFoundError(f"dataset {name!r} has no channel {unknown[0]!r}; it has {', '.join(ch.name for ch in channels)}")
        keep = set(columns)
        channels = [c for c in channels if c.name in keep]
    table = _verified_table(path, meta, ["case", "t", *(c.name for c in channels)], full=columns is None)
    return Dataset(
        name=meta["name"],
        table=table,
        channels=channels,
        dt=meta.get("dt"),
        cases=meta["cases"],
        provenance=meta.get("provenance", {}),
    )


def verify(path: Path, meta: dict | None = None) -> None:
    """Check dataset directory ``path`` whole: ``dataset.json``, and ``data.parquet`` against
    its recorded sha256, columns and length. :class:`ArtifactError` naming what is wrong."""
    meta = read_metadata(path) if meta is None else meta
    _verified_table(path, meta, ["case", "t", *(c["name"] for c in meta["channels"])], full=True)


def _verified_table(path: Path, meta: dict, columns: list[str], full: bool) -> pd.DataFrame:
    file = path / "data.parquet"
    if not file.is_file():
        raise ArtifactError(f"{file}: missing; the dataset is damaged")
    if meta.get("data_sha256") is not None and _file_sha256(file) != meta["data_sha256"]:
        raise ArtifactError(_changed(file, meta, "data_sha256"))
    table = read_table(file, columns)
    if meta.get("n_samples") is not None and len(table) != meta["n_samples"]:
        raise ArtifactError(f"{file}: holds {len(table)} rows, dataset.json says n_samples = {meta['n_samples']}; the dataset is damaged")
    case = table["case"].to_numpy()
    steps = np.diff(case)
    if len(case) and (case[0] != 0 or steps.min(initial=0) < 0 or steps.max(initial=0) > 1 or case[-1] != len(meta["cases"]) - 1):
        raise ArtifactError(
            f"{file}: column 'case' must run 0, 1, ... {len(meta['cases']) - 1} in order (one per case in dataset.json); "
            f"the dataset is damaged"
        )
    if full and meta.get("data_sha256") is None and meta.get("content_sha256") is not None:
        # the hash is over the columns in the order they were written, which need not be dataset.json's
        written = [c for c in pq.ParquetFile(file).schema_arrow.names if c in table.columns]
        if table_sha256(table[written]) != meta["content_sha256"]:
            raise ArtifactError(_changed(file, meta, "content_sha256"))
    return table


def _changed(file: Path, meta: dict, key: str) -> str:
    command = (meta.get("provenance") or {}).get("command_line")
    again = f"; re-create it: {command}" if command else "; re-create it (tmscal ingest or tmscal datasets make)"
    return f"{file}: does not match the {key} recorded in dataset.json (changed or damaged after it was written){again}"


def read_table(file: Path, columns: list[str]) -> pd.DataFrame:
    """``columns`` of a dataset's ``data.parquet``, checked: ``case`` integers, the rest numbers.

    Raises
    ------
    ArtifactError
        Unreadable, a column missing, or of the wrong type.
    """
    try:
        pf = pq.ParquetFile(file)
        have = set(pf.schema_arrow.names)
        missing = [c for c in columns if c not in have]
        if missing:
            raise ArtifactError(f"{file}: has no column {missing[0]!r}, which dataset.json lists; the dataset is damaged")
        table = pf.read(columns=columns).replace_schema_metadata(None)  # pandas' own JSON in it is not needed
    except ArtifactError:
        raise
    except Exception as exc:  # ArrowException, OSError, a damaged footer's UnicodeDecodeError: all "damaged"
        raise ArtifactError(f"{file}: not a readable parquet table ({type(exc).__name__}: {exc}); the dataset is damaged") from None
    for field in table.schema:
        ok = pa.types.is_integer(field.type) if field.name == "case" else (
            pa.types.is_floating(field.type) or pa.types.is_integer(field.type))
        if not ok:
            raise ArtifactError(f"{file}: column {field.name!r} has type {field.type}, expected numbers")
    return table.to_pandas()


def list_datasets(store=None, damaged: list | None = None) -> list[tuple[Path, dict]]:
    """Every dataset in the search path as ``(directory, metadata)``, the working store first.

    A directory whose ``dataset.json`` cannot be read is left out, and appended to ``damaged``
    as ``(directory, message)`` when a list is given.
    """
    seen, out = set(), []
    for root in search_path(store):
        if not root.is_dir():
            continue
        for d in sorted(root.iterdir()):
            if d.name.startswith(".") or d.name in seen or not (d / "dataset.json").is_file():
                continue
            try:
                out.append((d, read_metadata(d)))
                seen.add(d.name)
            except ArtifactError as exc:
                if damaged is not None:
                    damaged.append((d, str(exc)))
    return out


def frame(ds_table: dict[str, object]) -> pd.DataFrame:
    """A table with ``case`` as int64 and every other column as float64, in the given order."""
    df = pd.DataFrame(ds_table)
    df["case"] = df["case"].astype("int64")
    for c in df.columns:
        if c != "case":
            df[c] = df[c].astype("float64")
    return df
