"""Continuous-time MPE throughput: hjbcheck.tasks.mpe against the raw mpe2 environments.

For each task (mpe-spread, mpe-tag) and each copy count, transitions per second (CPU time) of
`env.step` with a dt drawn per copy from the task's law (U(0.05, 0.15); the batch takes
ceil(max dt / 0.025) = 6 RK4 substeps, each with four evaluations of the contact forces), against the same number of raw
mpe2 parallel environments (continuous actions, upstream's one Euler step of 0.1 s) stepped one
after another in a Python loop, the reference. Writes the section "MPE throughput"
(benchmarks/results/mpe-throughput.md).

    .venv/bin/python benchmarks/bench_mpe.py [--steps 50] [--counts 1 8 64 256]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from results import code_version, command_line, publish
from threadpoolctl import threadpool_limits

from hjbcheck import tasks

SECTION = "MPE throughput"
UPSTREAM = {"mpe-spread": "simple_spread_v4", "mpe-tag": "simple_tag_v4"}


def _ours(name: str, count: int, steps: int) -> float:
    env = tasks.environment(tasks.make(name), 0)
    env.reset(count)
    u = np.random.default_rng(0).uniform(-1, 1, (count, env.action_dim))
    t0 = time.process_time()
    for _ in range(steps):
        env.step(u, env.draw_dt(count))
    return steps * count / (time.process_time() - t0)


def _raw(name: str, count: int, steps: int) -> float:
    import importlib

    module = importlib.import_module(f"mpe2.{UPSTREAM[name]}")
    envs = [module.parallel_env(continuous_actions=True, max_cycles=10 ** 9) for _ in range(count)]
    for k, e in enumerate(envs):
        e.reset(seed=k)
    actions = [{a: e.action_space(a).sample() for a in e.agents} for e in envs]
    t0 = time.process_time()
    for _ in range(steps):
        for e, a in zip(envs, actions):
            e.step(a)
    return steps * count / (time.process_time() - t0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--counts", type=int, nargs="+", default=[1, 8, 64, 256])
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args(argv)
    rows = ["| task | copies | hjbcheck transitions/s | raw mpe2 transitions/s | ratio |",
            "|---|---|---|---|---|"]
    with threadpool_limits(1):
        for name in UPSTREAM:
            for count in args.counts:
                ours, raw = _ours(name, count, args.steps), _raw(name, count, args.steps)
                rows.append(f"| {name} | {count} | {ours:.0f} | {raw:.0f} | {ours / raw:.2f} |")
    text = "\n".join([
        f"## {SECTION}", "",
        f"Command: `{command_line(__file__, argv)}` ({code_version()}; CPU time, one thread).", "",
        "hjbcheck steps every copy by its own dt (U(0.05, 0.15), six RK4 substeps per batch step,",
        "the contact forces at every stage); raw mpe2 takes one Euler step of 0.1 s per",
        "environment, looped over the copies.",
        "The ratio is hjbcheck's rate over the raw one (above 1: faster).", "",
        *rows, ""])
    publish(SECTION, text, write=not args.no_write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
