"""Benchmark: peak memory (maximum resident set size) of `hjbcheck groundtruth` and
`hjbcheck audit` on many states, against the same commands of a baseline commit.

Trains a tiny VIP run on the oscillator without input bound (`--task-set u_max=none`: LQR
ground truth everywhere, so the states' count and not IPOPT sets the cost), then runs, each in a
fresh process, `hjbcheck groundtruth oscillator --states N --dist box --task-set u_max=none` and
`hjbcheck audit RUN --states N --no-cache` for each N of --states. The peak RSS of each process
comes from os.wait4 (the kernel's ru_maxrss of that child alone). With --baseline COMMIT the
same commands also run on that commit's package sources (`git archive`, put first on
PYTHONPATH), in the same session on the same machine, and the table gives the ratios. Writes
the section "Memory" (benchmarks/results/memory.md).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results import code_version, command_line, publish

SECTION = "Memory"
ROOT = Path(__file__).resolve().parent.parent


def _measure(argv: list[str], source: Path) -> tuple[float, float]:
    """(peak RSS in MB, wall seconds) of `python -m hjbcheck.cli ARGV` on the sources at source."""
    env = dict(os.environ, PYTHONPATH=str(source))
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "hjbcheck.cli", *argv], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    assert proc.stderr is not None
    err = proc.stderr.read()
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):  # 1: the audit's verdict failed, which is no error here
        sys.exit(f"{' '.join(argv)} failed ({proc.returncode}): {err.strip()}")
    return usage.ru_maxrss / 1024.0, wall  # ru_maxrss is in KiB on Linux


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", default="1024,100000",
                        help="comma-separated state counts (default 1024,100000)")
    parser.add_argument("--baseline", default=None,
                        help="a commit whose sources run the same commands (e.g. main~3)")
    parser.add_argument("--no-write", action="store_true", help="print, write no results file")
    args = parser.parse_args(argv)
    counts = [int(s) for s in args.states.split(",")]

    with tempfile.TemporaryDirectory(prefix="bench_memory_") as tmp:
        tmp_path = Path(tmp)
        sources = {"this": ROOT}
        if args.baseline:
            base = tmp_path / "baseline"
            base.mkdir()
            archive = subprocess.run(["git", "archive", args.baseline], cwd=ROOT,
                                     capture_output=True, check=True).stdout
            subprocess.run(["tar", "-x", "-C", str(base)], input=archive, check=True)
            sources["baseline"] = base
        run = tmp_path / "run.pt"
        _measure(["train", "oscillator", "--algo", "vip", "--steps", "60", "--task-set",
                  "u_max=none", "--out", str(run), "--quiet"], ROOT)
        load = os.getloadavg()[0]
        rows = []
        for n in counts:
            commands = {
                "groundtruth": ["groundtruth", "oscillator", "--states", str(n), "--dist", "box",
                                "--task-set", "u_max=none", "--out", str(tmp_path / "gt.npz")],
                "audit": ["audit", str(run), "--states", str(n), "--no-cache", "--out",
                          str(tmp_path / "audit")],
            }
            for name, cmd in commands.items():
                peak = {label: _measure(cmd, src) for label, src in sources.items()}
                rows.append((name, n, peak))

    header = "| command | states | peak RSS (MB) | wall (s) |"
    rule = "|---|---|---|---|"
    if args.baseline:
        header = ("| command | states | peak RSS (MB) | baseline peak RSS (MB) | ratio | wall (s) "
                  "| baseline wall (s) |")
        rule = "|---|---|---|---|---|---|---|"
    lines = [f"## {SECTION}", "", f"Command: `{command_line(__file__, argv)}` ({code_version()}"
             + (f"; baseline: commit {args.baseline}" if args.baseline else "") + ")", "",
             ("Peak resident memory of each command in a fresh process (os.wait4's ru_maxrss), on "
              f"the shared 2-core machine (load average {load:.1f} at the start): `hjbcheck "
              "groundtruth oscillator --states N --dist box --task-set u_max=none` and `hjbcheck "
              "audit RUN --states N --no-cache` (N states per distribution) of a 60-step VIP run "
              "on that task. About 285 MB of an audit's peak is the imported libraries (torch, "
              "CasADi, scipy, matplotlib)."), "", header, rule]
    for name, n, peak in rows:
        mb, wall = peak["this"]
        if args.baseline:
            b_mb, b_wall = peak["baseline"]
            lines.append(f"| {name} | {n} | {mb:.0f} | {b_mb:.0f} | {mb / b_mb:.2f} | "
                         f"{wall:.1f} | {b_wall:.1f} |")
        else:
            lines.append(f"| {name} | {n} | {mb:.0f} | {wall:.1f} |")
    publish(SECTION, "\n".join(lines) + "\n", write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
