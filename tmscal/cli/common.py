"""What every command shares: the run directory, progress bars, ``--set`` parsing glue."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress as RichProgress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from tmscal.errors import TmscalError
from tmscal.progress import Progress
from tmscal.report import render_run
from tmscal.runs import Run
from tmscal.text import printable

console = Console(stderr=True)


def safe(text) -> str:
    """A user's string (a name, a path, a message) for rich: markup escaped, control characters shown."""
    return escape(printable(text))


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
            tid = bars.add_task(safe(description), total=total)  # "[radiator]" is not rich markup
            yield lambda n=1: bars.advance(tid, n)


def progress(quiet: bool) -> Progress | None:
    return None if quiet else RichBars()


def finish(run: Run, status: str, message: str = "", quiet: bool = False) -> Path:
    """Finish ``run`` with the HTML report and say where it is (also with ``--quiet``, which
    silences the progress bars and chatter; a run that ends in an error leaves its one error line
    alone then)."""
    final = run.finish(status, message, render=render_run)
    say_report(final, quiet, status)
    return final


def say_report(final: Path, quiet: bool, status: str = "ok") -> None:
    if not quiet or status != "error":
        console.print(f"report: {safe(final / 'index.html')}")


def finish_with_dataset(run: Run, writer, status: str = "ok", message: str = "", quiet: bool = False) -> Path:
    """Finish a run that makes a dataset: the run's report first (still under its temporary
    name), then the dataset is committed, then the run. Inside :func:`recording` and
    :func:`tmscal.data.store.writing`, a failure or signal at any point leaves neither (the
    writer undoes its commit), so a user never finds a dataset without its report or a
    report of a dataset that is not there.

    The caller says where the report is (:func:`say_report`) once the writer's block has exited:
    a signal up to then still undoes both, so no path is printed for a run that is rolled back.

    Returns
    -------
    Path
        The final run directory.
    """
    run.prepare(status, message, render=render_run)
    writer.commit()
    return run.commit()


@contextlib.contextmanager
def recording(run: Run, quiet: bool = False, *, record_errors: bool = True):
    """Within it, a :class:`~tmscal.errors.TmscalError` still writes ``run`` (status ``error``)
    before it propagates to the CLI's error mapping (unless ``record_errors`` is False: then,
    as for any other exception or a signal, the run is abandoned and nothing is left)."""
    try:
        yield run
    except TmscalError as exc:
        if not record_errors or run.tmp_dir is None or not run.tmp_dir.name.endswith(".tmp"):
            run.abandon()
            raise
        try:
            finish(run, "error", str(exc), quiet)
        except Exception:  # the error report itself failed: leave nothing rather than half
            run.abandon()
        raise
    except BaseException:
        run.abandon()
        raise


BLAS_THREADS_ENV = "TMSCAL_BLAS_THREADS"


def blas_threads():
    """BLAS on one thread per process while a recipe runs (``$TMSCAL_BLAS_THREADS`` to change it).

    The solves are many small and tall-skinny ones (segment Jacobians, Gram matrices): with
    OpenBLAS's threads on a 2-core machine that also runs other work, an SVD of a 9000 × 44
    Jacobian took 1.17 s instead of 0.046 s on one thread, and ``--jobs`` already runs
    processes in parallel.

    The limit covers only the BLAS libraries loaded when it is set, and SciPy's linear algebra
    brings its own OpenBLAS (loaded with :mod:`scipy.linalg`): it is imported first. Without it
    the NMPC's per-solve ``expm`` ran on OpenBLAS threads whose spinning took the second core from
    the solver: 134 ms median step against 64 ms with it (hot bev-nmpc nmpc, 240 s, load 4-6).
    """
    import scipy.linalg  # noqa: F401  (its OpenBLAS, so that the limit covers it)
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=int(os.environ.get(BLAS_THREADS_ENV, "1")), user_api="blas")


def run_recipe(command: str, recipe_path, *, dataset=None, overrides=(), out="reports", quiet=False, jobs=1,
               scheduler=None, store=None) -> int:
    """Load a recipe for ``command``, run its kind's runner in a run directory, check acceptance.

    The runner (:func:`tmscal.recipes.runner`) returns ``(metrics, document, dataset_info)``
    where ``dataset_info`` is ``{name, sha256}`` or None. Returns the exit code: 0 ok,
    1 acceptance failed.
    A :class:`~tmscal.errors.TmscalError` raised by the job still writes the run (:func:`recording`).
    """
    from tmscal.parallel import Executor
    from tmscal.recipes import RunContext, check_acceptance, load_recipe, runner_of
    from tmscal.runs import recipe_info, start_run

    recipe = load_recipe(recipe_path, command, dataset=dataset, overrides=list(overrides))
    info, resolved = recipe_info(recipe_path), recipe.model_dump(mode="json")
    run = start_run(command, name=recipe.name, out_root=out, recipe=info, seed=recipe.seed)
    with recording(run, quiet):
        run.extra["recipe_resolved"] = resolved
        with Executor(jobs, scheduler) as executor, blas_threads():
            ctx = RunContext(progress(quiet), executor, run.artifacts, store, run.warnings, Path(out))
            metrics, document, dataset_info = runner_of(recipe.kind)(recipe, ctx)
            run.metrics, run.document, run.dataset = metrics, document, dataset_info
            verdicts = check_acceptance(recipe, metrics)
        run.extra["acceptance"] = verdicts
        failed = [v for v in verdicts if not v["passed"]]
        status, message = outcome(run.warnings, failed)
        finish(run, status, message, quiet)
    for w in run.warnings:
        console.print(f"[yellow]warning[/yellow] ({safe(w.code)}): {safe(w.message)}")
    for v in failed:
        console.print(f"[red]acceptance failed[/red]: {safe(v['metric'])} = {safe(v['value'])} (needs {safe(v['rule'])})")
    return EXIT_OF_STATUS[status]


EXIT_OF_STATUS = {"ok": 0, "acceptance_failed": 1, "degraded": 4}
"""Exit codes of a run that finished (errors map to theirs in :mod:`tmscal.cli.main`)."""


def outcome(warnings, failed_verdicts) -> tuple[str, str]:
    """A finished run's status and message: ``degraded`` when a warning degrades the result (it
    outranks failed acceptance, since the figures themselves are in doubt), then
    ``acceptance_failed``, else ``ok``."""
    degrading = [w for w in warnings if w.degrades]
    parts = [f"{w.code}: {w.message}" for w in degrading]
    parts += [f"{v['metric']} = {v['value']} fails {v['rule']}" for v in failed_verdicts]
    if degrading:
        return "degraded", "; ".join(parts)
    return ("acceptance_failed" if failed_verdicts else "ok"), "; ".join(parts)
