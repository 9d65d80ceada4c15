"""Ingest: log files -> a validated :class:`~tmscal.data.dataset.Dataset` in the store.

The pipeline, per source file: read (:mod:`tmscal.data.readers`) -> map columns to channels
(:mod:`tmscal.data.channelmap`) -> convert to canonical units -> validate (timestamps that go
backwards or repeat; NaN gaps longer than ``max_gap`` samples are errors, shorter ones are
interpolated and counted) -> split cases (one per file, or by a case column) -> align
channels recorded at different rates on one step (``resample``). Then the cases of all files
are stacked into one table and :func:`ingest_to_store` saves it. Sources are only read;
nothing is written unless every step succeeded.

All array work is vectorised over the whole file (all its cases at once): a thesis-scale log
of 700 cases is handled with a few numpy calls per channel, not a loop over cases.
"""

from __future__ import annotations

import hashlib
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

from tmscal import __version__
from tmscal.data import channelmap as cm
from tmscal.data import store as _store
from tmscal.data import resample as R
from tmscal.data import units as U
from tmscal.data.dataset import Channel, Dataset
from tmscal.data.gaps import fill_gaps
from tmscal.data.readers import RawSource, read_source
from tmscal.errors import ConfigError, DataError, UnitError
from tmscal.progress import Progress, of

DEFAULT_MAX_GAP = 5
TIME_NAMES = ("t", "time", "timestamp", "datetime")


# -- one file's samples -------------------------------------------------------------------


@dataclass
class _Stream:
    """Channels of one file sharing one time base, all cases of the file at once.

    ``t`` (s) and ``case`` (0-based within the file) have one entry per sample; the file's
    cases are contiguous and in order. ``row_of`` maps a sample (before ``perm`` sorted the
    cases together) to its line in the file.
    """

    t: np.ndarray
    case: np.ndarray
    values: dict[str, np.ndarray]
    row_of: Callable[[int], int]
    perm: np.ndarray | None = None
    where: str = ""

    def row(self, i: int) -> int:
        return self.row_of(int(i if self.perm is None else self.perm[i]))

    def case_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """First and one-past-last sample of each case, shape (n_cases,) each."""
        cuts = np.flatnonzero(self.case[1:] != self.case[:-1]) + 1
        return np.r_[0, cuts], np.r_[cuts, len(self.case)]


@dataclass
class _Block:
    """One file after mapping, validation and alignment: its cases on the dataset's columns."""

    case: np.ndarray
    t: np.ndarray
    values: dict[str, np.ndarray]
    labels: list[str]
    source: dict
    gaps: dict[str, list[int]] = field(default_factory=dict)
    resampling: dict = field(default_factory=dict)
    source_units: dict[str, str] = field(default_factory=dict)


# -- the pipeline -------------------------------------------------------------------------


