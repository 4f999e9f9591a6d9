"""Atomic file writes: a reader never sees a half-written file, and a failed write loses nothing.

And the check every command makes of its output path before it computes anything
(`check_writable`): one line saying why the path cannot be written; and `jsonable`, the one
sanitiser of the data a command writes as JSON.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from hjbcheck.support.errors import UserError


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path beside `path`; on success it replaces `path` in one rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    # mkstemp creates 0600; give the file the mode a plain open() would (0666 less the umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_bytes(path, data: bytes) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())


def write_text(path, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path, obj) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, allow_nan=False) + "\n")


def jsonable(x):
    """`x` as plain JSON data that write_json takes (JSON has no NaN, no infinities).

    Mappings get str keys; lists, tuples and numpy arrays become lists; bool, str, None and
    Python int stay as they are (an int of any size), numpy integers and booleans become int
    and bool; every other number (numpy floats, torch scalars) becomes a float, or None where
    it is not finite; anything else becomes its str.
    """
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, bool | str | int) or x is None:
        return x
    if isinstance(x, np.bool_ | np.integer):
        return x.item()
    try:
        v = float(x)
    except OverflowError:  # a number beyond a float's range: not finite
        return None
    except (TypeError, ValueError):
        return str(x)
    return v if math.isfinite(v) else None


def write_npz(path, **arrays) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes(path, buf.getvalue())


def check_writable(path, kind: str = "file", option: str = "--out") -> Path:
    """Raise UserError (one line) unless `path` can be written as a `kind` ("file" or "dir").

    Checked without creating anything: `path` is not the wrong kind of thing; the nearest
    existing ancestor is a directory (not a regular file in the way of the missing ones); and a
    file can be created in it (a probe file, removed at once: this is the only test that is
    right for permissions, read-only file systems and root alike). An existing file to be
    replaced needs only its directory to be writable, since writes are atomic renames.

    Returns
    -------
    Path
    """
    if kind not in ("file", "dir"):
        raise ValueError(f"kind must be 'file' or 'dir', got {kind!r}")
    path = Path(path)
    if kind == "file" and path.is_dir():
        raise UserError(f"{option} {path}: is a directory; give a file name in it")
    if kind == "dir" and path.exists() and not path.is_dir():
        raise UserError(f"{option} {path}: is a file, not a directory; give a directory")
    # The directory that receives the file, or the first that exists above the missing ones.
    target = path if kind == "dir" else path.parent
    existing = target
    while not existing.exists() and existing != existing.parent:
        if existing.is_symlink():
            raise UserError(f"{option} {path}: {existing} is a broken symbolic link")
        existing = existing.parent
    if not existing.is_dir():
        raise UserError(f"{option} {path}: {existing} is a file, so the directory "
                        f"{target} cannot be created")
    try:
        fd, probe = tempfile.mkstemp(prefix=".hjbcheck-probe.", dir=existing)
    except OSError as exc:
        raise UserError(f"{option} {path}: cannot write in {existing} "
                        f"({exc.strerror or exc})") from None
    os.close(fd)
    os.unlink(probe)
    return path


# atomic_path's temporaries: mkstemp's 8 random characters between ".NAME." and ".tmp".
_TEMPORARY = r"\.{name}\.[a-z0-9_]{{8}}\.tmp"


def temporaries(path) -> list[Path]:
    """The temporary files of atomic writes of `path` (.NAME.XXXXXXXX.tmp beside it), or of
    every file in `path` where it is a directory: a write killed before its rename leaves one
    behind."""
    path = Path(path)
    folder, name = (path, ".+") if path.is_dir() else (path.parent, re.escape(path.name))
    pattern = re.compile(_TEMPORARY.format(name=name))
    try:
        names = os.listdir(folder)
    except OSError:
        return []
    return sorted(folder / n for n in names if pattern.fullmatch(n))
