"""LQR scaling: CARE and bound-validity times for the oscillator chain with N agents.

For N = 2, 4, 8, 16, 32 (state dimension 2N, N inputs, rho 0.95, u_max 10) it times
analytic.lqr.solve (input checks, PBH test, CARE, residuals; scipy's bare
solve_continuous_are beside it) and analytic.lqr.bound_validity on states from the initial
distribution and uniform in the box, and prints the results and writes them as the section
"LQR scaling" (benchmarks/results/lqr-scaling.md).

    .venv/bin/python benchmarks/bench_lqr.py [--states 1000] [--seed 0]

BLAS is limited to one thread (threadpoolctl), as in hjbcheck.groundtruth.compute: the matrices
are small, and on the shared machine extra BLAS threads only wait for each other.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import scipy.linalg
from results import write_section
from threadpoolctl import threadpool_limits

from analytic import lqr
from hjbcheck.tasks import make

SECTION = "LQR scaling"
AGENTS = (2, 4, 8, 16, 32)


def _timed(fn, min_time=0.2, max_repeats=50):
    """Median CPU and wall seconds of fn() over repeats that fill about min_time seconds of CPU;
    returns (cpu, wall, last result)."""
    cpu, wall = [], []
    while len(cpu) < max_repeats and (len(cpu) < 3 or sum(cpu) < min_time):
        c0, w0 = time.process_time(), time.perf_counter()
        result = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return float(np.median(cpu)), float(np.median(wall)), result


def _bound_row(sol, X, u_max):
    cpu, wall, bv = _timed(lambda: lqr.bound_validity(sol, X, u_max), min_time=0.0, max_repeats=3)
    at_start = np.any(np.abs(sol.control(X)) > u_max, axis=1)
    return {
        "cpu": cpu,
        "wall": wall,
        "steps": bv.steps,
        "dt": bv.dt,
        "valid": bv.valid.mean(),
        "at_start": at_start.mean(),
        "later": (np.isfinite(bv.first_violation_time) & ~at_start).mean(),
        "undetermined": bv.undetermined.mean(),
        "max_u": bv.max_abs_u.max(),
    }


def measure(n_agents: int, states: int, seed: int) -> dict:
    task = make("oscillator", n_agents=n_agents)
    A_s = task.A - 0.5 * task.rho * np.eye(task.state_dim)
    sol = lqr.solve_problem(task)
    rng = np.random.default_rng(seed)
    return {
        "N": n_agents,
        "n": task.state_dim,
        "solve": _timed(lambda: lqr.solve_problem(task))[:2],
        "scipy": _timed(lambda: scipy.linalg.solve_continuous_are(A_s, task.B, task.Q, task.R))[:2],
        "residual": sol.care_residual,
        "slowest": float(np.max(sol.closed_loop_eigs_unshifted.real)),
        "initial": _bound_row(sol, task.sample_initial(rng, states), task.u_max),
        "box": _bound_row(sol, task.sample_box(rng, states), task.u_max),
    }



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--states", type=int, default=1000, help="states per distribution")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    argv = sys.argv[1:] if argv is None else argv
    command = " ".join([".venv/bin/python benchmarks/bench_lqr.py", *argv])
    rows = []
    for n_agents in AGENTS:
        with threadpool_limits(limits=1, user_api="blas"):
            rows.append(measure(n_agents, args.states, args.seed))
        r = rows[-1]
        print(f"N={r['N']:2d}: solve {1e3 * r['solve'][0]:.2f} ms (scipy {1e3 * r['scipy'][0]:.2f} ms) "
              f"CPU, residual {r['residual']:.1e}; bound validity {r['initial']['cpu']:.3f} s "
              f"(initial), {r['box']['cpu']:.3f} s (box) CPU", flush=True)

    lines = [
        f"## {SECTION}",
        "",
        f"Command: `{command}`",
        "",
        ("Oscillator chain with N agents (state dimension 2N, rho 0.95, u_max 10). `solve` is "
         "analytic.lqr.solve (input checks, PBH stabilisability test, CARE of (A - rho/2 I, B), "
         "residuals, closed-loop eigenvalues); `scipy` is solve_continuous_are alone. Medians of "
         "CPU time (process time) and wall time on the shared 2-core machine; wall times are "
         "noisy because other jobs run beside. BLAS limited to one thread (threadpoolctl)."),
        "",
        "| agents N | state dim | solve CPU (ms) | solve wall (ms) | scipy CARE CPU (ms) | CARE residual | max Re eig(A-BK) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['N']} | {r['n']} | {1e3 * r['solve'][0]:.2f} | {1e3 * r['solve'][1]:.2f} | "
                     f"{1e3 * r['scipy'][0]:.2f} | {r['residual']:.1e} | {r['slowest']:.3f} |")
    lines += [
        "",
        (f"`bound_validity` on {args.states} states per distribution (seed {args.seed}): the "
         "closed loop propagated with one fused matrix product per grid step (the step map "
         "expm((A-BK) dt), default dt = 0.05/||A-BK||), Taylor margins between grid points, the "
         "tail certified by a Lyapunov ellipsoid. Times are medians of 3 calls and include the "
         "Lyapunov solve and the step map. Columns: fraction valid, violating at t = 0, violating "
         "only later, undetermined; grid steps until every state was decided and its max |u| "
         "final (violating states run on until their maximum is certified, hence more steps on "
         "the box)."),
        "",
        "| agents N | states from | CPU (s) | wall (s) | dt | steps | valid | violate at t=0 | violate later | undetermined | largest max_t abs(u) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        for dist in ("initial", "box"):
            b = r[dist]
            lines.append(
                f"| {r['N']} | {dist} | {b['cpu']:.3f} | {b['wall']:.3f} | {b['dt']:.2e} | "
                f"{b['steps']} | {100 * b['valid']:.1f}% | {100 * b['at_start']:.1f}% | "
                f"{100 * b['later']:.1f}% | {100 * b['undetermined']:.1f}% | {b['max_u']:.2f} |"
            )
    text = "\n".join(lines) + "\n"
    print()
    print(text)
    write_section(SECTION, text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