def ingest(
    sources,
    *,
    name: str,
    channel_map=None,
    case_column: str | None = None,
    resample: str | float | None = None,
    max_gap: int = DEFAULT_MAX_GAP,
    sep: str | None = None,
    decimal: str | None = None,
    command_line: str | None = None,
    progress: Progress | None = None,
) -> Dataset:
    """Read, map, convert, validate, split and align log files into one dataset.

    Parameters
    ----------
    sources : list of path-like
        Log files (.csv/.txt/.tsv, .parquet, .mat, .mf4/.mdf, .dat). Each file is one case,
        unless ``case_column`` (or a channel of role ``case``) splits it.
    name : str
        The dataset's name.
    channel_map : ChannelMap, path-like or None
        None maps every column to a channel of role ``output``, in the unit the file states,
        with the time in a column named ``t``, ``time``, ``timestamp`` or ``datetime``.
    case_column : str or None
        The source column whose value names each sample's case.
    resample : str, float or None
        A step (``"1s"``) on which to align all channels: upsampling interpolates linearly
        (``hold`` channels take the previous value); downsampling averages each bin
        ``[t - step/2, t + step/2)``.
    max_gap : int
        The longest run of missing samples that is interpolated; a longer one is an error.
    sep, decimal : str or None
        CSV separator and decimal mark; None detects them.
    command_line : str or None
        Recorded in the provenance.
    progress : Progress or None

    Returns
    -------
    Dataset
        ``table`` columns ``case``, ``t`` (s from each case's start), then one float64 column
        per channel in canonical units; ``cases`` with label, source, samples, duration and
        the channel map's attributes; ``provenance`` with the sources' sha256.

    Raises
    ------
    DataError, UnitError
        A bad file, naming file, column and row. Nothing is written.
    ConfigError
        A bad channel map or option.
    """
    _store.check_name(name)
    sources = [Path(s) for s in sources]
    if not sources:
        raise ConfigError("no source files given")
    if max_gap < 0:
        raise ConfigError(f"--max-gap {max_gap} must be 0 or more")
    step = None if resample is None else R.parse_step(resample)
    cmap = cm.load(channel_map) if isinstance(channel_map, (str, Path)) else channel_map
    case_column = case_column or (cmap.source_of(cmap.with_role("case")) if cmap and cmap.with_role("case") else None)

    blocks: list[_Block] = []
    with of(progress).task("reading sources", total=len(sources)) as advance:
        for path in sources:
            raw = _read(path, cmap, case_column, sep, decimal)
            if cmap is None:
                cmap = _auto_map(raw, case_column)
            blocks.append(_block(raw, cmap, case_column, step, max_gap, multi_file=len(sources) > 1))
            advance(1)
    jitter = None if step is not None else _jitter(blocks)
    if jitter is not None:  # read again, resampled (the first pass consumed the raw columns)
        step, reason = jitter
        blocks = [_block(_read(path, cmap, case_column, sep, decimal), cmap, case_column, step, max_gap,
                         multi_file=len(sources) > 1) for path in sources]
    ds = _assemble(name, blocks, cmap, step, max_gap, case_column, command_line)
    if jitter is not None:
        ds.provenance["resampling"]["reason"] = reason
    return ds


JITTER_TOLERANCE = 0.05
"""A time base whose steps all lie within this fraction of their median is *jittered* (a logger
that samples at about a fixed rate) and is resampled on the median step, rounded to three
significant digits, with a note; a more irregular one is kept as it is."""


def _jitter(blocks: list[_Block]) -> tuple[float, str] | None:
    """The step to resample a jittered recording on, and the note saying so (None: uniform or irregular)."""
    steps = [np.diff(b.t)[b.case[1:] == b.case[:-1]] for b in blocks]
    d = np.concatenate(steps) if steps else np.array([])
    if not d.size or all(_uniform_step(b.case, b.t) is not None for b in blocks):
        return None
    med = float(np.median(d))
    if not med > 0 or np.max(np.abs(d - med)) > JITTER_TOLERANCE * med:
        return None
    step = float(f"{med:.3g}")
    return step, (f"the time steps vary from {d.min():.6g} to {d.max():.6g} s (jitter of at most {JITTER_TOLERANCE:.0%} "
                  f"around {med:.6g} s): resampled on a {step:g} s step; pass --resample STEP to choose the step")


def ingest_to_store(sources, *, name: str, store=None, force: bool = False, **options) -> tuple[Dataset, Path]:
    """:func:`ingest`, then save to the store; refuses up front to replace a dataset without
    ``force``, or one another process is writing (:func:`tmscal.data.store.writing`).

    Returns
    -------
    dataset : Dataset
    directory : Path
        Where it was saved.
    """
    with _store.writing(name, store, force=force) as writer:
        ds = ingest(sources, name=name, **options)
        writer.stage(ds)
        return ds, writer.commit()


def sources_match(name: str, sources, channel_map=None, store=None) -> bool:
    """Whether dataset ``name`` exists and was ingested from files with these sha256.

    When ``channel_map`` is given, the stored channel map's sha256 must match it too.
    """
    path = _store.locate(name, store)
    if path is None:
        return False
    prov = _store.read_metadata(path).get("provenance", {})
    stored = [s.get("sha256") for s in prov.get("sources", [])]
    if stored != [file_sha256(Path(s)) for s in sources]:
        return False
    if channel_map is None:
        return True
    return (prov.get("channel_map") or {}).get("sha256") == file_sha256(Path(channel_map))


def file_sha256(path: Path) -> str:
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def command_line_of(args: list[str]) -> str:
    return shlex.join(["tmscal", *args])


