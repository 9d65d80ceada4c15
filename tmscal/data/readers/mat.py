"""MATLAB ``.mat`` logs with one vector variable per channel.

Version 4 to 7 files are read by :func:`scipy.io.loadmat`; version 7.3 files are HDF5 and
are read through h5py. A ``.mat`` file states no units: they come from the channel map.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.io

from tmscal.data.readers import RawSource
from tmscal.errors import DataError

_NUMERIC_CLASSES = {"double", "single", "logical", *(f"{s}int{b}" for s in ("", "u") for b in (8, 16, 32, 64))}


def read(path: Path, *, columns=None) -> RawSource:
    """Read a ``.mat`` log.

    Parameters
    ----------
    path : Path
    columns : list of str or None
        Variables to read; None reads every numeric vector; names the file lacks are skipped.

    Returns
    -------
    RawSource
        Each requested variable as a float64 vector, all of one length.
    """
    try:
        major, _ = scipy.io.matlab.matfile_version(str(path))
    except Exception as exc:  # scipy raises ValueError, MatReadError or struct.error on garbage
        raise DataError(f"not a MATLAB .mat file ({exc})", file=path) from None
    variables, kinds = _read_hdf5(path) if major == 2 else _read_v5(path)
    if not variables:
        found = "; ".join(f"{n} is {k}" for n, k in list(kinds.items())[:5])
        raise DataError("no numeric data: the file holds no numeric vector" + (f" ({found})" if found else ""), file=path)
    names = list(kinds)
    wanted = [n for n in names if kinds[n] == "vector"] if columns is None else [n for n in dict.fromkeys(columns) if n in kinds]
    out, length = {}, None
    for n in wanted:
        if kinds[n] != "vector":
            raise DataError(f"variable is {kinds[n]}; expected a numeric vector (one variable per channel)", file=path, column=n)
        v = variables[n]
        if length is not None and len(v) != length[1]:
            raise DataError(
                f"variable has {len(v)} samples but {length[0]!r} has {length[1]}; the channels of a .mat file "
                f"share one time base", file=path, column=n,
            )
        length = length or (n, len(v))
        out[n] = v
    return RawSource(path=path, format="mat", names=names, columns=out, first_row=1, options={"mat_version": "7.3" if major == 2 else "5"})


def _kind(a: np.ndarray, numeric: bool) -> str:
    if not numeric:
        return "not numeric"
    if a.size == 0:
        return "empty (0 samples)"
    if a.ndim == 0 or a.size == 1:
        return "a scalar"
    if sum(d > 1 for d in a.shape) > 1:
        return f"a {'x'.join(map(str, a.shape))} array"
    return "vector"


def _read_v5(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    try:
        raw = scipy.io.loadmat(str(path), squeeze_me=False, struct_as_record=True)
    except Exception as exc:
        raise DataError(f"cannot read the .mat file ({exc})", file=path) from None
    variables, kinds = {}, {}
    for name, a in raw.items():
        if name.startswith("__"):
            continue
        a = np.asarray(a)
        numeric = a.dtype.kind in "fiub" and not np.iscomplexobj(a)
        kinds[name] = _kind(a, numeric)
        if kinds[name] == "vector":
            variables[name] = a.reshape(-1).astype(float)
    return variables, kinds


def _read_hdf5(path: Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    import h5py

    variables, kinds = {}, {}
    try:
        with h5py.File(path, "r") as f:
            for name, obj in f.items():
                if name.startswith("#"):
                    continue
                cls = obj.attrs.get("MATLAB_class", b"")
                cls = cls.decode() if isinstance(cls, bytes) else str(cls)
                if not isinstance(obj, h5py.Dataset):
                    kinds[name] = f"a MATLAB {cls or 'group'}"
                    continue
                try:
                    a = obj[()]
                except (OSError, ValueError, TypeError) as exc:
                    kinds[name] = f"unreadable ({exc})"
                    continue
                kinds[name] = _kind(np.asarray(a), cls in _NUMERIC_CLASSES and np.asarray(a).dtype.kind in "fiub")
                if kinds[name] == "vector":
                    variables[name] = np.asarray(a).reshape(-1).astype(float)
    except (OSError, ValueError, KeyError, RuntimeError) as exc:
        raise DataError(f"cannot read the MATLAB 7.3 (HDF5) file ({exc})", file=path) from None
    return variables, kinds
