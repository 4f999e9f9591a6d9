"""How many rollouts the environment audit's gradient references need on mpe-spread: the value's,
the pathwise gradient's and the finite differences' stated uncertainty, and the agreement of the
two gradients per state (pathwise.agreement), for the fixed-assignment PD law
(hjbcheck.tasks.scripted) and for a trained run, at fixed repeats and at "auto"
(hjbcheck.audit.environment.repeats). Writes the section "Gradient repeats on mpe-spread"
(benchmarks/results/gradient-repeats-on-mpe-spread.md).

    .venv/bin/python benchmarks/bench_gradient_repeats.py [RUN.pt ...] [--states 16]
        [--repeats 8,auto]

Each policy is audited at the first --states of the audit's 32 states
(monte_carlo.sample_states, seed 0), under the task's own dt law (U(0.05, 0.15) per step). The
PD law's Jacobian is by central differences of the law (it is piecewise linear: exact away from
its clip's kinks); a run's by autograd (pathwise.policy_jacobian_of).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from results import code_version, command_line, publish

from hjbcheck import tasks
from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.audit.environment import monte_carlo as mc
from hjbcheck.audit.environment import pathwise as pw
from hjbcheck.audit.environment import return_differences as rd
from hjbcheck.tasks.scripted import scripted_policy

SECTION = "Gradient repeats on mpe-spread"


def _difference_jacobian(policy, h: float = 1e-7):
    def jacobian(x, dt):
        n = x.shape[1]
        cols = [(policy(x + h * e, dt) - policy(x - h * e, dt)) / (2 * h) for e in np.eye(n)]
        return np.stack(cols, axis=2)
    return jacobian


def _rel(u, g) -> float:
    return float(np.linalg.norm(u) / np.linalg.norm(g))


def _measure(name, env, policy, jac, states, repeats) -> list[str]:
    rows = []
    t0 = time.perf_counter()
    value = mc.monte_carlo_value(env, policy, states, repeats=None, seed=0)
    t_v = time.perf_counter() - t0
    for r in repeats:
        count = None if r == "auto" else int(r)
        t0 = time.perf_counter()
        p = pw.pathwise_gradient(env, policy, jac, states, repeats=count, seed=0,
                                 tail_tolerance=pw.PATHWISE_TAIL)
        t_p = time.perf_counter() - t0
        t0 = time.perf_counter()
        f = rd.finite_difference_gradient(env, policy, states, repeats=count, seed=0)
        t_f = time.perf_counter() - t0
        match = pw.agreement(p, f)
        keep = ~p.terminated
        rows.append(
            f"| {name} | {r} | {_rel(value.uncertainty, value.value):.4f} ({value.repeats}, "
            f"{t_v:.0f} s) | {_rel(p.uncertainty[keep], p.grad[keep]):.3f} (2 SE "
            f"{_rel(2 * p.standard_error[keep], p.grad[keep]):.3f}, bounds "
            f"{_rel(p.bound[keep], p.grad[keep]):.3f}; {p.repeats.max()} / "
            f"{p.repeats.mean():.3g}, {t_p:.0f} s) | {_rel(f.uncertainty, f.grad):.3f} (2 SE "
            f"{_rel(2 * f.standard_error, f.grad):.3f}, bounds {_rel(f.bound, f.grad):.3f}; "
            f"{f.repeats.max()} / {f.repeats.mean():.3g}, {t_f:.0f} s) | {match['within']} of "
            f"{match['states']} | {match['rel_l2_difference']:.3f} |")
        print(rows[-1], flush=True)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="*", help="trained mpe-spread runs")
    parser.add_argument("--states", type=int, default=16, help="states (default 16)")
    parser.add_argument("--repeats", default="8,auto",
                        help="comma-separated gradient repeats, counts or auto (default 8,auto)")
    parser.add_argument("--no-pd", action="store_true", help="leave the PD law out")
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    np.seterr(all="ignore")
    repeats = [r.strip() for r in args.repeats.split(",") if r.strip()]
    policies = []
    if not args.no_pd:
        task = tasks.make("mpe-spread")
        pd = scripted_policy(task).policy
        policies.append(("fixed-assignment PD", task, pd, _difference_jacobian(pd)))
    for path in args.runs:
        from hjbcheck.training.runfile import load_run

        run = load_run(path)
        env = tasks.environment(run.task, 0)
        policies.append((f"{run.algo_name} {path}", run.task, policy_of(run.algo),
                         pw.policy_jacobian_of(run.algo, env.u_max)))
    rows = []
    for name, task, policy, jac in policies:
        env = tasks.environment(task, 0)
        states = mc.sample_states(env, policy, 32, 0)[:args.states]
        rows += _measure(name, env, policy, jac, states, repeats)
    text = "\n".join([
        f"## {SECTION}", "",
        f"Command: `{command_line(__file__, argv)}` ({code_version()}).", "",
        (f"At the first {args.states} of the audit's 32 states (seed 0), under the task's dt "
         "law; wall seconds on the shared 2-core machine at nice 10 beside other sessions' "
         "jobs. Each uncertainty is ||u|| / ||g|| over the states (L2 over states and "
         "coordinates), with its sampling part (2 SE) and its bounds (pathwise: Jacobians + "
         "truncation; finite differences: step + truncation), then the rollouts per state "
         "(most / mean) and the time. The value's is at --mc-repeats auto (its rollouts per "
         "state). Agreement: states where ||g_pw - g_fd|| <= ||b_pw|| + ||b_fd|| + "
         "2 sqrt(||s_pw||^2 + ||s_fd||^2) (pathwise.AGREEMENT_CRITERION)."), "",
        ("| policy | gradient repeats | value uncertainty (rollouts, s) | pathwise uncertainty "
         "| finite-difference uncertainty | agree | relative L2 difference |"),
        "|---|---|---|---|---|---|---|", *rows, ""])
    publish(SECTION, text, write=not args.no_write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
