"""The documentation's indexes stay complete and its links resolve.

benchmarks/README.md lists every benchmark script and every results file; every relative link
(and its #anchor) in the top-level README, docs/, benchmarks/README.md and paper_figs/README.md
points at a file (and a heading) that exists; every dotted hjbcheck name they cite imports;
docs/cli.md names every option of every subcommand; benchmarks/results.py writes each section as
its own file.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
from pathlib import Path

import pytest

from hjbcheck.cli import build_parser

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = ROOT / "benchmarks"
INDEX = BENCHMARKS / "README.md"
LINKED = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md")), INDEX,
          ROOT / "paper_figs" / "README.md"]

_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def _prose(text: str) -> str:
    """The text without fenced code blocks and inline code (links there are not links)."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.MULTILINE | re.DOTALL)
    return re.sub(r"`[^`\n]*`", "", text)


def _anchor(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"`", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.MULTILINE | re.DOTALL)
    return {_anchor(m) for m in re.findall(r"^#+ +(.+?) *#*$", text, flags=re.MULTILINE)}


def broken_links(doc: Path) -> list[str]:
    """The relative links of `doc` whose file (or #anchor in it) does not exist."""
    broken = []
    for target in _LINK.findall(_prose(doc.read_text())):
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
            continue
        file, _, anchor = target.partition("#")
        path = (doc.parent / file).resolve() if file else doc
        if not path.exists():
            broken.append(f"{target} (no such file)")
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            broken.append(f"{target} (no such heading)")
    return broken


def index_rows(index: Path) -> list[str]:
    return [line for line in index.read_text().splitlines() if line.startswith("| `bench_")]


def missing_from_index(index: Path, benchmarks: Path) -> list[str]:
    """Benchmark scripts without a row of their own, and results files no row links to."""
    rows = index_rows(index)
    scripts = {re.match(r"\| `([^`]+)`", row).group(1) for row in rows}  # type: ignore[union-attr]
    linked = {(index.parent / target).resolve()
              for row in rows for target in _LINK.findall(row)}
    missing = [p.name for p in sorted(benchmarks.glob("bench_*.py")) if p.name not in scripts]
    missing += [f"results/{p.name}" for p in sorted((benchmarks / "results").glob("*.md"))
                if p.resolve() not in linked]
    return missing


def test_every_benchmark_script_and_results_file_is_in_the_index():
    assert missing_from_index(INDEX, BENCHMARKS) == []


def test_the_index_check_finds_a_missing_script_and_a_missing_results_file(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "bench_a.py").write_text("")
    (tmp_path / "bench_b.py").write_text("")
    (tmp_path / "results" / "a.md").write_text("## A\n")
    (tmp_path / "results" / "b.md").write_text("## B\n")
    index = tmp_path / "README.md"
    index.write_text("| script | results |\n|---|---|\n| `bench_a.py` | [A](results/a.md) |\n")
    assert missing_from_index(index, tmp_path) == ["bench_b.py", "results/b.md"]


@pytest.mark.parametrize("doc", LINKED, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(doc):
    assert doc.exists()
    assert broken_links(doc) == []


def test_the_link_check_finds_a_missing_file_and_a_missing_heading(tmp_path):
    (tmp_path / "there.md").write_text("# There\n\n## A section\n")
    doc = tmp_path / "doc.md"
    doc.write_text("[ok](there.md) [ok](there.md#a-section) [ok](#top) `[code](gone.md)`\n"
                   "[gone](gone.md) [gone](there.md#no-such-section) [web](https://x.org/y)\n"
                   "# Top\n")
    assert broken_links(doc) == ["gone.md (no such file)",
                                 "there.md#no-such-section (no such heading)"]


def missing_names(text: str) -> list[str]:
    """The dotted names hjbcheck.X.Y in `text` that do not import (schema names like
    hjbcheck.audit/1 are not module names)."""
    missing = []
    for name in sorted(set(re.findall(r"\bhjbcheck(?:\.[A-Za-z_]\w*)+\b(?!/)", text))):
        parts = name.split(".")
        for k in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:k]))
            except ModuleNotFoundError:
                continue
            try:
                for attr in parts[k:]:
                    obj = getattr(obj, attr)
            except AttributeError:
                missing.append(name)
            break
    return missing


@pytest.mark.parametrize("doc", LINKED, ids=lambda p: str(p.relative_to(ROOT)))
def test_the_modules_and_names_the_docs_cite_exist(doc):
    assert missing_names(doc.read_text()) == []


def test_the_name_check_finds_a_moved_module_and_a_missing_name():
    assert missing_names("hjbcheck.audit.read_audit, `hjbcheck.audit/1`, hjbcheck.tasks.") == []
    assert missing_names("hjbcheck.nowhere.thing and hjbcheck.audit.no_such_name") == [
        "hjbcheck.audit.no_such_name", "hjbcheck.nowhere.thing"]


def test_no_document_cites_a_file_that_left_the_repository():
    stale = re.compile(r"paper/vip_paper\.tex|DESIGN\.md|RELIABILITY\.md|RESULTS\.md")
    docs = [*ROOT.glob("*.md"), *(p for d in ("docs", "benchmarks", "paper_figs", "studies")
                                  for p in (ROOT / d).rglob("*.md"))]
    hits = [f"{p.relative_to(ROOT)}: {m.group(0)}" for p in sorted(docs)
            for m in stale.finditer(p.read_text())]
    assert hits == []


def test_the_cli_page_names_every_option_of_every_subcommand():
    page = (ROOT / "docs" / "cli.md").read_text()
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    missing = []
    for name, command in sub.choices.items():
        if f"hjbcheck {name}" not in page:
            missing.append(name)
        for action in command._actions:
            missing += [f"{name} {opt}" for opt in action.option_strings
                        if opt not in ("-h", "--help") and f"`{opt}" not in page]
    assert missing == []


def _results_module():
    spec = importlib.util.spec_from_file_location("bench_results", BENCHMARKS / "results.py")
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


def test_each_section_is_written_as_its_own_file(tmp_path, monkeypatch):
    results = _results_module()
    monkeypatch.setattr(results, "RESULTS_DIR", tmp_path)
    (tmp_path / "other.md").write_text("## Other\n\nkept\n")
    title = "VIP and VIP w/o VGI over seeds"
    results.write_section(title, f"## {title}\n\nA\n\n\n")
    written = tmp_path / "vip-and-vip-w-o-vgi-over-seeds.md"
    assert written.read_text() == f"## {title}\n\nA\n"
    results.write_section(title, f"## {title}\n\nB")
    assert written.read_text() == f"## {title}\n\nB\n"
    assert (tmp_path / "other.md").read_text() == "## Other\n\nkept\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.md", written.name]
    assert results.results_file("make demo").name == "make-demo.md"
    assert results.results_file("Returns on mamujoco-swimmer-2x1").name == \
        "returns-on-mamujoco-swimmer-2x1.md"


def test_every_committed_section_file_is_where_write_section_puts_it():
    results = _results_module()
    for path in sorted((BENCHMARKS / "results").glob("*.md")):
        title = path.read_text().splitlines()[0]
        assert title.startswith("## "), path.name
        assert results.results_file(title[3:]).name == path.name
