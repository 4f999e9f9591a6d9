"""benchmarks/RESULTS.md: each benchmark owns one "## SECTION" and replaces only that one."""

from __future__ import annotations

import re
from pathlib import Path

from hjbcheck.io import write_text

RESULTS = Path(__file__).with_name("RESULTS.md")


def write_section(section: str, text: str) -> None:
    """Replace (or append) the section headed `## {section}` of RESULTS.md with `text`."""
    old = RESULTS.read_text() if RESULTS.exists() else "# Benchmark results\n"
    pattern = re.compile(rf"^## {re.escape(section)}\n.*?(?=^## |\Z)", re.MULTILINE | re.DOTALL)
    if pattern.search(old):
        new = pattern.sub(lambda _: text, old, count=1)
    else:
        new = old.rstrip("\n") + "\n\n" + text
    write_text(RESULTS, new)
