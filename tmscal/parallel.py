"""One executor for independent jobs: serial, joblib processes, or a Dask cluster.

The λ sweep, per-configuration fits, free runs and calibration sweeps hand a function and a
list of items to :meth:`Executor.map`; the CLI's ``--jobs N`` and ``--scheduler ADDRESS``
choose where they run. Whichever runs them, the results are the same and in input order.

Rules for the jobs
------------------
- ``fn`` and every item must be picklable: ``fn`` a module-level function (or a
  :func:`functools.partial` of one), items plain data (arrays, dataclasses, dicts).
  Processes and cluster workers import ``fn`` by name, so it must live in an importable
  module, not in ``__main__`` or a closure.
- A job's result must not depend on where or in which order it runs: take randomness from a
  seed carried by the item (``numpy.random.default_rng(item.seed)``), never from a global
  RNG or state shared between jobs.
- A job must not modify its item: under joblib, large arrays arrive as read-only memory maps.
- A job may run more than once: on a Dask cluster a job whose worker died is re-run
  elsewhere (the scheduler's own rescheduling, then up to :data:`DASK_RETRIES` retries), so it
  must have no side effects beyond its result.
"""

from __future__ import annotations

import contextlib
import functools
import pickle
import traceback
import warnings
from typing import Any, Callable, Iterator, Sequence

from tmscal.errors import ConfigError, TmscalError
from tmscal.progress import Progress, of

CONNECT_TIMEOUT_S = 10.0
DASK_RETRIES = 3
"""Times a job is re-run when its Dask worker died or its result was lost (a job's own
exception is returned, not raised, so it is never retried): jobs are pure functions of their
items, so a re-run gives the same result."""


class JobError(RuntimeError):
    """A job raised an exception that is not a :class:`~tmscal.errors.TmscalError`.

    The message names the item's index and the original exception; ``__cause__`` is the
    original exception, and in a worker process a note carries its traceback.

    Attributes
    ----------
    index : int
        0-based position of the failed item in the list given to :meth:`Executor.map`.
    """

    def __init__(self, message: str, index: int):
        super().__init__(message)
        self.index = index


def _run_one(fn: Callable, index: int, item: Any) -> tuple[int, bool, Any, str]:
    """Run one job and return ``(index, ok, result or exception, traceback text)``; never raises."""
    try:
        return index, True, fn(item), ""
    except Exception as exc:
        text = traceback.format_exc()
        try:
            pickle.dumps(exc)
        except Exception:
            exc = RuntimeError(f"{type(exc).__name__}: {exc} (the exception itself could not be pickled)")
        return index, False, exc, text


