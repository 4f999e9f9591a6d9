"""Advisory locks: one process at a time trains into a run file, audits into a directory or runs
a study in one; a second one refuses at once with a line saying who holds it."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

from hjbcheck.support.errors import UserError
from hjbcheck.support.files import temporaries

__all__ = ["Busy", "exclusive_lock"]


class Busy(UserError):
    """Another process holds the lock: it is doing that work now (`exclusive_lock`)."""


@contextlib.contextmanager
def exclusive_lock(lock: Path, busy: str, guards=()) -> Iterator[None]:
    """Hold an advisory lock on the file `lock` (created, and removed on the way out), or raise
    Busy(busy) at once when another process holds it. The kernel releases the lock when
    the process ends, however it ends; a file left by a killed process is free and taken over.
    Not POSIX: no lock.

    `guards` are the files (or directories) that only the lock's holder writes. Once the lock
    is held, the temporaries of their atomic writes (`temporaries`) are a killed holder's and
    are removed: no writer of them can still be running, and this holder has not written yet."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fh = open(lock, "a")  # noqa: SIM115  held open for the lock's lifetime
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            fh.close()
            raise Busy(busy) from None
        try:  # the file locked must still be the one at `lock` (a holder may have removed it)
            if os.stat(lock).st_ino == os.fstat(fh.fileno()).st_ino:
                break
        except FileNotFoundError:
            pass
        fh.close()
    try:
        for path in guards:
            for tmp in temporaries(path):
                tmp.unlink(missing_ok=True)
        yield
    finally:
        lock.unlink(missing_ok=True)
        fh.close()