# -- reading and mapping -----------------------------------------------------------------


def _is_time_name(name: str) -> bool:
    """``t``, or ``time``, ``timestamp``, ``datetime`` in any case (``T`` is a temperature)."""
    return name == "t" or (name.lower() in TIME_NAMES and name.lower() != "t")


def _text_candidates(cmap, case_column) -> set[str]:
    if cmap is None:
        names = {"t"} | {v for n in TIME_NAMES[1:] for v in (n, n.capitalize(), n.upper())}
    else:
        time = cmap.with_role("time")
        names = {cmap.source_of(time)} if time else set()
    return names | ({case_column} if case_column else set())


def _read(path: Path, cmap, case_column, sep, decimal) -> RawSource:
    wanted = None
    if cmap is not None:
        wanted = [cmap.source_of(n) for n in cmap.channels] + ([case_column] if case_column else [])
    raw = read_source(
        path, columns=wanted, text_columns=_text_candidates(cmap, case_column), sep=sep, decimal=decimal,
        dat_columns=cmap.source.columns if cmap else None,
    )
    if wanted is not None:
        have = set(raw.names)
        time = cmap.with_role("time")
        if raw.signals and time:  # MDF4 channels carry their own time base
            have.add(cmap.source_of(time))
        for n in wanted:
            if n not in have:
                channel = next((c for c in cmap.channels if cmap.source_of(c) == n), None)
                what = f"channel {channel!r}" if channel else "the case column"
                raise DataError(
                    f"{what} maps to this column, but the file has no such column; it has {', '.join(raw.names)}",
                    file=path, column=n,
                )
    return raw


def _auto_map(raw: RawSource, case_column) -> cm.ChannelMap:
    """Every column a channel of role ``output`` in the unit the file states (of the columns the
    reader could read: a .mat file's empty or 2-D variables are not channels)."""
    readable = [n for n in raw.names if n in raw.columns or n in raw.signals]
    time = None if raw.signals else next((n for n in readable if _is_time_name(n)), None)
    channels = {}
    if time:
        channels[time] = {"role": "time", "source": time}
    for n in readable:
        if n in (time, case_column):
            continue
        if n in ("case", "t"):
            raise ConfigError(f"{raw.path}: column {n!r} is a reserved name; map it to another with --channels")
        channels[n] = {"role": "output", "source": n}
    if not raw.signals and time is None:
        raise ConfigError(
            f"{raw.path}: no time column (none is named {', '.join(TIME_NAMES)}); name one with role = \"time\" "
            f"in a channel map (--channels), or give [source] dt there"
        )
    return cm.from_dict({"channels": channels})


def _source_unit(spec: cm.ChannelSpec, raw: RawSource, column: str) -> str | None:
    return spec.source_unit or raw.units.get(column) or spec.unit


def _convert(raw: RawSource, cmap: cm.ChannelMap, name: str, values: np.ndarray) -> tuple[np.ndarray, str]:
    """``values`` of channel ``name`` in its canonical unit, and the unit they were recorded in."""
    spec, column = cmap.channels[name], cmap.source_of(name)
    src = _source_unit(spec, raw, column)
    if src is None:
        raise UnitError(
            f"no unit: neither the file nor the channel map states one; give it as `{column} [unit]`, in a unit "
            f"row or as unit = \"...\" in the channel map; allowed units are {U.allowed_units()}",
            file=raw.path, column=column,
        )
    try:
        U.lookup(src)
        if spec.unit is not None:
            U.check_same_quantity(src, spec.unit)
    except UnitError as exc:
        raise UnitError(f"channel {name!r}: {exc}", file=raw.path, column=column) from None
    if spec.difference and U.quantity_of(src) != "temperature":
        raise UnitError(f"channel {name!r}: difference = true, but {src!r} is not a temperature unit", file=raw.path, column=column)
    converted, _ = U.to_canonical(values, src, difference=spec.difference)
    return converted, src


def _numeric(raw: RawSource, column: str, values: np.ndarray) -> np.ndarray:
    if values.dtype.kind == "f":
        return values
    if values.dtype.kind in "iub":
        return values.astype(float)
    text = pd.to_numeric(pd.Series(values, dtype="object"), errors="coerce").isna().to_numpy() & pd.notna(values)
    i = int(np.argmax(text)) if text.any() else 0
    raise DataError(f"expected a number, found {values[i]!r}", file=raw.path, column=column, row=raw.row(i))


