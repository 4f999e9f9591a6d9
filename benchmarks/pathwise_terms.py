"""The pathwise gradient's stated uncertainty on a run taken apart: the Jacobians' error, the
truncation and 2 standard errors over the repeats, per state, as pathwise.pathwise_gradient
forms them, at the audit's defaults (the first 8 states, 2 repeats, horizon ln(100) / rho).
Prints only (docs/reliability.md, "The environment references on MuJoCo").

    PYTHONPATH=$PWD nice -n 10 .venv/bin/python benchmarks/pathwise_terms.py RUN.pt
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import torch

from hjbcheck import tasks
from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.audit.environment import monte_carlo as mc
from hjbcheck.audit.environment import pathwise as pw
from hjbcheck.audit.environment.writer import DEFAULT_STATES
from hjbcheck.tasks.rollout import TASK_LAW
from hjbcheck.training.runfile import load_run


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    torch.set_num_threads(1)
    np.seterr(all="ignore")
    run = load_run(argv[0])
    env = tasks.environment(run.task, 0)
    policy, jac = policy_of(run.algo), pw.policy_jacobian_of(run.algo, env.u_max)
    states = mc.sample_states(env, policy, DEFAULT_STATES, 0)[:pw.PATHWISE_STATES]
    T = math.log(1 / pw.PATHWISE_TAIL) / env.rho
    t0 = time.process_time()
    runs = [pw._one_rollout(env, policy, jac, states, T, TASK_LAW, r, None)
            for r in range(pw.PATHWISE_REPEATS)]
    print(f"CPU {time.process_time() - t0:.1f} s")
    fine = np.stack([r[0] for r in runs])
    g = fine.mean(axis=0)
    terms = {"jacobians": np.abs(np.mean([r[1] for r in runs], axis=0) - g),
             "truncation": math.exp(-env.rho * T) * np.max([r[2] for r in runs], axis=0)
             / env.rho,
             "2 SE": 2 * fine.std(axis=0, ddof=1) / math.sqrt(len(runs))}
    print("terminated", [r[3].tolist() for r in runs])
    norm = np.linalg.norm(g)
    print(f"||g|| {norm:.4g}", *(f"{k} {np.linalg.norm(v) / norm:.3g}" for k, v in terms.items()))
    for i in range(len(states)):
        n_i = np.linalg.norm(g[i])
        print(i, f"||g_i|| {n_i:.4g}", "repeats", [f"{np.linalg.norm(f[i]):.4g}" for f in fine],
              *(f"{k} {np.linalg.norm(v[i]) / n_i:.3g}" for k, v in terms.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
