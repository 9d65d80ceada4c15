"""The executor: serial, joblib and Dask give the same results, in order, and the same errors."""

import contextlib
import time

import numpy as np
import pytest

from tmscal import parallel
from tmscal.errors import ConfigError, DataError
from tmscal.parallel import Executor, JobError
from tmscal.progress import Progress

N_ITEMS = 6


def seeded_draws(item):
    """A seeded job that finishes the later items first, so completion order != input order."""
    index, seed = item
    time.sleep(0.04 * (N_ITEMS - index))
    return np.random.default_rng(seed).normal(size=3)


def fails_on_three(i):
    if i == 3:
        raise ZeroDivisionError("division by zero in job three")
    return i


def data_error_on_two(i):
    if i == 2:
        raise DataError("expected a number, got 'x'", file="log.csv", column="T_1", row=7)
    return i


class Recorder(Progress):
    def __init__(self):
        self.tasks = []

    @contextlib.contextmanager
    def task(self, description, total=None):
        record = {"description": description, "total": total, "advanced": 0}
        self.tasks.append(record)
        yield lambda n=1: record.update(advanced=record["advanced"] + n)


ITEMS = [(i, 1000 + i) for i in range(N_ITEMS)]
EXPECTED = [np.random.default_rng(1000 + i).normal(size=3) for i in range(N_ITEMS)]


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, dashboard_address=":0") as c:
        yield c


@pytest.fixture(params=["serial", "joblib", "dask"])
def executor(request, cluster):
    if request.param == "serial":
        ex = Executor()
    elif request.param == "joblib":
        ex = Executor(jobs=2)
    else:
        ex = Executor(scheduler=cluster.scheduler_address)
    assert ex.kind == request.param
    with ex:
        yield ex


def test_results_identical_and_in_input_order(executor):
    recorder = Recorder()
    results = executor.map(seeded_draws, ITEMS, progress=recorder, description="draws")
    assert len(results) == N_ITEMS
    for got, want in zip(results, EXPECTED):
        np.testing.assert_array_equal(got, want)
    assert recorder.tasks == [{"description": "draws", "total": N_ITEMS, "advanced": N_ITEMS}]


def test_job_exception_names_the_item(executor):
    with pytest.raises(JobError, match=r"sweep item 3 \(of 6\) failed: ZeroDivisionError: division by zero in job three") as info:
        executor.map(fails_on_three, range(N_ITEMS), description="sweep")
    assert info.value.index == 3
    assert isinstance(info.value.__cause__, ZeroDivisionError)


def test_tmscal_errors_keep_their_type(executor):
    with pytest.raises(DataError) as info:
        executor.map(data_error_on_two, range(N_ITEMS), description="ingest")
    assert str(info.value) == "ingest item 2 (of 6): file log.csv, column 'T_1', row 7: expected a number, got 'x'"
    assert (info.value.file, info.value.column, info.value.row) == ("log.csv", "T_1", 7)


def test_labels_name_the_failing_job(executor):
    labels = [f"case {i}" for i in range(N_ITEMS)]
    with pytest.raises(DataError) as info:
        executor.map(data_error_on_two, range(N_ITEMS), description="ingest", labels=labels)
    assert str(info.value).startswith("ingest, case 2: file log.csv, column 'T_1', row 7")
    with pytest.raises(JobError, match=r"^sweep, case 3 failed: ZeroDivisionError") as info:
        executor.map(fails_on_three, range(N_ITEMS), description="sweep", labels=labels)
    assert info.value.index == 3
    with pytest.raises(ValueError, match="2 labels for 6 items"):
        executor.map(fails_on_three, range(N_ITEMS), labels=labels[:2])


def test_no_items(executor):
    assert executor.map(fails_on_three, []) == []


def test_local_cluster_is_started_and_closed():
    with Executor(scheduler="local") as ex:
        cluster = ex._cluster
        assert len(cluster.workers) == 1
        results = ex.map(seeded_draws, ITEMS[:2])
    np.testing.assert_array_equal(np.array(results), np.array(EXPECTED[:2]))
    assert ex._client is None and cluster.status.name == "closed"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"jobs": 0}, "jobs must be a whole number >= 1"),
        ({"jobs": 2.5}, "jobs must be a whole number >= 1"),
        ({"jobs": 2, "scheduler": "tcp://127.0.0.1:8786"}, "not both"),
        ({"scheduler": ""}, "scheduler must be an address"),
    ],
)
def test_bad_options_are_config_errors(kwargs, message):
    with pytest.raises(ConfigError, match=message):
        Executor(**kwargs)


def test_unreachable_scheduler_is_a_config_error(monkeypatch):
    monkeypatch.setattr(parallel, "CONNECT_TIMEOUT_S", 0.3)
    with pytest.raises(ConfigError, match=r"cannot connect to the Dask scheduler at tcp://127\.0\.0\.1:1"):
        Executor(scheduler="tcp://127.0.0.1:1")


def slow_square(i):
    time.sleep(0.2)
    return np.full(3, float(i * i))


class KillAWorker(Progress):
    """Kills one of the cluster's worker processes (SIGKILL) when the first job is done."""

    def __init__(self, client):
        self.client, self.killed = client, None

    @contextlib.contextmanager
    def task(self, description, total=None):
        def advance(n=1):
            if self.killed is None:
                import os
                import signal

                pids = self.client.run(os.getpid)  # {worker address: pid}
                self.killed = sorted(pids.values())[0]
                os.kill(self.killed, signal.SIGKILL)

        yield advance


def test_a_killed_dask_worker_is_replaced_and_the_result_equals_serial():
    items = list(range(8))
    with Executor(jobs=2, scheduler="local") as ex:
        killer = KillAWorker(ex._client)
        got = ex.map(slow_square, items, killer)
    assert killer.killed is not None
    want = Executor().map(slow_square, items)
    assert all(np.array_equal(a, b) for a, b in zip(got, want)) and len(got) == len(want)