def _time_seconds(raw: RawSource, column: str, values: np.ndarray, spec: cm.ChannelSpec) -> np.ndarray:
    """The time column in s: numbers in the stated time unit, or ISO 8601 timestamps as s from the first."""
    if values.dtype.kind in "fiub":
        unit = spec.source_unit or raw.units.get(column) or spec.unit or "s"
        try:
            quantity = U.quantity_of(unit)
        except UnitError as exc:
            raise UnitError(str(exc), file=raw.path, column=column) from None
        if quantity != "time":
            raise UnitError(f"the time column's unit {unit!r} is not a time unit (s, min, h)", file=raw.path, column=column)
        return U.to_canonical(values, unit)[0]
    if values.dtype.kind == "M":
        stamps = pd.DatetimeIndex(values)
    else:
        text = pd.Series(values, dtype="string").str.strip()
        stamps = pd.to_datetime(text, format="ISO8601", utc=True, errors="coerce")
        bad = np.flatnonzero(stamps.isna().to_numpy() & text.notna().to_numpy())
        if bad.size:
            i = int(bad[0])
            raise DataError(
                f"expected a time in s or an ISO 8601 timestamp, found {values[i]!r}", file=raw.path, column=column,
                row=raw.row(i),
            )
        stamps = pd.DatetimeIndex(stamps)
    missing = np.flatnonzero(stamps.isna())
    if missing.size:
        raise DataError("missing timestamp", file=raw.path, column=column, row=raw.row(missing[0]))
    ns = stamps.as_unit("ns").asi8
    return (ns - ns[0]) * 1e-9


