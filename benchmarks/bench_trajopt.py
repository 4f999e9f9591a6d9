"""Benchmark of analytic.trajopt: accuracy against exact LQR, input bounds, scaling with agents.

    .venv/bin/python benchmarks/bench_trajopt.py [--states 400] [--seed 0] [--processes 1]

1. Oscillator, states from the paper's initial distribution (positions uniform in [0.9, 1.1],
   velocities 0), where the bound u_max = 10 is inactive along the whole LQR closed loop
   (checked here by simulating it): trajopt against V = -x'Px, grad V = -2Px, u* = -Kx.
2. Oscillator, states uniform in the box [-1, 1]^4, where u_max is active for many: the saturated
   fraction and how far the constrained V falls below the LQR formula.
3. Oscillator chains of N agents: time per state.

Prints the results and writes them as the section "Trajectory optimisation" of
benchmarks/RESULTS.md (the other sections are left as they are).
"""

from __future__ import annotations

import os

# One BLAS thread (set before numpy loads): on the shared 2-core machine a threaded BLAS makes
# each small matrix product wait for a busy core (batches of 4x4 exponentials took ~1000x longer).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import sys
import time

import numpy as np
import scipy.linalg
from results import write_section

from analytic import trajopt
from hjbcheck.tasks import make

SECTION = "Trajectory optimisation"


def exact_lqr(p):
    """P, K of the discounted LQR from the shifted CARE (independent of trajopt's own)."""
    n = p.state_dim
    P = scipy.linalg.solve_continuous_are(p.A - 0.5 * p.rho * np.eye(n), p.B, p.Q, p.R)
    return P, np.linalg.solve(p.R, p.B.T @ P)


def lqr_peak_control(p, K, X0, dt=1e-3):
    """max_t |K x(t)| per state and input along the LQR closed loop, simulated exactly on a grid."""
    F = p.A - p.B @ K
    decay = np.min(-np.linalg.eigvals(F).real)
    step = scipy.linalg.expm(F * dt).T
    x = X0.copy()
    peak = np.abs(x @ K.T)
    for _ in range(int(20.0 / decay / dt)):
        x = x @ step
        peak = np.maximum(peak, np.abs(x @ K.T))
    return peak


def rel_rows(a, b):
    return np.linalg.norm(a - b, axis=1) / np.linalg.norm(b, axis=1)


def fmt(x, spec=".2e"):
    return format(float(x), spec)


def accuracy_inactive(args, lines):
    p = make("oscillator")
    X0 = p.sample_initial(np.random.default_rng(args.seed), args.states)
    P, K = exact_lqr(p)
    peak = lqr_peak_control(p, K, X0)
    inactive = np.all(peak < p.u_max, axis=1)
    if not inactive.all():
        raise SystemExit("the premise fails: the bound is active for some initial states")
    tic, cpu = time.perf_counter(), time.process_time()
    res = trajopt.solve(p, X0, processes=args.processes)
    wall, cpu = time.perf_counter() - tic, time.process_time() - cpu
    V = -np.einsum("mi,ij,mj->m", X0, P, X0)
    ev = np.abs(res.value - V) / np.abs(V)
    eg = rel_rows(res.grad, -2 * X0 @ P)
    eu = rel_rows(res.control, -X0 @ K.T)
    cold = trajopt.solve(p, X0, warm_start=False)
    lines += [
        (f"### Oscillator (2 agents), {args.states} states from the initial distribution "
         f"(seed {args.seed})"),
        "",
        (f"Bound u_max = 10 inactive along the simulated LQR closed loop: {inactive.mean():.0%} of "
         f"states (largest |u| {peak.max():.2f}). Settings: Radau degree {res.degree}, "
         f"{res.intervals} intervals, horizon T = {res.horizon:.3f}, default tol 1e-10."),
        "",
        "| quantity | median | max |",
        "|---|---|---|",
        f"| relative error of V vs -x'Px | {fmt(np.median(ev))} | {fmt(ev.max())} |",
        f"| relative error of grad V vs -2Px | {fmt(np.median(eg))} | {fmt(eg.max())} |",
        f"| relative error of u*(x0) vs -Kx0 | {fmt(np.median(eu))} | {fmt(eu.max())} |",
        (f"| terminal share of V | {fmt(np.median(res.terminal_share))} | "
         f"{fmt(res.terminal_share.max())} |"),
        f"| IPOPT iterations | {np.median(res.iterations):.0f} | {res.iterations.max()} |",
        (f"| IPOPT iterations, warm_start=False | {np.median(cold.iterations):.0f} | "
         f"{cold.iterations.max()} |"),
        (f"| solve time per state (ms) | {1e3 * np.median(res.solve_time):.1f} | "
         f"{1e3 * res.solve_time.max():.1f} |"),
        (f"| solve time per state, warm_start=False (ms) | "
         f"{1e3 * np.median(cold.solve_time):.1f} | {1e3 * cold.solve_time.max():.1f} |"),
        "",
        (f"ok: {res.ok.mean():.0%}; wall time for the batch (NLP build included, "
         f"processes={args.processes}): {wall:.2f} s; CPU time of this process "
         f"{cpu:.2f} s, {1e3 * cpu / args.states:.1f} ms per state (less sensitive to the "
         "other jobs on the machine; with processes > 1 the workers' CPU is not counted)."),
        "",
    ]


