"""Property-based tests twice over: a short run in every test session, a long one under ``-m fuzz``.

``@fuzzed(strategy, ...)`` turns ``test_x(...)`` into a hypothesis test of :data:`CI_EXAMPLES`
examples and adds ``test_x_fuzz``, the same property over :data:`FUZZ_EXAMPLES` examples,
marked ``fuzz`` (skipped by default, like ``slow``: ``python -m pytest -m fuzz``). Both use
the shared database-free, derandomised-in-CI settings so a CI failure reproduces.
"""

from __future__ import annotations

import os
import sys

import pytest
from hypothesis import HealthCheck, given, settings

CI_EXAMPLES = int(os.environ.get("TMSCAL_FUZZ_CI_EXAMPLES", "25"))
FUZZ_EXAMPLES = int(os.environ.get("TMSCAL_FUZZ_EXAMPLES", "1500"))
_COMMON = dict(deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                                                    HealthCheck.function_scoped_fixture])


def fuzzed(*strategies, ci: int | None = None, **kw_strategies):
    """Decorator: the CI-sized property test, plus its ``_fuzz`` twin in the caller's module."""

    def deco(fn):
        module = sys.modules[fn.__module__]
        short = settings(max_examples=ci or CI_EXAMPLES, derandomize=True, **_COMMON)(given(*strategies, **kw_strategies)(fn))
        long = settings(max_examples=FUZZ_EXAMPLES, **_COMMON)(given(*strategies, **kw_strategies)(fn))
        long.__name__ = f"{fn.__name__}_fuzz"
        setattr(module, long.__name__, pytest.mark.fuzz(long))
        return short

    return deco
