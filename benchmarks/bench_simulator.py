"""Simulator throughput on the oscillator chain with N agents, batched vs per-state loops.

For N = 2, 4, 8, 16, 32 it steps a batch of states with hjbcheck.tasks.Simulator (exact
zero-order-hold step: one eigendecomposition per simulator serves every dt) and reports
transitions per second with a dt drawn per state (the training setting) and with one fixed dt,
against two references run in the same process: the same simulator stepping one state per call
(the per-state loop), and the Van Loan block exponential of each state's dt one state at a time
(the form the simulator used before, kept as its reference and fallback). Each rate is the best
of --repeats runs (CPU time), so that other jobs on the machine disturb it less. Writes the
section "Simulator throughput" (benchmarks/results/simulator-throughput.md).

    .venv/bin/python benchmarks/bench_simulator.py [--batch 256] [--steps 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
from results import code_version, command_line, publish
from threadpoolctl import threadpool_limits

from hjbcheck.tasks import Simulator, make
from hjbcheck.tasks.simulator import van_loan

SECTION = "Simulator throughput"
AGENTS = (2, 4, 8, 16, 32)
# The issue 9 targets: batched random-dt steps against the per-state loop at N = 32, and the
# batched rate at N = 2.
TARGET_RATIO, TARGET_RATE = 20.0, 200_000.0


def _best_rate(run, count, repeats):
    """count / (CPU seconds of run()), the best of `repeats` runs."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.process_time()
        run()
        best = min(best, time.process_time() - t0)
    return count / best


def _rates(n, batch, steps, repeats):
    """Transitions/s at N = n agents: batched random dt, batched fixed dt, per-state loop,
    Van Loan per state."""
    task = make("oscillator", n_agents=n)
    sim = Simulator(task, seed=0)
    assert sim.exact_method == "eigen"
    x = sim.reset(batch)
    u = task.clip_action(np.random.default_rng(0).uniform(-5, 5, size=(batch, n)))
    dt = sim.draw_dt(batch)
    loop_count = min(batch, 64)

    def batched(dt_):
        for _ in range(steps):
            sim.step(x, u, dt_)

    def loop():
        for i in range(loop_count):
            sim.step(x[i : i + 1], u[i : i + 1], dt[i : i + 1])

    def reference():
        z = np.concatenate([x, u], axis=1)
        for i in range(loop_count):
            Phi, Psi = van_loan(task, dt[i])
            Phi @ z[i], z[i] @ Psi @ z[i]

    return (_best_rate(lambda: batched(dt), steps * batch, repeats),
            _best_rate(lambda: batched(np.full(batch, 0.05)), steps * batch, repeats),
            _best_rate(loop, loop_count, repeats),
            _best_rate(reference, loop_count, repeats))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    load = os.getloadavg()[0]
    rows = []
    with threadpool_limits(1):
        for n in AGENTS:
            random_dt, fixed_dt, per_state, van = _rates(n, args.batch, args.steps, args.repeats)
            rows.append((n, 2 * n, random_dt, fixed_dt, per_state, van))
            print(f"N={n}: random dt {random_dt:.0f}/s, fixed dt {fixed_dt:.0f}/s,"
                  f" per-state loop {per_state:.0f}/s, Van Loan per state {van:.0f}/s")
    by_n = {r[0]: r for r in rows}
    ratio32 = by_n[32][2] / by_n[32][4]
    rate2 = by_n[2][2]
    lines = [
        f"## {SECTION}",
        "",
        f"Command: `{command_line(__file__, argv)}`",
        "",
        (f"hjbcheck.tasks.Simulator on the oscillator chain (exact ZOH step), batch {args.batch},"
         f" {args.steps} steps, one BLAS thread, CPU time, best of {args.repeats}; {code_version()}."
         f" The machine was loaded: 2 cores shared with other jobs (load average {load:.1f} at"
         " start), so only ratios within this table are meaningful. Random dt: one dt per state"
         " drawn from (0.01, 0.1); fixed dt: dt = 0.05 for all. Per-state loop: the same"
         " random-dt transitions through the same simulator, one state per call (Python overhead"
         " per call dominates). Van Loan per state: one (2k x 2k) block exponential per state's"
         " dt (k = 3N), the form the simulator used before; it stays as the reference and the"
         " fallback for defective dynamics."),
        "",
        ("| agents N | state dim | transitions/s, random dt | transitions/s, fixed dt |"
         " per-state loop /s | Van Loan per state /s | random dt / loop |"
         " random dt / Van Loan |"),
        "|---|---|---|---|---|---|---|---|",
    ]
    lines += [f"| {n} | {d} | {a:.0f} | {b:.0f} | {c:.0f} | {v:.0f} | {a / c:.1f}x | {a / v:.0f}x |"
              for n, d, a, b, c, v in rows]
    lines += [
        "",
        (f"Targets (issue 9): random-dt batched / per-state loop at N = 32 at least"
         f" {TARGET_RATIO:.0f}x: {ratio32:.1f}x ({'met' if ratio32 >= TARGET_RATIO else 'NOT met'});"
         f" at least {TARGET_RATE:.0f} random-dt transitions/s at N = 2: {rate2:.0f}/s"
         f" ({'met' if rate2 >= TARGET_RATE else 'NOT met'})."),
    ]
    publish(SECTION, "\n".join(lines) + "\n\n", write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
