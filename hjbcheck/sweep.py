"""Executors: run independent jobs on local processes or on a Dask cluster, results back in order
of completion.

Both take a picklable function and picklable items and yield ``(item, outcome)`` as jobs finish,
where the outcome is the function's return value, or the exception the engine raised in its
place (a worker process that died, a lost connection). The engine places the jobs; the caller
receives every result through it, so only the caller writes what is shared between jobs.

- `LocalExecutor`: a `concurrent.futures.ProcessPoolExecutor` on fresh interpreters (the
  forkserver start method where the platform has it, spawn otherwise: a forked child would
  inherit the parent's torch and BLAS thread pools), `workers` processes (default: one per core).
- `DaskExecutor`: Dask distributed (``pip install hjbcheck[dist]``); a `LocalCluster` of
  `workers` processes with one thread each, or the existing cluster at a scheduler address
  (``tcp://HOST:PORT``). On a cluster the workers must import the same hjbcheck and see the
  same file system as the caller where the jobs write files.

The functions run one thread each wherever they run: they set their own thread counts (the
same seed gives the same numbers only at the same count), and the workers' environments are set
to one BLAS/OpenMP thread before any library starts its pool.
"""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import multiprocessing.connection
import os
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol, TypeVar

from hjbcheck.errors import UserError

__all__ = ["EXECUTORS", "DaskExecutor", "Executor", "LocalExecutor", "check_executor_options",
           "make_executor"]

T = TypeVar("T")

# Read by OpenBLAS, MKL and OpenMP when they start their thread pools.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _one_thread_environment() -> None:
    """Worker initialiser: one BLAS/OpenMP thread for the libraries the jobs import later."""
    for name in _THREAD_VARIABLES:
        os.environ[name] = "1"


def _worker_initializer() -> None:
    """Worker initialiser: one thread (above), and an exit when the study process dies.

    A study killed with SIGKILL runs no cleanup: its workers would go on with their job (a
    training that a rerun's own then finds holding the run file's lock) and then wait forever.
    The parent's sentinel (a pipe whose write end only the parent holds) becomes readable when
    the parent is gone, however it ended.
    """
    _one_thread_environment()
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with, args=(parent.sentinel,), daemon=True).start()


def _exit_with(sentinel: int) -> None:
    multiprocessing.connection.wait([sentinel])
    os._exit(1)  # what it was writing is atomic (hjbcheck.io); a rerun resumes or redoes it


class Executor(Protocol):
    """What the study runner needs of an engine."""

    workers: int

    def map_unordered(self, fn: Callable[[T], Any],
                      items: Iterable[T]) -> Iterator[tuple[T, Any]]:
        """Run fn(item) for every item; yield (item, result or exception) as each finishes."""
        ...

    def close(self) -> None:
        """Stop what the executor started (processes, a local cluster)."""
        ...


def _default_workers(workers: int | None) -> int:
    if workers is None:
        return os.cpu_count() or 1
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise UserError(f"--workers must be a positive integer, got {workers!r}")
    return workers


class LocalExecutor:
    """Jobs on `workers` local processes (fresh interpreters, one thread each).

    Parameters
    ----------
    workers : int, optional
        Processes (default: os.cpu_count()).
    """

    def __init__(self, workers: int | None = None):
        self.workers = _default_workers(workers)
        methods = multiprocessing.get_all_start_methods()
        self.context = multiprocessing.get_context(
            "forkserver" if "forkserver" in methods else "spawn")
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None

    def map_unordered(self, fn, items):
        items = list(items)
        if not items:
            return
        if self._pool is None:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=min(self.workers, len(items)), mp_context=self.context,
                initializer=_worker_initializer)
        futures = {self._pool.submit(fn, item): item for item in items}
        for future in concurrent.futures.as_completed(futures):
            error = future.exception()
            yield futures[future], (error if error is not None else future.result())

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


class DaskExecutor:
    """Jobs on a Dask distributed cluster: a new LocalCluster, or the one at `scheduler`.

    Parameters
    ----------
    scheduler : str, optional
        Address of a running scheduler (``tcp://HOST:PORT``); without it a LocalCluster of
        `workers` processes with one thread each is started (and stopped by `close`).
    workers : int, optional
        Processes of the LocalCluster (default: os.cpu_count()); not with `scheduler`, whose
        cluster has the workers it has.
    """

    def __init__(self, scheduler: str | None = None, workers: int | None = None):
        try:
            from dask import distributed
        except ImportError:
            raise UserError("--executor dask needs Dask distributed: pip install "
                            "'hjbcheck[dist]'") from None
        self._distributed = distributed
        self._cluster = None
        if scheduler is not None:
            if workers is not None:
                raise UserError("--workers sets the size of a local cluster; with --scheduler "
                                "the cluster has the workers it has, leave --workers out")
            try:
                self.client = distributed.Client(scheduler, timeout="20s")
            except (OSError, TimeoutError) as exc:
                raise UserError(f"--scheduler {scheduler}: cannot connect ({exc}); start a "
                                "scheduler there or leave --scheduler out for a local "
                                "cluster") from None
            self.workers = max(1, sum(w.get("nthreads", 1) for w in
                                      self.client.scheduler_info()["workers"].values()))
        else:
            self.workers = _default_workers(workers)
            # One thread per worker environment as well as per worker: the nanny starts each
            # worker process with these variables.
            env = dict.fromkeys(_THREAD_VARIABLES, "1")
            # silence_logs: the workers' warnings on shutdown (a torch pool that outlives the
            # 4 s grace period) are not the study's business; errors still show.
            self._cluster = distributed.LocalCluster(
                n_workers=self.workers, threads_per_worker=1, processes=True,
                host="127.0.0.1", dashboard_address=None, env=env, silence_logs=logging.ERROR)
            self.client = distributed.Client(self._cluster)

    def map_unordered(self, fn, items):
        items = list(items)
        if not items:
            return
        # pure=False: every job runs, even two with equal arguments.
        futures = {self.client.submit(fn, item, pure=False): item for item in items}
        for future in self._distributed.as_completed(list(futures)):
            try:
                outcome = future.result()
            except Exception as exc:  # noqa: BLE001  a lost worker: the caller records it
                outcome = exc
            yield futures[future], outcome

    def close(self) -> None:
        self.client.close()
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


EXECUTORS = ("local", "dask")


def check_executor_options(name: str = "local", workers: int | None = None,
                           scheduler: str | None = None) -> None:
    """UserError for options that no executor takes, before anything is started."""
    if name not in EXECUTORS:
        raise UserError(f"unknown executor {name!r}; use one of {', '.join(EXECUTORS)}")
    if name == "local" and scheduler is not None:
        raise UserError("--scheduler needs --executor dask")
    if workers is not None:
        _default_workers(workers)


def make_executor(name: str = "local", workers: int | None = None,
                  scheduler: str | None = None) -> Executor:
    """The executor named on the command line (``--executor``, ``--workers``, ``--scheduler``)."""
    check_executor_options(name, workers, scheduler)
    if name == "local":
        return LocalExecutor(workers)
    return DaskExecutor(scheduler, workers)