def _case_codes(raw: RawSource, column: str, values: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Per sample the case index (in order of first appearance) and each case's label."""
    missing = pd.isna(values)
    if missing.any():
        raise DataError("missing case label", file=raw.path, column=column, row=raw.row(np.argmax(missing)))
    codes, uniques = pd.factorize(values, sort=False)
    labels = [
        str(int(u)) if isinstance(u, (float, np.floating)) and float(u).is_integer() else str(u) for u in uniques
    ]
    return codes.astype(np.int64), labels


def _streams(raw: RawSource, cmap: cm.ChannelMap, case_column: str | None) -> tuple[list[_Stream], list[str]]:
    """The file's samples on their time base(s), numeric and in canonical units."""
    names = cmap.signal_names()
    if raw.signals:
        if case_column:
            raise ConfigError(f"{raw.path}: a case column cannot split an MDF4 file; give one file per case")
        by_group: dict[int, list[str]] = {}
        for n in names:
            by_group.setdefault(raw.groups[cmap.source_of(n)], []).append(n)
        out = []
        for g, members in by_group.items():
            t = raw.signals[cmap.source_of(members[0])][0]
            for n in members[1:]:
                if not np.array_equal(raw.signals[cmap.source_of(n)][0], t):
                    raise DataError("channels of one group have different timestamps", file=raw.path, column=cmap.source_of(n))
            values = {n: raw.signals[cmap.source_of(n)][1] for n in members}
            if not len(t):
                raise DataError(f"channel group {g} holds no samples", file=raw.path, column=cmap.source_of(members[0]))
            out.append(_Stream(t=t, case=np.zeros(len(t), np.int64), values=values, row_of=lambda i: i + 1,
                               where=f"group {g}"))
        return out, [raw.path.stem]

    cols = raw.columns
    n_rows = raw.n_rows
    if case_column and case_column not in cols:
        raise DataError(f"--case-column {case_column!r}: the file has no such column; it has {', '.join(raw.names)}",
                        file=raw.path, column=case_column)
    if n_rows == 0:
        raise DataError("the file holds no samples", file=raw.path)
    if case_column:
        case, labels = _case_codes(raw, case_column, cols.pop(case_column))
    else:
        case, labels = np.zeros(n_rows, np.int64), [raw.path.stem]
    time = cmap.with_role("time")
    if time:
        t = _time_seconds(raw, cmap.source_of(time), cols.pop(cmap.source_of(time)), cmap.channels[time])
    elif cmap.source.dt:
        t = None
    else:
        raise ConfigError(
            f"{cmap.path or 'channel map'}: no channel has role \"time\"; map the time column, or give the "
            f"sampling step as [source] dt"
        )
    values = {n: _numeric(raw, cmap.source_of(n), cols[cmap.source_of(n)]) for n in names}
    cols.clear()  # the streams own the arrays now: each conversion below frees the array it replaces
    perm = None
    if case.size and (np.diff(case) < 0).any():  # a case's rows are not contiguous: sort them together
        perm = np.argsort(case, kind="stable")
        case = case[perm]
        t = None if t is None else t[perm]
        values = {n: v[perm] for n, v in values.items()}
    if t is None:
        starts = np.r_[0, np.flatnonzero(np.diff(case)) + 1]
        index = np.arange(n_rows) - np.repeat(starts, np.diff(np.r_[starts, n_rows]))
        t = index * cmap.source.dt
    return [_Stream(t=t, case=case, values=values, row_of=raw.row, perm=perm)], labels


# -- validation ---------------------------------------------------------------------------


def _check_time(raw: RawSource, column: str, s: _Stream) -> None:
    """Timestamps are present and strictly increasing within each case."""
    missing = np.flatnonzero(np.isnan(s.t))
    if missing.size:
        raise DataError("missing time value", file=raw.path, column=column, row=s.row(missing[0]))
    huge = np.flatnonzero(~(np.abs(s.t) <= MAX_ABS))
    if huge.size:
        raise DataError(f"time {float(s.t[huge[0]])!r} s is {_too_large}", file=raw.path, column=column, row=s.row(huge[0]))
    d = np.diff(s.t)
    bad = np.flatnonzero((d <= 0) & (s.case[1:] == s.case[:-1]))
    if bad.size:
        i = int(bad[0])
        what = (
            f"time repeats: {s.t[i + 1]:g} s again, as in row {s.row(i)}" if d[i] == 0
            else f"time goes backwards: {s.t[i + 1]:g} s after {s.t[i]:g} s in row {s.row(i)}"
        )
        raise DataError(f"{what}; timestamps must increase", file=raw.path, column=column, row=s.row(i + 1))


MAX_ABS = 1e150
"""The largest magnitude a sample may have (in its canonical unit): tmscal squares and sums
samples (errors, Gram matrices), which must stay finite in 64-bit floats."""
_too_large = f"not finite or larger than {MAX_ABS:g} in magnitude; a sample must be a finite number (leave the cell empty if it is missing)"


def _check_finite(raw: RawSource, cmap: cm.ChannelMap, name: str, s: _Stream) -> None:
    """No infinite or absurdly large value in channel ``name`` (NaN is a gap, filled or refused later)."""
    v = s.values[name]
    bad = np.flatnonzero(np.abs(v) > MAX_ABS)  # NaN compares False: gaps are not flagged here
    if bad.size:
        raise DataError(f"value {float(v[bad[0]])!r} is {_too_large}", file=raw.path, column=cmap.source_of(name),
                        row=s.row(bad[0]))


def _fill(raw: RawSource, cmap: cm.ChannelMap, s: _Stream, max_gap: int, gaps: dict) -> None:
    for name, v in s.values.items():
        filled, n_gaps, n_samples, too_long = fill_gaps(
            s.t, s.case, v, max_gap=max_gap, hold=cmap.interpolation_of(name) == "hold"
        )
        if too_long is not None:
            a, length = too_long
            reason = (
                f"a gap of {length} missing samples (rows {s.row(a)} to {s.row(a + length - 1)}) is longer than "
                f"--max-gap {max_gap}" if length > max_gap else "the channel has no value in this case to fill the gap from"
            )
            raise DataError(reason, file=raw.path, column=cmap.source_of(name), row=s.row(a))
        if n_gaps:
            s.values[name] = filled
            g = gaps.setdefault(name, [0, 0])
            g[0] += n_gaps
            g[1] += n_samples


# -- alignment ----------------------------------------------------------------------------


def _median_step(s: _Stream) -> float:
    d = np.diff(s.t)[s.case[1:] == s.case[:-1]]
    return float(np.median(d)) if d.size else np.inf


MAX_RESAMPLED_FACTOR = 100
"""Resampling may make at most this many times the recorded samples (or a million)."""


def _resample(streams: list[_Stream], cmap: cm.ChannelMap, step: float, path: Path):
    """All streams on one grid per case, spanning the time every stream covers.

    Returns the grid's case and t (from the grid's start), the values, and per channel the
    method used and the step it was recorded at.
    """
    bounds = [s.case_bounds() for s in streams]
    firsts = np.array([s.t[a] for s, (a, _) in zip(streams, bounds)])
    lasts = np.array([s.t[b - 1] for s, (_, b) in zip(streams, bounds)])
    start, end = firsts.max(axis=0), lasts.min(axis=0)
    if (end < start).any():
        raise DataError(
            f"the channel groups' recordings do not overlap in time in case {int(np.argmax(end < start))}", file=path
        )
    n_grid = int(np.sum(np.floor((end - start) / step + 1e-9) + 1))
    n_source = max(len(s.t) for s in streams)
    if n_grid > max(MAX_RESAMPLED_FACTOR * n_source, 1_000_000):
        raise ConfigError(
            f"{path}: --resample {step:g} s would make {n_grid} samples from {n_source}; choose a step nearer the "
            f"recording's own ({_median_step(streams[0]):g} s)"
        )
    g_case, t = R.grid(start, end, step)
    # one key for all cases: each case shifted past the previous one's end, so one
    # vectorised call per channel resamples every case
    origin = firsts.min(axis=0)
    span = float((lasts.max(axis=0) - origin).max()) + 4 * step + 1.0
    at = g_case * span + (start - origin)[g_case] + t
    values, done = {}, {}
    for s in streams:
        key = s.case * span + (s.t - origin[s.case])
        source_step = _median_step(s)
        for name, v in s.values.items():
            method = R.method_for(step, source_step, cmap.interpolation_of(name))
            values[name] = R.resample(key, v, at, step, method)
            done[name] = {"method": method, "from_step": source_step}
    return g_case, t, values, done


def _align_exact(streams: list[_Stream], path: Path):
    """Streams that share their timestamps, merged; t from each case's start."""
    first = streams[0]
    for s in streams[1:]:
        if not np.array_equal(s.t, first.t):
            raise DataError(
                f"channels are recorded at different times ({first.where}: {len(first.t)} samples every "
                f"{_median_step(first):g} s; {s.where}: {len(s.t)} samples every {_median_step(s):g} s); "
                f"pass --resample STEP to align them on one step",
                file=path,
            )
    a, b = first.case_bounds()
    t = first.t - np.repeat(first.t[a], b - a)
    return first.case, t, {n: v for s in streams for n, v in s.values.items()}


def _check_dt(raw: RawSource, cmap: cm.ChannelMap, s: _Stream) -> None:
    """A time column agrees with the sampling step the channel map states."""
    detected = _uniform_step(s.case, s.t)
    if detected is None or not np.isclose(detected, cmap.source.dt, rtol=1e-6):
        raise DataError(
            f"the time column steps by {'varying amounts' if detected is None else f'{detected:g} s'}, but "
            f"the channel map says dt = {cmap.source.dt:g}", file=raw.path, column=cmap.source_of(cmap.with_role("time")),
        )


def _block(raw: RawSource, cmap: cm.ChannelMap, case_column, step, max_gap, *, multi_file: bool) -> _Block:
    streams, labels = _streams(raw, cmap, case_column)
    time = cmap.with_role("time")
    gaps: dict[str, list[int]] = {}
    source_units = {}
    for s in streams:
        _check_time(raw, cmap.source_of(time) if time else "t", s)
        if cmap.source.dt and time:
            _check_dt(raw, cmap, s)
        for name in list(s.values):
            s.values[name], source_units[name] = _convert(raw, cmap, name, s.values[name])
            _check_finite(raw, cmap, name, s)
        _fill(raw, cmap, s, max_gap, gaps)
    if step is None:
        case, t, values = _align_exact(streams, raw.path)
        resampling = {}
    else:
        case, t, values, resampling = _resample(streams, cmap, step, raw.path)
    if multi_file and case_column:
        labels = [f"{raw.path.stem}:{label}" for label in labels]
    source = {
        "file": raw.path.name,
        "path": str(raw.path.resolve()),
        "sha256": file_sha256(raw.path),
        "bytes": raw.path.stat().st_size,
        "format": raw.format,
        **raw.options,
    }
    return _Block(case=case, t=t, values=values, labels=labels, source=source, gaps=gaps, resampling=resampling,
                  source_units=source_units)


def _uniform_step(case: np.ndarray, t: np.ndarray) -> float | None:
    d = np.diff(t)[case[1:] == case[:-1]]
    if not d.size:
        return None
    med = float(np.median(d))
    if d.max() - d.min() > 1e-6 * med:
        return None
    return float(f"{med:.12g}")


# -- the dataset --------------------------------------------------------------------------


def _assemble(name, blocks: list[_Block], cmap: cm.ChannelMap, step, max_gap, case_column, command_line) -> Dataset:
    names = cmap.signal_names()
    offsets = np.cumsum([0] + [len(b.labels) for b in blocks])
    if len(blocks) == 1:
        b = blocks[0]
        columns = {"case": b.case, "t": b.t, **{n: b.values[n] for n in names}}
    else:
        columns = {
            "case": np.concatenate([b.case + off for b, off in zip(blocks, offsets)]),
            "t": np.concatenate([b.t for b in blocks]),
        }
        for n in names:
            columns[n] = np.concatenate([b.values.pop(n) for b in blocks])
    table = pd.DataFrame(columns, copy=False)
    case, t = columns["case"], columns["t"]

    channels = []
    for n in names:
        spec = cmap.channels[n]
        recorded = list(dict.fromkeys(b.source_units[n] for b in blocks))
        unit = U.CANONICAL[U.quantity_of(recorded[0])]
        channels.append(Channel(
            name=n, unit=unit, role=spec.role, source=cmap.source_of(n), source_unit=", ".join(recorded),
            difference=spec.difference, interpolation=cmap.interpolation_of(n),
        ))

    _check_case_keys(cmap, blocks)
    cuts = np.flatnonzero(case[1:] != case[:-1]) + 1
    starts, stops = np.r_[0, cuts], np.r_[cuts, len(case)]
    cases = []
    for b, off in zip(blocks, offsets):
        for i, label in enumerate(b.labels):
            c = off + i
            attrs = _attributes(cmap, b.source["file"], label)
            cases.append({
                "label": label, "source": b.source["file"], "samples": int(stops[c] - starts[c]),
                "duration_s": float(t[stops[c] - 1] - t[starts[c]]), **attrs,
            })

    gaps = {}
    for b in blocks:
        for n, (g, s) in b.gaps.items():
            prev = gaps.setdefault(n, {"gaps": 0, "samples": 0})
            prev["gaps"] += g
            prev["samples"] += s
    provenance = {
        "tmscal_version": __version__,
        "command_line": command_line,
        "sources": [dict(b.source, cases=list(range(off, off + len(b.labels)))) for b, off in zip(blocks, offsets)],
        "channel_map": None if cmap.path is None else {
            "file": Path(cmap.path).name, "path": str(Path(cmap.path).resolve()), "sha256": file_sha256(Path(cmap.path)),
        },
        "case_column": case_column,
        "max_gap": max_gap,
        "gaps_filled": gaps,
        "resampling": None if step is None else {
            "step": step, "sources": {b.source["file"]: b.resampling for b in blocks},
        },
    }
    dt = step if step is not None else _uniform_step(case, t)
    return Dataset(name=name, table=table, channels=channels, dt=dt, cases=cases, provenance=provenance)


def _attributes(cmap: cm.ChannelMap, file: str, label: str) -> dict:
    for key in (file, Path(file).stem, label):
        if key in cmap.cases:
            return dict(cmap.cases[key])
    return {}


def _check_case_keys(cmap: cm.ChannelMap, blocks: list[_Block]) -> None:
    known = {k for b in blocks for k in (b.source["file"], Path(b.source["file"]).stem, *b.labels)}
    unknown = [k for k in cmap.cases if k not in known]
    if unknown:
        raise ConfigError(
            f"{cmap.path or 'channel map'}: [cases] names {', '.join(map(repr, unknown))}, which is no source file "
            f"(name or stem) and no case label"
        )
