"""The dataset store: ``<store>/<name>/data.parquet`` + ``dataset.json``.

Reading looks in the working store (``--store``, ``$TMSCAL_STORE`` or ``./datasets``) first,
then in the datasets shipped at the repo root. Writing goes to the working store only, through
a temporary directory renamed into place, and never replaces a dataset without ``force``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from tmscal import __version__
from tmscal.data.atomic import atomic_dir
from tmscal.data.dataset import Channel, Dataset
from tmscal.errors import ArtifactError, ConfigError, ExistsError, NotFoundError
from tmscal.paths import shipped_datasets, store_root

SCHEMA = "tmscal.dataset"
SCHEMA_VERSION = 1
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]*$")


def check_name(name: str) -> str:
    if not _NAME.match(name or ""):
        raise ConfigError(
            f"dataset name {name!r} is not allowed: use letters, digits, '_', '-', '.', starting with a letter or digit"
        )
    return name


def search_path(store=None) -> list[Path]:
    """The stores searched for a dataset, in order."""
    paths = [store_root(store)]
    shipped = shipped_datasets()
    if shipped.resolve() not in {p.resolve() for p in paths if p.exists()}:
        paths.append(shipped)
    return paths


def locate(name: str, store=None) -> Path | None:
    """The directory of dataset ``name``, or None."""
    for root in search_path(store):
        d = root / name
        if (d / "dataset.json").is_file() and (d / "data.parquet").is_file():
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


def save(ds: Dataset, store=None, *, force: bool = False) -> Path:
    """Write ``ds`` to the working store; return its directory."""
    target = check_free(ds.name, store, force=force)
    ds.provenance.setdefault("tmscal_version", __version__)
    meta = metadata(ds)
    try:
        with atomic_dir(target, force=force) as tmp:
            table = pa.Table.from_pandas(ds.table, preserve_index=False)
            pq.write_table(table, tmp / "data.parquet", compression="zstd")
            (tmp / "dataset.json").write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n")
    except FileExistsError:
        raise ExistsError(f"dataset {ds.name!r} exists at {target}; pass --force to replace it") from None
    return target


def read_metadata(path: Path) -> dict:
    try:
        meta = json.loads((path / "dataset.json").read_text())
    except json.JSONDecodeError as exc:
        raise ArtifactError(f"{path / 'dataset.json'}: not valid JSON ({exc})") from None
    if meta.get("schema") != SCHEMA:
        raise ArtifactError(f"{path / 'dataset.json'}: schema is {meta.get('schema')!r}, expected {SCHEMA!r}")
    if int(meta.get("schema_version", 0)) > SCHEMA_VERSION:
        raise ArtifactError(
            f"{path / 'dataset.json'}: schema_version {meta['schema_version']} is newer than this tmscal "
            f"({__version__}) reads (≤ {SCHEMA_VERSION}); upgrade tmscal"
        )
    for key in ("name", "channels", "cases"):
        if key not in meta:
            raise ArtifactError(f"{path / 'dataset.json'}: missing key {key!r}")
    return meta


def load(name: str, store=None, *, columns: list[str] | None = None) -> Dataset:
    """Read dataset ``name`` (optionally only some channels)."""
    path = locate(check_name(name), store)
    if path is None:
        where = ", ".join(str(p) for p in search_path(store))
        raise NotFoundError(f"no dataset {name!r} in {where}; `tmscal datasets list` shows what there is")
    meta = read_metadata(path)
    cols = None if columns is None else ["case", "t", *columns]
    table = pq.read_table(path / "data.parquet", columns=cols).to_pandas()
    channels = [Channel(**c) for c in meta["channels"]]
    if columns is not None:
        keep = set(columns)
        channels = [c for c in channels if c.name in keep]
    return Dataset(
        name=meta["name"],
        table=table,
        channels=channels,
        dt=meta.get("dt"),
        cases=meta["cases"],
        provenance=meta.get("provenance", {}),
    )


def list_datasets(store=None) -> list[tuple[Path, dict]]:
    """Every dataset in the search path as ``(directory, metadata)``, the working store first."""
    seen, out = set(), []
    for root in search_path(store):
        if not root.is_dir():
            continue
        for d in sorted(root.iterdir()):
            if d.name in seen or not (d / "dataset.json").is_file():
                continue
            try:
                out.append((d, read_metadata(d)))
                seen.add(d.name)
            except ArtifactError:
                continue
    return out


def frame(ds_table: dict[str, object]) -> pd.DataFrame:
    """A table with ``case`` as int64 and every other column as float64, in the given order."""
    df = pd.DataFrame(ds_table)
    df["case"] = df["case"].astype("int64")
    for c in df.columns:
        if c != "case":
            df[c] = df[c].astype("float64")
    return df
