"""Benchmark of analytic.trajopt: accuracy against exact LQR, input bounds, scaling with agents.

    .venv/bin/python benchmarks/bench_trajopt.py [--states 400] [--seed 0] [--processes 1]
        [--baseline 966270f] [--repeats 2] [--no-write]

1. Oscillator, states from the paper's initial distribution (positions uniform in [0.9, 1.1],
   velocities 0), where the bound u_max = 10 is inactive along the whole LQR closed loop
   (checked here by simulating it): trajopt against V = -x'Px, grad V = -2Px, u* = -Kx.
2. Oscillator, states uniform in the box [-1, 1]^4, where u_max is active for many: the saturated
   fraction and how far the constrained V falls below the LQR formula.
3. Oscillator chains of N agents: time per state.
4. Before and after the issue 9 speed-up (N = 2, 8, 32): analytic/trajopt.py as of --baseline
   (read from git) against the working tree's, on the same states in the same process,
   alternating, best of --repeats.

Prints the results and writes them as the section "Trajectory optimisation"
(benchmarks/results/trajectory-optimisation.md).
"""

from __future__ import annotations

import os

# One BLAS thread (set before numpy loads): on the shared 2-core machine a threaded BLAS makes
# each small matrix product wait for a busy core (batches of 4x4 exponentials took ~1000x longer).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.linalg
from results import code_version, command_line, publish

from analytic import trajopt
from hjbcheck.tasks import make

SECTION = "Trajectory optimisation"
# main just before the NLP and solver settings of analytic/trajopt.py were sped up (issue 9)
BASELINE = "966270f"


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


def baseline_trajopt(commit: str):
    """analytic/trajopt.py as of `commit`, imported as the module trajopt_baseline (it uses the
    working tree's other modules)."""
    root = Path(__file__).resolve().parent.parent
    source = subprocess.run(["git", "show", f"{commit}:analytic/trajopt.py"], cwd=root,
                            capture_output=True, text=True, check=True).stdout
    path = Path(tempfile.mkdtemp(prefix="trajopt-baseline-")) / "trajopt_baseline.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location("trajopt_baseline", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[module.__name__] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def _timed(module, p, X0):
    """One module's solve on the batch: the result, the CPU seconds of its IPOPT solves (the
    transcription's solve method, timed here), and those of the rest of the call (the NLP and
    solver build, mostly)."""
    solves = []
    solve = module._Transcription.solve

    def timed(self, x0, guess):
        self.warm  # noqa: B018 (the warm-start solver is built on first use: not a solve)
        cpu = time.process_time()
        out = solve(self, x0, guess)
        solves.append(time.process_time() - cpu)
        return out

    module._Transcription.solve = timed
    try:
        cpu = time.process_time()
        res = module.solve(p, X0)
        total = time.process_time() - cpu
    finally:
        module._Transcription.solve = solve
    return res, sum(solves), total - sum(solves)


def before_after(args, lines):
    old = baseline_trajopt(args.baseline)
    lines += [
        f"### Before and after (issue 9): analytic/trajopt.py at {args.baseline} vs now",
        "",
        ("Same states (oscillator chain, initial distribution, seed "
         f"{args.seed}), same process, the two versions alternating, best of {args.repeats}."
         " Solve wall: the median over states of the wall time of each state's IPOPT solve"
         " (NLP build excluded, as in the scaling table; inflated by the machine's load). Solve"
         " CPU: the process time of the IPOPT solves (warm-start attempts included) per state,"
         " which the load inflates much less. Build CPU: the rest of the `solve` call (NLP and"
         " solvers). Errors: max relative error of V and grad V against the discounted LQR."),
        "",
        ("| agents N | states | solve wall before / after (ms) | ratio |"
         " solve CPU before / after (ms) | ratio | build CPU before / after (s) |"
         " IPOPT iterations before / after (median) | max rel. error V before / after |"
         " grad V before / after |"),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for N, count in ((2, 20), (8, 10), (32, 3)):
        p = make("oscillator", n_agents=N)
        X0 = p.sample_initial(np.random.default_rng(args.seed), count)
        P, _ = exact_lqr(p)
        V, G = -np.einsum("mi,ij,mj->m", X0, P, X0), -2 * X0 @ P
        runs = {"before": [], "after": []}
        for _ in range(args.repeats):
            for label, module in (("before", old), ("after", trajopt)):
                runs[label].append(_timed(module, p, X0))
        # best of the repeats: the run with the smallest median solve time; the smallest CPU
        (rb, wb), (ra, wa) = (min(((r, np.median(r.solve_time)) for r, _, _ in runs[label]),
                                  key=lambda pair: pair[1]) for label in ("before", "after"))
        (cb, bb), (ca, ba) = (
            (min(solves / count for _, solves, _ in runs[label]),
             min(build for _, _, build in runs[label])) for label in ("before", "after"))
        lines.append(
            f"| {N} | {count} | {1e3 * wb:.1f} / {1e3 * wa:.1f} | {wb / wa:.1f}x |"
            f" {1e3 * cb:.1f} / {1e3 * ca:.1f} | {cb / ca:.1f}x | {bb:.2f} / {ba:.2f} |"
            f" {np.median(rb.iterations):.0f} / {np.median(ra.iterations):.0f} |"
            f" {fmt(np.max(np.abs(rb.value - V) / np.abs(V)))} /"
            f" {fmt(np.max(np.abs(ra.value - V) / np.abs(V)))} |"
            f" {fmt(rel_rows(rb.grad, G).max())} / {fmt(rel_rows(ra.grad, G).max())} |"
        )
        print(lines[-1], flush=True)
    lines.append("")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--baseline", default=BASELINE,
                        help="the commit of analytic/trajopt.py to compare against")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    lines = [
        f"## {SECTION}",
        "",
        f"Command: `{command_line(__file__, argv)}`",
        "",
        ("Radau collocation (states and controls at the collocation points, the discounted "
         "reward by the Radau quadrature on the same points), LQR terminal value, IPOPT; the "
         "gradient is the multiplier of the initial-state constraint. Timings on the shared "
         "2-core machine, one process, one BLAS thread, medians; 1-min load average "
         f"{os.getloadavg()[0]:.1f} when this run started (other jobs inflate wall times; the "
         f"ratios within one table are what counts). {code_version()}."),
        "",
    ]
    print("\n".join(lines), flush=True)
    for part in (accuracy_inactive, bounds_active, scaling, before_after):
        start = len(lines)
        part(args, lines)
        print("\n".join(lines[start:]), flush=True)
    publish(SECTION, "\n".join(lines).rstrip("\n") + "\n\n", write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
