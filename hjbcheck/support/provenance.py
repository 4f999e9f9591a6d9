"""Which hjbcheck produced a result: the package version and the git commit of its source.

Recorded in run.pt (hjbcheck.training.runfile.versions) and audit.json, and printed by `hjbcheck --version`.
Only the standard library is imported here, so the command line's --version stays cheap.
"""

from __future__ import annotations

import functools
import importlib.metadata
import subprocess
from pathlib import Path

__all__ = ["NOT_A_CHECKOUT", "source_commit", "version"]

NOT_A_CHECKOUT = "not a git checkout"
# The hjbcheck package (this module is in its support/), whose checkout is reported.
_PACKAGE = Path(__file__).resolve().parents[1]


def version() -> str:
    """The installed distribution's version, or "unknown" when hjbcheck is not installed."""
    try:
        return importlib.metadata.version("hjbcheck")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@functools.cache
def source_commit() -> str:
    """The commit of the git checkout the hjbcheck package is imported from.

    "commit <sha>", with ", modified" when hjbcheck/ or analytic/ differ from it; "not a git
    checkout" when the package's files are not tracked by a git work tree (an installed wheel,
    a copy, or no git program).
    """

    def git(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(["git", *args], cwd=_PACKAGE, capture_output=True, text=True,
                              check=False, timeout=10)

    try:
        # Tracked, not merely inside some repository (a virtual environment can be).
        if git("ls-files", "--error-unmatch", "__init__.py").returncode != 0:
            return NOT_A_CHECKOUT
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return NOT_A_CHECKOUT
        status = git("status", "--porcelain", "--untracked-files=no", "--", ".", "../analytic")
    except (OSError, subprocess.SubprocessError):
        return NOT_A_CHECKOUT
    modified = ", modified" if status.stdout.strip() else ""
    return f"commit {head.stdout.strip()}{modified}"
