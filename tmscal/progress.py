"""Progress reporting the library can use without knowing about terminals.

Library functions take ``progress: Progress | None`` and report through :func:`of`; the CLI
passes a rich-backed one (:func:`tmscal.cli.common.progress`), tests and other callers pass
nothing. Each ``advance()`` is also a step of :func:`tmscal.interrupt.step` (the test hook
that raises a signal at step K).
"""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator

from tmscal import interrupt


class Progress:
    """A no-op progress sink; subclasses show it somewhere."""

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Callable[[float], None]]:
        """A stage of work: yields ``advance(n)`` to call as units complete."""
        yield lambda n=1: None


NULL = Progress()


class _Stepped(Progress):
    """Wraps a sink so that each ``advance()`` counts as a step (only while the test hook is set)."""

    def __init__(self, inner: Progress):
        self.inner = inner

    @contextlib.contextmanager
    def task(self, description, total=None):
        with self.inner.task(description, total) as advance:
            def stepped(n=1):
                advance(n)
                interrupt.step(description)

            yield stepped


def of(progress: Progress | None) -> Progress:
    sink = NULL if progress is None else progress
    if interrupt.hook_active() and not isinstance(sink, _Stepped):
        return _Stepped(sink)
    return sink
