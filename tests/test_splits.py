"""Seeded train / validation / test splits: whole cases stratified by configuration × climate, or
the time axis of one recording (:mod:`tmscal.identify.splits`)."""

from collections import Counter
from itertools import product

import pytest

from tmscal.errors import ConfigError
from tmscal.identify.splits import SETS, split_cases, split_time

CONFIGURATIONS = ("radiator", "chiller", "warmup", "heat_pumping")
CLIMATES = ("hot", "cold")
FRACTIONS = (0.6, 0.2, 0.2)
STRATIFY = ("configuration", "climate")


@pytest.fixture(scope="module")
def attrs():
    """48 cases: 4 configurations × 2 climates × 6 cases, interleaved as the BEV dataset is."""
    cells = list(product(CONFIGURATIONS, CLIMATES))
    return [{"label": f"case{i:03d}", "configuration": cells[i % 8][0], "climate": cells[i % 8][1]} for i in range(48)]


def group(a):
    return a["configuration"], a["climate"]


def test_sets_are_disjoint_and_cover_every_case(attrs):
    split = split_cases(attrs, FRACTIONS, STRATIFY, seed=0)
    assert list(split) == list(SETS)
    seen = [i for s in SETS for i in split[s]]
    assert len(seen) == len(set(seen)) == 48
    assert sorted(seen) == list(range(48))
    assert all(split[s] == sorted(split[s]) for s in SETS)


def test_every_configuration_climate_group_is_in_every_set(attrs):
    split = split_cases(attrs, FRACTIONS, STRATIFY, seed=0)
    for s in SETS:
        counts = Counter(group(attrs[i]) for i in split[s])
        assert set(counts) == set(product(CONFIGURATIONS, CLIMATES)), s


def test_each_group_is_split_60_20_20_within_one_case(attrs):
    # 6 cases a group: 3.6 / 1.2 / 1.2, so each set's share of a group is within one case of that
    split = split_cases(attrs, FRACTIONS, STRATIFY, seed=0)
    for g in product(CONFIGURATIONS, CLIMATES):
        for s, f in zip(SETS, FRACTIONS):
            n = sum(group(attrs[i]) == g for i in split[s])
            assert abs(n - 6 * f) < 1, (g, s, n)


def test_set_sizes_are_60_20_20_within_rounding(attrs):
    for seed in range(3):
        split = split_cases(attrs, FRACTIONS, STRATIFY, seed=seed)
        sizes = [len(split[s]) for s in SETS]
        assert sum(sizes) == 48
        for n, f in zip(sizes, FRACTIONS):
            assert abs(n - 48 * f) < 1, sizes


def test_the_seed_decides_the_split(attrs):
    a = split_cases(attrs, FRACTIONS, STRATIFY, seed=7)
    assert split_cases(attrs, FRACTIONS, STRATIFY, seed=7) == a
    others = [split_cases(attrs, FRACTIONS, STRATIFY, seed=s) for s in (8, 9, 10)]
    assert all(o["test"] != a["test"] for o in others)
    assert all(o["train"] != a["train"] for o in others)


def test_missing_stratify_attribute_counts_as_one_group():
    split = split_cases([{"label": f"c{i}"} for i in range(10)], FRACTIONS, STRATIFY, seed=0)
    assert [len(split[s]) for s in SETS] == [6, 2, 2]


def test_too_few_cases_are_refused():
    with pytest.raises(ConfigError, match=r"at least 3 cases, the dataset has 2; use split.by = \"time\""):
        split_cases([{}, {}], FRACTIONS, (), seed=0)
    with pytest.raises(ConfigError, match=r"no case left for validation \(3 cases"):
        split_cases([{}, {}, {}], (0.98, 0.01, 0.01), (), seed=0)


@pytest.mark.parametrize("n,fractions", [(1000, (0.6, 0.2, 0.2)), (801, (0.5, 0.2, 0.3)), (5001, (0.7, 0.1, 0.2)), (10, (0.3, 0.3, 0.4))])
def test_split_time_tiles_the_recording_at_the_fractions(n, fractions):
    parts = split_time(n, fractions)
    assert list(parts) == list(SETS)
    assert parts["train"].start == 0 and parts["test"].stop == n
    assert parts["train"].stop == parts["validation"].start and parts["validation"].stop == parts["test"].start
    for s, f in zip(SETS, fractions):
        size = parts[s].stop - parts[s].start
        assert abs(size - f * n) <= 1, (s, size, f * n)
    if n == 1000:
        assert [parts[s].stop - parts[s].start for s in SETS] == [600, 200, 200]


def test_split_time_refuses_a_set_of_fewer_than_three_samples():
    with pytest.raises(ConfigError, match=r"10 samples leave a set with fewer than 3"):
        split_time(10, (0.8, 0.1, 0.1))