class Executor:
    """Runs independent jobs serially, in joblib processes, or on a Dask cluster.

    Parameters
    ----------
    jobs : int
        1 runs jobs in this process, one after another; N >= 2 runs them in N joblib
        processes (loky backend). With ``scheduler="local"``, the number of Dask workers.
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:8786``, or any address
        :class:`distributed.Client` accepts) to connect to, or ``"local"`` to start a
        :class:`distributed.LocalCluster` of ``jobs`` single-threaded worker processes here.
        With a remote address the cluster decides the workers, so ``jobs`` must stay 1.

    Notes
    -----
    A Dask executor holds a client (and, for ``"local"``, a cluster) from construction until
    :meth:`close`; use it as a context manager. Serial and joblib executors hold nothing.
    """

    def __init__(self, jobs: int = 1, scheduler: str | None = None):
        if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
            raise ConfigError(f"jobs must be a whole number >= 1, got {jobs!r}")
        if scheduler is not None and (not isinstance(scheduler, str) or not scheduler.strip()):
            raise ConfigError(f"scheduler must be an address such as tcp://host:8786 or 'local', got {scheduler!r}")
        if scheduler not in (None, "local") and jobs != 1:
            raise ConfigError(
                f"give either jobs ({jobs}) or a scheduler address ({scheduler}), not both: "
                "the cluster at that address decides how many workers run"
            )
        self.jobs, self.scheduler = jobs, scheduler
        self._client = self._cluster = None
        if scheduler is not None:
            self._connect()

    def _connect(self) -> None:
        from distributed import Client, LocalCluster

        try:
            if self.scheduler == "local":
                # ":0": any free port (None would still bind the HTTP server to 8787)
                self._cluster = LocalCluster(
                    n_workers=self.jobs, threads_per_worker=1, processes=True, dashboard_address=":0"
                )
                self._client = Client(self._cluster, set_as_default=False)
            else:
                self._client = Client(self.scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:  # refused, timed out, malformed
            self.close()
            raise ConfigError(f"cannot connect to the Dask scheduler at {self.scheduler}: {exc}") from exc

    @property
    def kind(self) -> str:
        """``"serial"``, ``"joblib"`` or ``"dask"``."""
        return "dask" if self.scheduler is not None else "joblib" if self.jobs > 1 else "serial"

    def map(
        self,
        fn: Callable[[Any], Any],
        items: Sequence[Any],
        progress: Progress | None = None,
        description: str = "jobs",
        labels: Sequence[str] | None = None,
    ) -> list:
        """``[fn(item) for item in items]``, run by this executor, in input order.

        Parameters
        ----------
        fn : callable
            A picklable, module-level function of one item.
        items : sequence
            Picklable items, one job each.
        progress : Progress, optional
            Advanced by one as each job completes, in one task named ``description``.
        description : str
            Names the stage in the progress bar and in error messages.
        labels : sequence of str, optional
            One per item: names the failing job in error messages (``"controller 'pi' on 'hot'"``)
            instead of its index.

        Returns
        -------
        list, length len(items)
            ``fn(items[i])`` at position ``i``.

        Raises
        ------
        TmscalError
            The job's own error, of its own type and attributes, with
            ``"<description> item <i> (of <n>): "`` (or ``"<description>, <label>: "``) prefixed
            to its message.
        JobError
            For any other exception raised by a job, naming the item's index.

        Notes
        -----
        The first failure seen stops the map and cancels the jobs still queued; serially that
        is the lowest failing index, in parallel the first to finish.
        """
        items = list(items)
        if labels is not None and len(labels) != len(items):
            raise ValueError(f"{len(labels)} labels for {len(items)} items")
        results: list = [None] * len(items)
        # closing(): a failure cancels the queued jobs now, not when the traceback is freed.
        with of(progress).task(description, total=len(items)) as advance, contextlib.closing(
            self._outcomes(fn, items)
        ) as outcomes:
            for index, ok, value, text in outcomes:
                if not ok:
                    where = f"{description}, {labels[index]}" if labels is not None else \
                        f"{description} item {index} (of {len(items)})"
                    raise _job_failure(where, index, value, text)
                results[index] = value
                advance(1)
        return results

    def _outcomes(self, fn: Callable, items: list) -> Iterator[tuple[int, bool, Any, str]]:
        """``_run_one`` outcomes, in completion order."""
        if not items:
            return
        if self.kind == "serial":
            yield from (_run_one(fn, i, item) for i, item in enumerate(items))
        elif self.kind == "joblib":
            from joblib import Parallel, delayed

            run = Parallel(n_jobs=self.jobs, backend="loky", return_as="generator_unordered")
            outcomes = run(delayed(_run_one)(fn, i, item) for i, item in enumerate(items))
            try:
                for outcome in outcomes:  # not `yield from`, which would close it unguarded
                    yield outcome
            finally:
                with warnings.catch_warnings():  # joblib's note that it cancelled the rest
                    warnings.simplefilter("ignore", UserWarning)
                    outcomes.close()
        else:
            yield from self._dask_outcomes(fn, items)

    def _dask_outcomes(self, fn: Callable, items: list) -> Iterator[tuple[int, bool, Any, str]]:
        from distributed import as_completed

        futures = self._client.map(functools.partial(_run_one, fn), range(len(items)), items, pure=False,
                                   retries=DASK_RETRIES)
        index_of = {future.key: i for i, future in enumerate(futures)}
        try:
            for future in as_completed(futures, loop=self._client.loop):
                try:
                    yield future.result()
                except Exception as exc:  # the worker died or the result could not be sent back
                    yield index_of[future.key], False, exc, ""
        finally:
            self._client.cancel(futures)

    def close(self) -> None:
        """Close the Dask client and the local cluster this executor started, if any."""
        if self._client is not None:
            self._client.close()
        if self._cluster is not None:
            self._cluster.close()
        self._client = self._cluster = None

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Executor(jobs={self.jobs}, scheduler={self.scheduler!r})"


def _job_failure(where: str, index: int, exc: BaseException, text: str) -> Exception:
    """The exception the caller sees for job ``index`` (named by ``where``) failing with ``exc``."""
    if isinstance(exc, TmscalError):
        exc.args = (f"{where}: {exc.args[0] if exc.args else ''}",) + exc.args[1:]
        error = exc
    else:
        error = JobError(f"{where} failed: {type(exc).__name__}: {exc}", index)
        error.__cause__ = exc
    if text and exc.__traceback__ is None:  # it came back from another process
        error.add_note(f"traceback in the worker:\n{text}")
    return error
