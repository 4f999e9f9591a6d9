"""`hjbcheck groundtruth TASK`: ground truth for states of a task, written to an .npz file.

The states come from the task's initial distribution or its state box; the arrays are
hjbcheck.groundtruth.GroundTruth's (states, value, grad, control, method, valid, status, and
`info`, a JSON string with the task's params() and the settings), written atomically.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from analytic.problem import Problem
from hjbcheck.groundtruth import METHODS, compute
from hjbcheck.support import threads
from hjbcheck.support.errors import UserError
from hjbcheck.support.files import check_writable

__all__ = ["add_arguments", "run"]

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("task", help="task name (hjbcheck.tasks), e.g. oscillator")
    p.add_argument("--states", type=int, required=True, metavar="N", help="number of states")
    p.add_argument("--out", required=True, help="output file (.npz), written atomically")
    p.add_argument("--dist", choices=("initial", "box"), default="initial",
                   help="draw the states from the task's initial distribution (default) or "
                        "uniformly from its state box")
    p.add_argument("--seed", type=int, default=0, help="seed of the state draw (default 0)")
    p.add_argument("--method", choices=METHODS, default="auto",
                   help="ground-truth method (default auto: closed form, else LQR where the "
                        "input bound stays inactive, else trajectory optimisation)")
    p.add_argument("--processes", type=int, default=1,
                   help="worker processes of the trajectory optimisation (default 1)")
    p.add_argument("--task-set", action="append", default=[], metavar="KEY=VALUE",
                   dest="task_sets",
                   help="a task parameter (repeatable), as in hjbcheck train: a TOML value, "
                        "e.g. --task-set rho=0.5 --task-set n_agents=4")
    p.add_argument("--set", action="append", default=[], metavar="[task.]KEY=VALUE", dest="set",
                   help="the same as --task-set (task.KEY=VALUE, as hjbcheck train's --set "
                        "takes it, or KEY=VALUE)")
    threads.add_argument(p)


def _task_overrides(task_sets, sets) -> dict:
    """The task parameters of --task-set KEY=VALUE and --set [task.]KEY=VALUE."""
    from hjbcheck.tasks import (
        options as task_options,  # loads the tasks, which only the command needs
    )
    items = []
    for item in sets:
        section, dot, _ = item.partition("=")[0].strip().partition(".")
        if dot and section != "task":
            raise UserError(f"--set {item!r}: groundtruth takes only task parameters, "
                            "task.KEY=VALUE or KEY=VALUE")
        items.append(item[item.index(".") + 1:] if dot else item)
    params = task_options.parse(task_sets, "--task-set")
    for key, value in task_options.parse(items, "--set").items():
        if key in params:
            raise UserError(f"task parameter {key} is given twice (--task-set and --set)")
        params[key] = value
    return params


def run(args) -> int:
    start = time.perf_counter()
    if args.states < 1:
        raise UserError(f"--states must be >= 1, got {args.states}")
    if args.processes < 1:
        raise UserError(f"--processes must be >= 1, got {args.processes}")
    if args.seed < 0:  # numpy's generators take non-negative seeds only
        raise UserError(f"--seed must be >= 0, got {args.seed}")
    threads.set_threads(args.threads, torch_too=False)
    from hjbcheck.tasks import options as task_options

    params = _task_overrides(args.task_sets, args.set)
    problem = task_options.make_task(args.task, params)
    out = check_writable(args.out)

    if not isinstance(problem, Problem):  # an environment task (MPE) has no analytic truth
        raise UserError(f"task {args.task!r} has no analytic dynamics, so no ground truth")
    rng = np.random.default_rng(args.seed)
    sample = problem.sample_initial if args.dist == "initial" else problem.sample_box
    X = sample(rng, args.states)
    gt = compute(problem, X, method=args.method, processes=args.processes)
    elapsed = time.perf_counter() - start
    gt.info["states"] = {"count": int(args.states), "dist": args.dist, "seed": int(args.seed)}
    gt.info["overrides"] = params
    gt.info["time_s"] = elapsed
    gt.info["threads"] = int(args.threads)
    try:
        gt.to_npz(out)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write ({exc.strerror or exc})") from None

    s = gt.summary()
    counts = ", ".join(f"{k} {c} ({s['valid_by_method'][k]} valid)" for k, c in s["methods"].items())
    print(f"groundtruth {args.task}: {s['n_states']} states ({args.dist}, seed {args.seed}) "
          f"in {elapsed:.2f} s")
    print(f"  methods: {counts}")
    if "trajopt" in gt.info:
        t = gt.info["trajopt"]
        factors = ", ".join(f"{c} at {k}x" for k, c in t["horizon_factors"].items())
        print(f"  trajopt horizon T = {t['horizon']:.4g}: {factors}")
    print(f"  valid: {100 * s['valid_fraction']:.1f}%  ->  {out}")
    return 0
