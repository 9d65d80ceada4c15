"""What every command shares: the run directory, progress bars, ``--set`` parsing glue."""

from __future__ import annotations

import contextlib
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from tmscal.progress import Progress
from tmscal.report import render_run
from tmscal.runs import Run

console = Console(stderr=True)


class RichBars(Progress):
    """Rich progress bars on stderr, one line per stage."""

    @contextlib.contextmanager
    def task(self, description, total=None):
        with RichProgress(
            TextColumn("{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            console=console,
            transient=False,
        ) as bars:
            tid = bars.add_task(description, total=total)
            yield lambda n=1: bars.advance(tid, n)


def progress(quiet: bool) -> Progress | None:
    return None if quiet else RichBars()


def finish(run: Run, status: str, message: str = "", quiet: bool = False) -> Path:
    """Finish ``run`` with the HTML report and say where it is."""
    final = run.finish(status, message, render=render_run)
    if not quiet:
        console.print(f"report: {final / 'index.html'}")
    return final
