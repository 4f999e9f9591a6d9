"""SIGINT and SIGTERM as requests to stop: a run or a study ends at a point where its files are
whole, and says how to resume."""

from __future__ import annotations

import abc
import contextlib
import signal
import threading
from collections.abc import Iterator

__all__ = ["SIGNALS", "SignalScope", "StopAfterStep", "Stoppable", "stop_all", "stoppable"]

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class SignalScope(abc.ABC):
    """Within the block, SIGINT and SIGTERM go to `_handle`; on the way out the previous
    handlers come back. Python runs handlers in the main thread only, so elsewhere the block
    leaves the signals alone (their defaults, or the main thread's handlers)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.previous: dict = {}

    @property
    def name(self) -> str | None:
        """The signal's name (\"SIGINT\"), or None while none came."""
        return None if self.signum is None else signal.Signals(self.signum).name

    @abc.abstractmethod
    def _handle(self, signum: int, frame) -> None:
        """What a signal does within the block."""

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in SIGNALS:
                self.previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self.previous.items():
            signal.signal(s, handler)


class StopAfterStep(SignalScope):
    """A signal only sets `signum`; the loop stops at the end of the step. A second signal gets
    the previous handler back (Ctrl-C twice stops at once; files are written atomically, so it
    never leaves a half-written one). Within `stoppable()` a stop request from another thread
    sets `signum` too: off the main thread no handler runs (a Dask worker's jobs)."""

    def __init__(self) -> None:
        super().__init__()
        self._stoppable: Stoppable | None = None

    def _handle(self, signum: int, frame) -> None:
        self.signum = signum
        signal.signal(signum, self.previous[signum])

    def __enter__(self):
        super().__enter__()
        self._stoppable = _stoppable.get(threading.get_ident())
        if self._stoppable is not None:
            self._stoppable.scope = self
            self.signum = self._stoppable.signum  # a request before the block
        return self

    def __exit__(self, *exc) -> None:
        if self._stoppable is not None:
            self._stoppable.scope = None
        super().__exit__(*exc)


class Stoppable:
    """Stop requests to one thread from others (`stoppable`)."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.scope: StopAfterStep | None = None

    def stop(self, signum: int) -> None:
        """Stop the thread's StopAfterStep block as `signum` would (now, or once it begins)."""
        if self.signum is None:
            self.signum = signum
        scope = self.scope
        if scope is not None and scope.signum is None:
            scope.signum = signum


# The threads within `stoppable()`, by thread id.
_stoppable: dict[int, Stoppable] = {}


@contextlib.contextmanager
def stoppable() -> Iterator[Stoppable]:
    """Within the block, the handle's `stop` (from any thread) or `stop_all` does to a
    StopAfterStep block of this thread what a signal does to one in the main thread."""
    handle = Stoppable()
    ident = threading.get_ident()
    _stoppable[ident] = handle
    try:
        yield handle
    finally:
        _stoppable.pop(ident, None)


def stop_all(signum: int) -> None:
    """`Stoppable.stop` to every thread within `stoppable()` in this process (a signal handler
    of a process whose jobs run in other threads). Takes no lock: safe in a signal handler."""
    for handle in list(_stoppable.values()):
        handle.stop(signum)
