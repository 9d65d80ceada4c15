"""Seeded train / validation / test splits: whole cases (stratified), or the time axis of one recording.

By case: cases are grouped by the values of the ``stratify`` attributes (for the BEV data,
configuration × climate); each group's cases are shuffled with the seed and dealt out by the
fractions (rounded down); the cases left over go, one by one, to the set furthest below its
share. No case is in two sets.

By time: a single recording (or each case of a few) is cut at the fractions of its duration:
the leading part to fit, then validation, then test, each a contiguous piece.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Mapping, Sequence

import numpy as np

from tmscal.errors import ConfigError

SETS = ("train", "validation", "test")


def split_cases(
    attrs: Sequence[Mapping], fractions: Sequence[float] = (0.6, 0.2, 0.2), stratify: Sequence[str] = (), seed: int = 0
) -> dict[str, list[int]]:
    """Assign case indices to train / validation / test.

    Parameters
    ----------
    attrs : sequence of mapping
        One attribute dict per case (``Dataset.cases``); a missing stratify key counts as "".
    fractions : (float, float, float)
    stratify : sequence of str
        Attributes whose combinations are split alike.
    seed : int

    Returns
    -------
    dict
        ``{"train": [...], "validation": [...], "test": [...]}``, sorted case indices.

    Raises
    ------
    ConfigError
        Fewer than three cases, or a set would be empty.
    """
    n = len(attrs)
    if n < 3:
        raise ConfigError(f"split by case needs at least 3 cases, the dataset has {n}; use split.by = \"time\"")
    groups: dict[tuple, list[int]] = defaultdict(list)
    for i, a in enumerate(attrs):
        groups[tuple(str(a.get(k, "")) for k in stratify)].append(i)
    rng = np.random.default_rng(seed)
    out: dict[str, list[int]] = {s: [] for s in SETS}
    leftovers = []
    for key in sorted(groups):
        idx = list(rng.permutation(groups[key]))
        counts = [int(np.floor(f * len(idx))) for f in fractions]
        for s, c in zip(SETS, counts):
            out[s] += [int(i) for i in idx[:c]]
            idx = idx[c:]
        leftovers += [int(i) for i in idx]
    # each remaining case goes to the set furthest below its share of the cases dealt so far
    for i in leftovers:
        dealt = sum(len(v) for v in out.values()) + 1
        deficit = [f * dealt - len(out[s]) for s, f in zip(SETS, fractions)]
        out[SETS[int(np.argmax(deficit))]].append(i)
    for s in SETS:
        if not out[s]:
            raise ConfigError(f"split by case: no case left for {s} ({n} cases, fractions {list(fractions)})")
    return {s: sorted(v) for s, v in out.items()}


def split_time(n_samples: int, fractions: Sequence[float] = (0.6, 0.2, 0.2)) -> dict[str, slice]:
    """Contiguous row slices of one recording: the leading part to fit, then validation, then test.

    Parameters
    ----------
    n_samples : int
    fractions : (float, float, float)

    Returns
    -------
    dict
        ``{"train": slice, "validation": slice, "test": slice}``; they tile ``range(n_samples)``.
    """
    a = int(round(fractions[0] * n_samples))
    b = int(round((fractions[0] + fractions[1]) * n_samples))
    if a < 3 or b - a < 3 or n_samples - b < 3:
        raise ConfigError(f"split by time: {n_samples} samples leave a set with fewer than 3 at fractions {list(fractions)}")
    return {"train": slice(0, a), "validation": slice(a, b), "test": slice(b, n_samples)}


def subset_cases(attrs: Sequence[Mapping], n: int, stratify: Sequence[str] = (), seed: int = 0) -> list[int]:
    """``n`` case indices spread over the ``stratify`` groups: each group shuffled with the seed,
    then dealt one case per group in turn until ``n`` are taken (all when ``n`` >= the cases).

    Returns
    -------
    list of int
        Sorted case indices.
    """
    if n >= len(attrs):
        return list(range(len(attrs)))
    groups: dict[tuple, list[int]] = defaultdict(list)
    for i, a in enumerate(attrs):
        groups[tuple(str(a.get(k, "")) for k in stratify)].append(i)
    rng = np.random.default_rng((seed, 1))
    queues = [list(rng.permutation(groups[k])) for k in sorted(groups)]
    out: list[int] = []
    while len(out) < n:
        for q in queues:
            if q and len(out) < n:
                out.append(int(q.pop(0)))
    return sorted(out)
