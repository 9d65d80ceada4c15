"""Progress reporting the library can use without knowing about terminals.

Library functions take ``progress: Progress | None``; the CLI passes a rich-backed one
(:func:`tmscal.cli.common.progress`), tests and other callers pass nothing.
"""

from __future__ import annotations

import contextlib
from typing import Callable, Iterator


class Progress:
    """A no-op progress sink; subclasses show it somewhere."""

    @contextlib.contextmanager
    def task(self, description: str, total: float | None = None) -> Iterator[Callable[[float], None]]:
        """A stage of work: yields ``advance(n)`` to call as units complete."""
        yield lambda n=1: None


NULL = Progress()


def of(progress: Progress | None) -> Progress:
    return NULL if progress is None else progress
