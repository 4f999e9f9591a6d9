"""Shared by the benchmarks: the results writer (each benchmark owns one section, written as its
own file benchmarks/results/SLUG.md, and leaves every other file alone), the code version a
result was measured on, and the job runner."""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from hjbcheck.support.files import write_text

RESULTS_DIR = Path(__file__).with_name("results")


def results_file(section: str) -> Path:
    """The file of a section: benchmarks/results/ and the section's title in lower case, each
    run of other characters one hyphen ("VIP time to accuracy" -> vip-time-to-accuracy.md)."""
    return RESULTS_DIR / (re.sub(r"[^a-z0-9]+", "-", section.lower()).strip("-") + ".md")


def write_section(section: str, text: str) -> None:
    """Write `text` (headed `## {section}`) as the section's own results file, atomically,
    replacing what that file held; the other benchmarks' files are left alone.

    The file ends in exactly one newline whatever blank lines `text` ends with.
    """
    path = results_file(section)
    write_text(path, text.rstrip("\n") + "\n")
    print(f"wrote section {section!r} to {path}")


def command_line(script: str, argv=None) -> str:
    """How to rerun a benchmark: `.venv/bin/python benchmarks/SCRIPT ARGS` (argv as given,
    sys.argv[1:] by default), for the section's "Command:" line."""
    args = shlex.join(argv if argv is not None else sys.argv[1:])
    return f".venv/bin/python benchmarks/{Path(script).name} {args}".strip()


def publish(section: str, text: str, write: bool = True) -> None:
    """Print a benchmark's section and, unless write is False (--no-write), write its results
    file."""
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
