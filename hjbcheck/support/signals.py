"""SIGINT and SIGTERM as requests to stop: a run or a study ends at a point where its files are
whole, and says how to resume."""

from __future__ import annotations

import signal
import threading

__all__ = ["SIGNALS", "SignalScope", "StopAfterStep"]

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class SignalScope:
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

    def _handle(self, signum: int, frame) -> None:
        raise NotImplementedError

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
    never leaves a half-written one)."""

    def _handle(self, signum: int, frame) -> None:
        self.signum = signum
        signal.signal(signum, self.previous[signum])
