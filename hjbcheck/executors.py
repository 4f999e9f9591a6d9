"""Executors: run independent jobs on local processes or on a Dask cluster, results back in order
of completion.

Both take a picklable function and picklable items and yield ``(item, outcome)`` as jobs finish,
where the outcome is the function's return value, or the exception the engine raised in its
place (a worker process that died, a lost connection). The engine places the jobs; the caller
receives every result through it, so only the caller writes what is shared between jobs.

- `LocalExecutor`: a `concurrent.futures.ProcessPoolExecutor` on fresh interpreters (the
  forkserver start method where the platform has it, spawn otherwise: a forked child would
  inherit the parent's torch and BLAS thread pools), `workers` processes (default: one per core).
- `SerialExecutor`: the jobs in this process, one after another in the order given (tests,
  debugging: no process boundary, and the same numbers as the others).
- `DaskExecutor`: Dask distributed (``pip install hjbcheck[dist]``); a `LocalCluster` of
  `workers` processes with one thread each, or the existing cluster at a scheduler address
  (``tcp://HOST:PORT``). On a cluster the workers must import the same hjbcheck and see the
  same file system as the caller where the jobs write files.

The functions run one thread each wherever they run: they set their own thread counts (the
same seed gives the same numbers only at the same count), and the workers' environments are set
to one BLAS/OpenMP thread before any library starts its pool.

Stopping (`Executor.interrupt`, which a signal handler of the caller may call): no job starts
after it, and `map_unordered` yields the outcomes of the jobs that ran to an end and then ends
(the others are not yielded). The caller decides to stop; the workers do not stop by
themselves on a terminal's Ctrl-C, which reaches the whole process group:

- Local: a job is handed to the pool only when a worker is free, so none waits in the pool's
  queue and none is handed over once the caller has stopped (which it may do on the outcome
  before: a worker's training stopped by a signal of its own). A worker ignores SIGINT, and a
  SIGTERM that the caller's stop follows, except inside a job's own handler (hjbcheck.training.loop's,
  which finishes the step in progress, checkpoints it and raises TrainingInterrupted). On
  `interrupt` the workers' shared stop event is set: a job not yet begun returns without
  running, and a job that installs a SIGINT handler of its own (a training) is sent one SIGINT,
  so a Ctrl-C to the group and a signal to the caller alone end alike. A SIGTERM that no stop
  follows within `_TERM_GRACE` seconds ends the worker as by default (the pool ends the other
  workers of a broken pool so). The forkserver is started with SIGTERM blocked: the pool learns
  its workers' exit codes through it, and takes them all for dead when it is gone.
- Dask: the jobs run in the workers' threads, where no signal handler runs: each job watches,
  from a thread of its own, the study's stop (a Dask Event that `map_unordered` sets once
  interrupted) and its own task on the worker, which the scheduler cancels when nobody wants
  its outcome any more (its client is gone: a killed study). Either stops a training in it
  after its step, checkpointed, as a signal would (hjbcheck.support.signals.stoppable), and a
  job begun after the stop returns without running; `map_unordered` yields the outcomes of the
  jobs that ran, as the local executor does. So on a cluster given by its scheduler address
  too, a stopped or killed study leaves no training running. A SIGINT or SIGTERM to a
  LocalCluster's worker (a worker plugin; a terminal's Ctrl-C reaches the whole group) stops
  the trainings in it the same way instead of ending the worker. The workers of a cluster
  given by its address are the cluster's: a signal to them is theirs to handle.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import multiprocessing
import multiprocessing.connection
import multiprocessing.forkserver
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol, TypeVar

from hjbcheck.support import signals
from hjbcheck.support.errors import UserError

__all__ = ["EXECUTORS", "DaskExecutor", "Executor", "LocalExecutor", "SerialExecutor",
           "check_executor_options", "make_executor"]

T = TypeVar("T")

# Read by OpenBLAS, MKL and OpenMP when they start their thread pools.
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
# How often the caller's loop wakes (to run a signal handler, to look at its stop flag), and a
# worker looks at its job's signal handler.
_POLL_S = 0.1
# A SIGTERM to a local worker that the caller's stop does not follow within this time ends it.
_TERM_GRACE = 10.0
# A Dask job looks at the study's stop (a call to the scheduler) every this many polls.
_EVENT_POLLS = 5


def _one_thread_environment() -> None:
    """Worker initialiser: one BLAS/OpenMP thread for the libraries the jobs import later."""
    for name in _THREAD_VARIABLES:
        os.environ[name] = "1"


def _worker_initializer(stop) -> None:
    """Worker initialiser: one thread (above), an exit when the study process dies, and the
    caller's stop (the module docstring).

    A study killed with SIGKILL runs no cleanup: its workers would go on with their job (a
    training that a rerun's own then finds holding the run file's lock) and then wait forever.
    The parent's sentinel (a pipe whose write end only the parent holds) becomes readable when
    the parent is gone, however it ended.
    """
    global _stop
    _one_thread_environment()
    _stop = stop
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _on_sigterm)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})  # blocked in the forkserver
    parent = multiprocessing.parent_process()
    if parent is not None:
        threading.Thread(target=_exit_with, args=(parent.sentinel,), daemon=True).start()
    threading.Thread(target=_forward_stop, args=(stop,), daemon=True).start()


def _exit_with(sentinel: int) -> None:
    multiprocessing.connection.wait([sentinel])
    os._exit(1)  # what it was writing is atomic (hjbcheck.support.files); a rerun resumes or redoes it


# A local worker's stop event (set by its initialiser): set by the caller's `interrupt`.
_stop: Any = None


def _on_sigterm(signum: int, frame) -> None:
    """SIGTERM outside a job's own handler: the caller's stop, unless none follows it."""
    threading.Thread(target=_exit_unless_stopped, daemon=True).start()


def _exit_unless_stopped() -> None:
    if not _stop.wait(_TERM_GRACE):
        os._exit(128 + signal.SIGTERM)


def _forward_stop(stop) -> None:
    """Once the caller stops: one SIGINT to each handler of its own that a job installs (a
    training's, which then checkpoints and ends), whenever the job installs it."""
    stop.wait()
    sent = None
    while True:
        handler = signal.getsignal(signal.SIGINT)
        if callable(handler) and handler is not sent:
            signal.pthread_kill(threading.main_thread().ident or 0, signal.SIGINT)
            sent = handler
        time.sleep(_POLL_S)


class _NotStarted:
    """A worker's outcome of a job that it was given after the caller stopped."""


def _run_job(fn: Callable[[T], Any], item: T) -> Any:
    if _stop is not None and _stop.is_set():
        return _NotStarted()
    return fn(item)


class Executor(Protocol):
    """What the study runner needs of an engine."""

    workers: int

    def map_unordered(self, fn: Callable[[T], Any],
                      items: Iterable[T]) -> Iterator[tuple[T, Any]]:
        """Run fn(item) for every item; yield (item, result or exception) as each finishes."""
        ...

    def interrupt(self) -> None:
        """Stop: no job starts after it; `map_unordered` yields the outcomes of the jobs that
        ran to an end and ends (the module docstring). Safe in a signal handler: it takes no
        lock that this process may hold."""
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


def _start_forkserver() -> None:
    """Start the forkserver (the local workers' parent) with SIGTERM blocked.

    A SIGTERM to the process group would end it, and the pool, which learns its workers' exit
    codes from it, would take every worker for dead (a broken pool). It ends when this process
    does, whatever its signal mask.
    """
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


class SerialExecutor:
    """Jobs in this process, one after another in the order given, each with this process's
    signal handlers (a training's own handler stops it after its step, as on a local worker).

    `interrupt` lets the job in progress end and starts no other. `ran` lists the items
    started, in order (what a test checks was run, or skipped).
    """

    workers = 1

    def __init__(self) -> None:
        self.ran: list = []
        self._interrupted = False

    def interrupt(self) -> None:
        self._interrupted = True

    def map_unordered(self, fn, items):
        for item in items:
            if self._interrupted:
                return
            self.ran.append(item)
            yield item, fn(item)

    def close(self) -> None:
        pass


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
        self._workers_stop = self.context.Event()
        self._interrupted = False

    def interrupt(self) -> None:
        self._interrupted = True
        self._workers_stop.set()  # this process never waits on it: no lock to deadlock on

    def map_unordered(self, fn, items):
        todo = collections.deque(items)
        if not todo or self._interrupted:
            return
        if self._pool is None:
            if self.context.get_start_method() == "forkserver":
                _start_forkserver()
            self._pool = concurrent.futures.ProcessPoolExecutor(
                max_workers=min(self.workers, len(todo)), mp_context=self.context,
                initializer=_worker_initializer, initargs=(self._workers_stop,))
        pool = self._pool
        # A job is handed over only when a worker is free (none waits in the pool's queue),
        # and only while the caller has not stopped, which it may do on the outcome before.
        running = {}
        for _ in range(min(self.workers, len(todo))):
            item = todo.popleft()
            running[pool.submit(_run_job, fn, item)] = item
        while running:
            # With a timeout: the kernel may hand a signal to another thread of this process,
            # and the handler then runs only when the main thread next runs Python code.
            done, _ = concurrent.futures.wait(running, timeout=_POLL_S,
                                              return_when=concurrent.futures.FIRST_COMPLETED)
            for future in done:
                item = running.pop(future)
                error = future.exception()
                outcome = error if error is not None else future.result()
                if not isinstance(outcome, _NotStarted):
                    yield item, outcome
                if todo and not self._interrupted:
                    item = todo.popleft()
                    running[pool.submit(_run_job, fn, item)] = item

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
        self.client: Any = None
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
            # dashboard_address ":0": any free port (the scheduler serves HTTP even without a
            # dashboard, on 8787 by default; a second cluster there warns on stderr).
            # silence_logs: the workers' warnings on shutdown (a torch pool that outlives the
            # 4 s grace period) are not the study's business; errors still show.
            self._cluster = distributed.LocalCluster(
                n_workers=self.workers, threads_per_worker=1, processes=True,
                host="127.0.0.1", dashboard_address=":0", env=env, silence_logs=logging.ERROR)
            self.client = distributed.Client(self._cluster)
            self.client.register_plugin(_stop_on_signals(distributed),
                                       name="hjbcheck-stop-on-signals")
        self._interrupted = False

    def interrupt(self) -> None:
        self._interrupted = True

    def map_unordered(self, fn, items):
        items = list(items)
        if not items or self._interrupted:
            return
        # The study's stop, which the jobs look at (`_dask_job`): set from this loop, not from
        # `interrupt` (a signal handler), since setting it is a call to the scheduler.
        stop = self._distributed.Event(f"hjbcheck-stop-{uuid.uuid4().hex}", client=self.client)
        todo = collections.deque(items)
        futures: dict = {}
        completed = self._distributed.as_completed()

        def submit() -> None:
            item = todo.popleft()
            # pure=False: every job runs, even two with equal arguments.
            future = self.client.submit(_dask_job, fn, item, stop.name, pure=False)
            futures[future] = item
            completed.add(future)

        # As on local workers, a job is handed over only when a thread is free, and only while
        # the caller has not stopped, which it may do on the outcome before: a job queued on a
        # worker would start there before the caller had seen that outcome.
        for _ in range(min(self.workers, len(todo))):
            submit()
        stopping = False
        while completed.count():
            if self._interrupted and not stopping:
                # A job not begun returns without running, the trainings in progress
                # checkpoint their step and end; their outcomes come back as any other.
                stop.set()
                stopping = True
            if not completed.has_ready():
                time.sleep(_POLL_S)
                continue
            for future in completed.next_batch(block=False):
                try:
                    outcome = future.result()
                except Exception as exc:  # noqa: BLE001  a lost worker: the caller records it
                    outcome = exc
                if not isinstance(outcome, _NotStarted):
                    yield futures[future], outcome
                if todo and not self._interrupted:
                    submit()

    def close(self) -> None:
        if self.client is None:
            return
        self.client.close()
        self.client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None


def _dask_job(fn: Callable[[T], Any], item: T, stop_name: str) -> Any:
    """A job on a Dask worker: fn(item) in a worker thread, where no signal handler runs; a
    training in it stops after its step (checkpointed, hjbcheck.training.loop) as on a signal
    once the study stops (the Event `stop_name`) or nobody wants its outcome any more (the
    scheduler cancelled it: its client is gone, a killed study). A job begun after the study
    stopped returns without running."""
    from distributed import Event, get_worker
    from distributed.worker import thread_state

    stop = Event(stop_name)
    if stop.is_set():
        return _NotStarted()
    worker, key = get_worker(), thread_state.key
    with signals.stoppable() as handle:
        done = threading.Event()

        def watch() -> None:
            polls = 0
            while not done.wait(_POLL_S):
                task = worker.state.tasks.get(key)
                polls += 1
                # The Event is the scheduler's (a call to it): looked at less often.
                if (task is None or task.state == "cancelled"
                        or (polls % _EVENT_POLLS == 0 and stop.is_set())):
                    handle.stop(signal.SIGINT)
                    return

        threading.Thread(target=watch, daemon=True).start()
        try:
            return fn(item)
        finally:
            done.set()


def _stop_on_signals(distributed):
    """A Dask worker plugin: a SIGINT or SIGTERM to a LocalCluster's worker stops the trainings
    in it after their step (`signals.stop_all`) instead of ending the worker: their records come
    back interrupted and the study stops (a terminal's Ctrl-C reaches the whole process group,
    and the study stops the jobs through the client as well)."""

    def handler(signum: int, frame) -> None:
        signals.stop_all(signum)

    class StopOnSignals(distributed.WorkerPlugin):
        def setup(self, worker) -> None:
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGINT, handler)
                signal.signal(signal.SIGTERM, handler)

    return StopOnSignals()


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
