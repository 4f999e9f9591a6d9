"""Simulator throughput on the oscillator chain with N agents, batched vs a per-state loop.

For N = 2, 4, 8, 16, 32 it steps a batch of states with hjbcheck.tasks.Simulator (exact
zero-order-hold step: one block matrix exponential per distinct dt) and reports transitions per
second with a dt drawn per state (the training setting) and with one fixed dt, against the same
transitions stepped one state at a time in a Python loop (the reference). Writes the section
"Simulator throughput" of benchmarks/RESULTS.md.

    .venv/bin/python benchmarks/bench_simulator.py [--batch 256] [--steps 20]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from results import write_section
from threadpoolctl import threadpool_limits

from hjbcheck.tasks import Simulator, make

SECTION = "Simulator throughput"
AGENTS = (2, 4, 8, 16, 32)


def _rate(sim, x, u, dt, steps):
    """Transitions per second of `steps` batched steps (CPU time, less sensitive to load)."""
    t0 = time.process_time()
    for _ in range(steps):
        sim.step(x, u, dt)
    return steps * x.shape[0] / (time.process_time() - t0)


def _loop_rate(sim, x, u, dt, count):
    """The reference: the first `count` states stepped one at a time."""
    t0 = time.process_time()
    for i in range(count):
        sim.step(x[i : i + 1], u[i : i + 1], None if dt is None else dt[i : i + 1])
    return count / (time.process_time() - t0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args(argv)
    rows = []
    with threadpool_limits(1):
        for n in AGENTS:
            task = make("oscillator", n_agents=n)
            sim = Simulator(task, seed=0)
            x = sim.reset(args.batch)
            u = np.random.default_rng(0).uniform(-5, 5, size=(args.batch, task.action_dim))
            fixed = np.full(args.batch, 0.05)
            random_dt = _rate(sim, x, u, None, args.steps)
            fixed_dt = _rate(sim, x, u, fixed, args.steps)
            loop = _loop_rate(sim, x, u, None, min(args.batch, 64))
            rows.append((n, 2 * n, random_dt, fixed_dt, loop, random_dt / loop))
            print(f"N={n}: random dt {random_dt:.0f}/s, fixed dt {fixed_dt:.0f}/s, loop {loop:.0f}/s")
    command = "benchmarks/bench_simulator.py " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = [
        f"## {SECTION}",
        "",
        f"Command: `.venv/bin/python {command.strip()}`",
        "",
        (f"hjbcheck.tasks.Simulator on the oscillator chain (exact ZOH step), batch {args.batch},"
         f" {args.steps} steps, one BLAS thread, CPU time (load average at start"
         f" {os.getloadavg()[0]:.1f} on the shared 2-core machine). Random dt: one dt per state"
         " drawn from (0.01, 0.1), so one matrix exponential per state; fixed dt: one per step."
         " Loop: the same random-dt transitions one state per call."),
        "",
        ("| agents N | state dim | transitions/s, random dt | transitions/s, fixed dt |"
         " transitions/s, per-state loop | batched / loop |"),
        "|---|---|---|---|---|---|",
    ]
    lines += [f"| {n} | {d} | {a:.0f} | {b:.0f} | {c:.0f} | {r:.1f}x |" for n, d, a, b, c, r in rows]
    write_section(SECTION, "\n".join(lines) + "\n\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