def bounds_active(args, lines):
    p = make("oscillator")
    X0 = p.sample_box(np.random.default_rng(args.seed), args.states)
    P, K = exact_lqr(p)
    peak = lqr_peak_control(p, K, X0)
    at_start = np.any(np.abs(X0 @ K.T) > p.u_max, axis=1)
    along = np.any(peak > p.u_max, axis=1)
    tic = time.perf_counter()
    res = trajopt.solve(p, X0, processes=args.processes)
    wall = time.perf_counter() - tic
    V = -np.einsum("mi,ij,mj->m", X0, P, X0)
    drop = (V - res.value) / np.abs(V)  # >= 0: the bound can only lower the value
    eg = rel_rows(res.grad, -2 * X0 @ P)
    touches = np.any(np.abs(res.u) >= p.u_max * (1 - 1e-6), axis=(1, 2))
    inactive = ~along
    lines += [
        (f"### Oscillator (2 agents), {args.states} states uniform in [-1, 1]^4, u_max = 10 "
         f"(seed {args.seed})"),
        "",
        (f"- LQR law beyond the bound at t = 0: {at_start.mean():.1%}; somewhere along the LQR "
         f"closed loop: {along.mean():.1%}; trajopt control at the bound somewhere: "
         f"{touches.mean():.1%}."),
        (f"- V_trajopt <= V_LQR (within 1e-6 relative) for {np.mean(drop >= -1e-6):.1%}; "
         f"largest (V_LQR - V)/|V_LQR| over all states {fmt(drop.max())}."),
        (f"- Where the LQR law breaks the bound along its loop ({along.sum()} states): "
         f"(V_LQR - V)/|V_LQR| median {fmt(np.median(drop[along]))}, "
         f"p90 {fmt(np.quantile(drop[along], 0.9))}, max {fmt(drop[along].max())}; relative "
         f"grad difference median {fmt(np.median(eg[along]))}, max {fmt(eg[along].max())}."),
        (f"- Where it does not ({inactive.sum()} states): max relative V error vs LQR "
         f"{fmt(np.max(np.abs(drop[inactive])))}, grad {fmt(eg[inactive].max())}."),
        f"- Largest |u| in trajopt's solutions: {np.abs(res.u).max():.9f}.",
        (f"- ok {res.ok.mean():.0%}; IPOPT iterations median {np.median(res.iterations):.0f}, "
         f"max {res.iterations.max()}; solve time per state median "
         f"{1e3 * np.median(res.solve_time):.1f} ms, max {1e3 * res.solve_time.max():.1f} ms; "
         f"batch wall {wall:.2f} s."),
        "",
    ]


def scaling(args, lines):
    lines += [
        "### Scaling with agents (oscillator chain, states from the initial distribution)",
        "",
        ("| agents N | state dim | states | NLP variables | build (s) | solve per state, "
         "median (ms) | max rel. error V | max rel. error grad V | ok |"),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for N, count in ((2, 20), (4, 20), (8, 10), (16, 5), (32, 3)):
        p = make("oscillator", n_agents=N)
        X0 = p.sample_initial(np.random.default_rng(args.seed), count)
        P, _ = exact_lqr(p)
        tic = time.perf_counter()
        res = trajopt.solve(p, X0)
        wall = time.perf_counter() - tic
        build = wall - res.solve_time.sum()
        V = -np.einsum("mi,ij,mj->m", X0, P, X0)
        ev = np.abs(res.value - V) / np.abs(V)
        eg = rel_rows(res.grad, -2 * X0 @ P)
        nvar = p.state_dim + res.intervals * res.degree * (p.state_dim + p.action_dim)
        lines.append(
            f"| {N} | {p.state_dim} | {count} | {nvar} | {build:.2f} | "
            f"{1e3 * np.median(res.solve_time):.1f} | {fmt(ev.max())} | {fmt(eg.max())} | "
            f"{res.ok.mean():.0%} |"
        )
    lines += [
        "",
        ("Build: the batch wall time minus the solve times (NLP construction, the LQR of the "
         "linearisation, the terminal-value check, the ordering)."),
        "",
    ]



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processes", type=int, default=1)
    args = parser.parse_args(argv)
    command = "benchmarks/bench_trajopt.py " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = [
        f"## {SECTION}",
        "",
        f"Command: `.venv/bin/python {command.strip()}`",
        "",
        ("Radau collocation (states and controls at the collocation points, the discounted "
         "reward by the Radau quadrature on the same points), LQR terminal value, IPOPT; the "
         "gradient is the multiplier of the initial-state constraint. Timings on the shared "
         "2-core machine, one process, one BLAS thread, medians (noisy: other jobs run "
         f"beside; load average {os.getloadavg()[0]:.1f} when this run started)."),
        "",
    ]
    print("\n".join(lines), flush=True)
    for part in (accuracy_inactive, bounds_active, scaling):
        start = len(lines)
        part(args, lines)
        print("\n".join(lines[start:]), flush=True)
    text = "\n".join(lines).rstrip("\n") + "\n\n"
    write_section(SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
