"""ASAM MDF4 logs through asammdf: channel groups, each on its own time base.

Every channel comes back with its own timestamps (:attr:`RawSource.signals`); the ingest
pipeline aligns groups recorded at different rates on one step (``--resample``). A name that
occurs in several groups keeps its plain name in the first and becomes ``name@GROUP`` in the
others.
"""

from __future__ import annotations

import contextlib
import gc
import sys
from pathlib import Path

import numpy as np

from tmscal.data.readers import RawSource
from tmscal.errors import DataError


def read(path: Path, *, columns=None) -> RawSource:
    """Read an MDF4 log.

    Parameters
    ----------
    path : Path
    columns : list of str or None
        Channels to read; None reads every numeric channel; names the file lacks are skipped.

    Returns
    -------
    RawSource
        :attr:`~RawSource.signals` ``name -> (timestamps in s, float64 values)`` and the
        channel group of each in :attr:`~RawSource.groups`.
    """
    from asammdf import MDF

    if path.stat().st_size == 0:
        raise DataError("the file is empty", file=path)
    mdf, failure = None, None
    with _quiet_asammdf_destructors():
        try:
            mdf = MDF(path)
        except Exception as exc:  # asammdf raises MdfException and others on a damaged file
            failure = "no MDF identification block at its start" if "is not a valid MDF file" in str(exc) else str(exc)
        gc.collect()  # the half-built MDF object dies here, inside the filter
    if mdf is None:
        raise DataError(f"not a readable MDF file ({failure})", file=path)
    try:
        where = {}
        for g, group in enumerate(mdf.groups):
            master = mdf.masters_db.get(g)
            for i, ch in enumerate(group.channels):
                if i == master:
                    continue
                name = ch.name if ch.name not in where else f"{ch.name}@{g}"
                where[name] = (ch.name, g, i)
        if not where:
            raise DataError("no numeric data: the file has no channels besides time", file=path)
        wanted = list(where) if columns is None else [n for n in dict.fromkeys(columns) if n in where]
        signals, groups, units = {}, {}, {}
        for n in wanted:
            name, g, i = where[n]
            sig = mdf.get(name, group=g, index=i)
            if sig.samples.dtype.kind not in "fiub" or sig.samples.ndim != 1:
                if columns is None:
                    continue
                raise DataError(f"channel holds {sig.samples.dtype} samples; expected numbers", file=path, column=n)
            signals[n] = (np.asarray(sig.timestamps, dtype=float), np.asarray(sig.samples, dtype=float))
            groups[n] = g
            if sig.unit:
                units[n] = sig.unit
    except DataError:
        raise
    except Exception as exc:  # a damaged channel or data block found while reading it
        raise DataError(f"cannot read the MDF file's data ({type(exc).__name__}: {exc})", file=path) from None
    finally:
        with _quiet_asammdf_destructors():
            mdf.close()
    return RawSource(path=path, format="mdf4", names=list(where), signals=signals, groups=groups, units=units)


@contextlib.contextmanager
def _quiet_asammdf_destructors():
    """Within it, an exception in an asammdf object's ``__del__`` is not printed.

    A damaged file makes ``MDF(path)`` fail half-way through building its object; that
    object's ``__del__`` then fails too (on attributes it never set) and Python prints
    "Exception ignored in ... __del__" with a traceback. The file was closed by asammdf's own
    clean-up; the message is noise, so it is dropped. Any other unraisable exception is
    reported as usual.
    """
    previous = sys.unraisablehook

    def hook(unraisable):
        if getattr(unraisable.object, "__module__", "").startswith("asammdf"):
            return
        previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous
