"""The ground-truth cache: an audit's reference data, keyed by everything that determines it.

The key is a hash of the task's identity (its class, its params() where it has them, and
hjbcheck.groundtruth.fingerprint of its dynamics, reward and settings, so that two problems with
equal params() but other definitions never share an entry), the state settings (counts, seed,
slice, dt grid, horizons) and the ground-truth method settings and options, plus
REFERENCE_FORMAT, which changes whenever the way the reference is computed changes. An entry is one .npz of arrays (no pickles) and a
.json beside it with the settings and what the computation cost; both are written atomically,
so a reader sees a whole entry or none. The .json holds the sha256 of both (the .npz's bytes and
the rest of the .json): an entry that cannot be read, or that changed after it was written
(a disk error, another program, a hand edit), is recomputed, never trusted. Writers hold an
exclusive lock on the entry's .lock file for both writes and readers a shared one for both
reads, so that two processes saving one entry at once never leave one's arrays beside the
other's .json (POSIX; elsewhere the digest still refuses such a mix, and it is recomputed).

Location: `cache_dir` if given, else $HJBCHECK_CACHE, else ~/.cache/hjbcheck.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from hjbcheck.support import files

__all__ = ["REFERENCE_FORMAT", "cache_key", "cache_root", "load", "save"]

# /2: keyed by the task's fingerprint; trajopt lengthens its horizon where the terminal share
# needs it.
REFERENCE_FORMAT = "hjbcheck.audit.reference/2"


def cache_root(cache_dir=None) -> Path:
    """The cache directory: `cache_dir`, $HJBCHECK_CACHE or ~/.cache/hjbcheck."""
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("HJBCHECK_CACHE")
    if env:
        return Path(env)
    return Path.home() / ".cache" / "hjbcheck"


def cache_key(settings: dict) -> str:
    """sha256 of the canonical JSON of the settings and REFERENCE_FORMAT (first 24 hex digits)."""
    text = json.dumps({"format": REFERENCE_FORMAT, **settings}, sort_keys=True,
                      separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:24]


def _paths(root: Path, key: str) -> tuple[Path, Path]:
    base = Path(root) / "audit-reference"
    return base / f"{key}.npz", base / f"{key}.json"


@contextlib.contextmanager
def _locked(npz: Path, exclusive: bool) -> Iterator[None]:
    """Hold the entry's lock file (blocking): exclusive for a writer, shared for a reader."""
    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    try:
        fh = open(npz.with_suffix(".lock"), "a")  # noqa: SIM115  held for the lock's lifetime
    except OSError:  # e.g. a read-only cache: read without the lock, the digest still checks
        yield
        return
    with fh:
        fcntl.flock(fh, fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH)
        yield


def load(root, key: str) -> tuple[dict, dict] | None:
    """(arrays, meta) of the entry, or None if there is none or it cannot be read."""
    npz, meta_path = _paths(Path(root), key)
    if not (npz.is_file() and meta_path.is_file()):
        return None
    try:
        with _locked(npz, exclusive=False):
            meta = json.loads(meta_path.read_text())
            content = npz.read_bytes()
        if not (isinstance(meta, dict) and meta.get("key") == key
                and meta.get("format") == REFERENCE_FORMAT
                and meta.get("sha256") == _digest(content, meta)):
            return None
        with np.load(io.BytesIO(content), allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, json.JSONDecodeError):
        return None
    return arrays, meta


def _digest(npz_bytes: bytes, meta: dict) -> str:
    """sha256 of the .npz's bytes and the canonical JSON of the .json without its digest."""
    text = json.dumps({k: v for k, v in meta.items() if k != "sha256"}, sort_keys=True,
                      separators=(",", ":"))
    return hashlib.sha256(npz_bytes + text.encode("utf-8")).hexdigest()


def save(root, key: str, arrays: dict, meta: dict) -> Path:
    """Write the entry atomically (arrays first, the .json that makes it visible last)."""
    npz, meta_path = _paths(Path(root), key)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    meta = {**meta, "key": key, "format": REFERENCE_FORMAT}
    npz.parent.mkdir(parents=True, exist_ok=True)
    with _locked(npz, exclusive=True):
        files.write_bytes(npz, buf.getvalue())
        files.write_json(meta_path, {**meta, "sha256": _digest(buf.getvalue(), meta)})
    return npz
