"""Shared by the benchmarks: the RESULTS.md section writer (each benchmark owns one "## SECTION"
and replaces only that one), the code version a result was measured on, and the job runner."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from hjbcheck.support.files import write_text

RESULTS = Path(__file__).with_name("RESULTS.md")


def write_section(section: str, text: str) -> None:
    """Replace (or append) the section headed `## {section}` of RESULTS.md with `text`.

    Sections are separated by one blank line whatever blank lines `text` ends with.
    """
    old = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    pattern = re.compile(rf"^## {re.escape(section)}\n.*?(?=^## |\Z)", re.MULTILINE | re.DOTALL)
    body = text.rstrip("\n") + "\n"
    match = pattern.search(old)
    if match:
        after = old[match.end():]
        new = old[:match.start()] + body + ("\n" if after else "") + after
    else:
        new = old.rstrip("\n") + "\n\n" + body
    write_text(RESULTS, new)
    print(f"wrote section {section!r} of {RESULTS}")


def command_line(script: str, argv=None) -> str:
    """How to rerun a benchmark: `.venv/bin/python benchmarks/SCRIPT ARGS` (argv as given,
    sys.argv[1:] by default), for the section's "Command:" line."""
    args = shlex.join(argv if argv is not None else sys.argv[1:])
    return f".venv/bin/python benchmarks/{Path(script).name} {args}".strip()


def publish(section: str, text: str, write: bool = True) -> None:
    """Print a benchmark's section and, unless write is False (--no-write), put it into
    RESULTS.md."""
    print(text)
    if write:
        write_section(section, text)


def code_version() -> str:
    """The commit the benchmark ran on, and whether the package sources differed from it."""
    root = Path(__file__).resolve().parent.parent

    def git(*args):
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                              check=False).stdout

    head = git("rev-parse", "--short", "HEAD").strip() or "unknown"
    dirty = git("status", "--porcelain", "--", "hjbcheck", "analytic")
    changed = sorted({line[3:] for line in dirty.splitlines() if line.strip()})
    return f"commit {head}" + (f", with uncommitted changes to {', '.join(changed)}"
                               if changed else ", package sources as committed")


def map_jobs(fn, jobs: list[tuple], workers: int) -> list:
    """[fn(*job) for job in jobs], in order; with workers > 1 in that many processes."""
    if workers == 1:
        return [fn(*job) for job in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(fn, *zip(*jobs)))
