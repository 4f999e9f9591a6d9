"""Benchmark: the default `hjbcheck audit` of an oscillator run, ground truth uncached and cached.

Trains a default VIP run on the oscillator (or takes --run), then runs the command twice as a
user would, in a fresh process each time, with an empty ground-truth cache and then with the
cache the first run wrote: wall time of the whole command (start-up, run loading, figures
included) and the time of each part from audit.json. Writes the section "Audit"
(benchmarks/results/audit.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from results import write_section

SECTION = "Audit"



def _hjbcheck(*args) -> tuple[float, subprocess.CompletedProcess]:
    exe = Path(sys.executable).with_name("hjbcheck")
    t0 = time.perf_counter()
    proc = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True,
                          check=False)
    return time.perf_counter() - t0, proc


def _audit(run, out, cache) -> tuple[float, dict]:
    wall, proc = _hjbcheck("audit", run, "--out", out, "--cache-dir", cache)
    if proc.returncode != 0:
        sys.exit(f"hjbcheck audit failed ({proc.returncode}): {proc.stderr.strip()}")
    return wall, json.loads((Path(out) / "audit.json").read_text())


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", default=None,
                        help="an oscillator run file (default: train one with --steps)")
    parser.add_argument("--steps", type=int, default=5000,
                        help="environment steps of the trained run (default 5000, the default)")
    parser.add_argument("--seed", type=int, default=111)
    args = parser.parse_args(argv)

    with tempfile.TemporaryDirectory(prefix="bench_audit_") as tmp:
        tmp = Path(tmp)
        run = args.run
        train_wall = None
        if run is None:
            run = tmp / "run.pt"
            train_wall, proc = _hjbcheck("train", "oscillator", "--algo", "vip", "--seed",
                                         args.seed, "--steps", args.steps, "--out", run,
                                         "--quiet")
            if proc.returncode != 0:
                sys.exit(f"hjbcheck train failed: {proc.stderr.strip()}")
        cache = tmp / "cache"
        load = os.getloadavg()[0]
        cold_wall, cold = _audit(run, tmp / "cold", cache)
        warm_wall, warm = _audit(run, tmp / "warm", cache)
    if cold["ground_truth"]["cache"]["status"] != "miss" or \
            warm["ground_truth"]["cache"]["status"] != "hit":
        sys.exit("the cache did not behave: expected a miss and then a hit")

    parts = [k for k in warm["timings"] if k != "total"]
    lines = [
        f"## {SECTION}", "",
        "Command: `.venv/bin/python benchmarks/bench_audit.py`"
        + (f" (run: `{args.run}`)" if args.run else ""), "",
        "The default audit (`hjbcheck audit RUN.pt --out DIR --cache-dir CACHE`: 512 states per "
        "distribution, 31x31 slice, dt grid 0.01..0.3) of "
        + (f"`{args.run}`" if args.run else
           f"a default VIP run on the oscillator (seed {args.seed}, {args.steps} steps, trained "
           f"in {train_wall:.0f} s)")
        + ", each in a fresh process, on the shared 2-core machine (load average "
        f"{load:.1f} at the start). Wall time of the whole command (start-up, loading, figures) "
        "and the parts from audit.json's timings.", "",
        "| part | uncached (s) | cached (s) |", "|---|---|---|",
    ]
    for k in parts:
        lines.append(f"| {k} | {cold['timings'].get(k, 0):.2f} | {warm['timings'].get(k, 0):.2f} |")
    lines += [
        (f"| total in audit_critic | {cold['timings']['total']:.2f} | "
         f"{warm['timings']['total']:.2f} |"),
        f"| **whole command (wall)** | **{cold_wall:.1f}** | **{warm_wall:.1f}** |", "",
        "Computing the ground truth (first audit of a task and settings): "
        + ", ".join(f"{k} {v:.2f} s" for k, v in cold["ground_truth"]["uncached_cost_s"].items())
        + "; states by method: "
        + ", ".join(f"{k} {v}" for k, v in cold["ground_truth"]["all_states_method"].items())
        + ". The second audit reads it from the cache (target: cached default audit < 30 s: "
        + ("met" if warm_wall < 30 else "NOT met") + ").", "",
        f"Verdict of this run: {'PASS' if warm['verdict']['pass'] else 'FAIL'}"
        + ("" if warm["verdict"]["pass"] else " (" + ", ".join(warm["verdict"]["failed"]) + ")")
        + f"; gradient rel_l2 {warm['gradient']['rel_l2']:.3g}, value rel_l2 "
        f"{warm['value']['rel_l2']:.3g} on the trajectory states.", "",
    ]
    text = "\n".join(lines)
    print(text)
    write_section(SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
