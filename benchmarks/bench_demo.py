"""`make demo` end to end, install excluded: on an idle machine and beside one CPU-bound process.

Runs the Makefile's own demo recipe (train, then audit) with the virtual environment taken as
installed (`make -o .venv/.installed`), into a fresh run directory and a fresh, empty
ground-truth cache each time (what a first `make demo` on a clean clone meets): once alone, once
while one other process spins on a CPU. Prints both wall times and their ratio and writes the
section "make demo" (benchmarks/results/make-demo.md). Targets (issue 9): at most 150 s idle
on the 2-core machine, and at most 1.5x that with the other process running.

Run it on an otherwise idle machine (the load average is recorded beside the times):

    .venv/bin/python benchmarks/bench_demo.py                      # the demo as it ships
    .venv/bin/python benchmarks/bench_demo.py --steps 200 --no-write   # a shortened check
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

ROOT = Path(__file__).resolve().parent.parent
SECTION = "make demo"
TARGET_IDLE_S = 150.0
TARGET_RATIO = 1.5


def run_demo(bin_dir: Path, steps: int | None, work: Path, label: str) -> float:
    """Wall seconds of one `make demo` into work/label (its output in work/label.log)."""
    run_dir, cache = work / label / "run", work / label / "cache"
    argv = ["make", "-s", "-C", str(ROOT), "-o", ".venv/.installed", "demo", f"BIN={bin_dir}",
            f"RUN_DIR={run_dir}"] + ([f"STEPS={steps}"] if steps is not None else [])
    log = work / f"{label}.log"
    env = {**os.environ, "HJBCHECK_CACHE": str(cache)}
    with open(log, "w") as fh:
        t0 = time.perf_counter()
        done = subprocess.run(argv, stdout=fh, stderr=subprocess.STDOUT, env=env, check=False)
        seconds = time.perf_counter() - t0
    if done.returncode != 0:
        sys.exit(f"make demo ({label}) failed with status {done.returncode}; see {log}:\n"
                 + "\n".join(log.read_text().splitlines()[-15:]))
    return seconds


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=None,
                   help="STEPS for make demo (default: the Makefile's)")
    p.add_argument("--bin", default=str(Path(sys.executable).parent),
                   help="the virtual environment's bin directory, with hjbcheck in it "
                        "(default: this python's)")
    p.add_argument("--no-write", action="store_true", help="print only; write no results file")
    args = p.parse_args(argv)
    bin_dir = Path(args.bin).resolve()
    if not (bin_dir / "hjbcheck").exists():
        sys.exit(f"--bin {bin_dir}: no hjbcheck there; install the package first (make venv)")

    with tempfile.TemporaryDirectory(prefix="bench-demo-") as tmp:
        work = Path(tmp)
        load_idle = os.getloadavg()[0]
        idle = run_demo(bin_dir, args.steps, work, "idle")
        busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        try:
            loaded = run_demo(bin_dir, args.steps, work, "loaded")
        finally:
            busy.kill()
            busy.wait()

    steps = args.steps if args.steps is not None else "the Makefile's default"
    ratio = loaded / idle
    verdict_ratio = "meets" if ratio <= TARGET_RATIO else "misses"
    if args.steps is not None:
        verdict_idle = f"a shortened demo; the {TARGET_IDLE_S:g} s target is for the full one"
    else:
        verdict_idle = f"{'meets' if idle <= TARGET_IDLE_S else 'misses'} the target " \
                       f"{TARGET_IDLE_S:g} s"
    # A machine busy before the first run measures neither case.
    busy_note = " (not idle: rerun when nothing else runs)" if load_idle > 0.5 else ""
    text = "\n".join([
        f"## {SECTION}",
        "",
        f"Command: `{command_line(__file__, argv)}`",
        (f"Code: {code_version()}; {os.cpu_count()} CPUs, 1-min load average {load_idle:.2f} "
         f"before the first run{busy_note}; STEPS {steps}; install excluded; a fresh ground-truth cache "
         "per run."),
        "",
        "| case | wall time (s) |",
        "|---|---:|",
        f"| idle | {idle:.1f} |",
        f"| one other CPU-bound process | {loaded:.1f} |",
        "",
        (f"Ratio loaded / idle: {ratio:.2f} ({verdict_ratio} the target {TARGET_RATIO:g}); idle "
         f"{idle:.1f} s ({verdict_idle})."),
    ])
    publish(SECTION, text, write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
