"""Benchmark: default VIP beyond the paper's task, audited against each task's ground truth.

Trains vip and vip-novgi with the default TrainConfig and VIPConfig (no per-task tuning) on

- the paper's two-agent oscillator, and oscillator chains of 3 and 4 agents, the latter also
  with local observations (each actor sees agents i-1, i, i+1 only) (ground truth:
  discounted LQR where the bound is inactive along the optimal trajectory, trajectory
  optimisation elsewhere), and
- coupled_duffing, a nonlinear two-agent chain whose value is known in closed form
  (analytic.closed_form.CoupledDuffing),

one seed each (--seed), into OUT_DIR/TASK/ALGO/run.pt, and audits every run with
hjbcheck.audit_critic (its defaults: 512 optimal-trajectory states, audit seed 0). Reports the
value, gradient and policy relative L2 errors on those states, the return gap to the optimum
mean V*(x0) and the ground-truth methods used. A complete run already in OUT_DIR is audited
without training again.

Prints the table and writes the section "VIP across tasks"
(benchmarks/results/vip-across-tasks.md).

    .venv/bin/python benchmarks/bench_vip_tasks.py [--seed 111] [--steps 5000] [--jobs 2] \
        [--out-dir runs/bench_vip_tasks]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import torch
from results import code_version, command_line, map_jobs, publish

from hjbcheck import audit_critic, tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import DEFAULT_STEPS, train
from hjbcheck.training.runfile import load_run

SECTION = "VIP across tasks"
ALGOS = ("vip", "vip-novgi")
# label -> (task name, task parameters, [algo] settings other than the defaults)
TASKS = {
    "oscillator (paper, 2 agents)": ("oscillator", {}, {}),
    "oscillator chain, 3 agents": ("oscillator", {"n_agents": 3}, {}),
    "oscillator chain, 4 agents": ("oscillator", {"n_agents": 4}, {}),
    "oscillator chain, 4 agents, local observations": (
        "oscillator", {"n_agents": 4}, {"observation": "local"}),
    "coupled_duffing (nonlinear, closed form)": ("coupled_duffing", {}, {}),
}


def _slug(label: str) -> str:
    name, params, algo = TASKS[label]
    return name + "".join(f"-{k}{v}" for k, v in {**params, **algo}.items())


def train_one(label: str, algo: str, seed: int, steps: int, path: str) -> dict:
    """Train one default run (or keep a complete one); in a worker process with --jobs > 1."""
    torch.set_num_threads(1)
    path = Path(path)
    previous = load_run(path) if path.exists() else None
    if previous is not None and previous.steps == steps:
        return {"trained": "existing run", "time_s": previous.curves["time_s"][-1]}
    path.parent.mkdir(parents=True, exist_ok=True)
    name, params, settings = TASKS[label]
    spec = get_algorithm(algo)
    config = RunConfig(train=TrainConfig(), algo=spec.make_config(settings))
    run = train(tasks.make(name, **params), algo, config, seed=seed, steps=steps, out=path,
                progress=False, force=True)
    return {"trained": "trained", "time_s": run.curves["time_s"][-1]}


def audit_one(path: Path, cache_dir: Path) -> dict:
    run = load_run(path)
    d = audit_critic(run.critic, run.task, policy=run.algo.policy, models=run.algo.models,
                     cache_dir=cache_dir).to_dict()
    return {
        "value": d["value"]["rel_l2"], "gradient": d["gradient"]["rel_l2"],
        "policy": d["policy"]["rel_l2"], "return_gap": d["policy"]["return_gap"],
        "methods": d["ground_truth"]["methods"], "states": d["ground_truth"]["n_states"],
        "verdict": d["verdict"]["pass"], "state_dim": run.task.state_dim,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=111, help="training seed (default 111)")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                        help=f"environment steps per run (default {DEFAULT_STEPS}, the demo's)")
    parser.add_argument("--out-dir", default="runs/bench_vip_tasks",
                        help="where the runs go (default runs/bench_vip_tasks)")
    parser.add_argument("--jobs", type=int, default=1, help="runs trained in parallel (default 1)")
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.jobs < 1:
        parser.error("--steps and --jobs must be >= 1")

    out_dir = Path(args.out_dir)
    load = os.getloadavg()
    code = code_version()
    wall0 = time.perf_counter()
    jobs = [(label, algo, args.seed, args.steps, str(out_dir / _slug(label) / algo / "run.pt"))
            for label in TASKS for algo in ALGOS]
    trained = map_jobs(train_one, jobs, args.jobs)

    rows = []
    for job, t in zip(jobs, trained):
        r = {**audit_one(Path(job[4]), out_dir / "cache"), **t}
        rows.append((job[0], job[1], r))
        print(f"{job[0]} {job[1]}: gradient {r['gradient']:.4f}, value {r['value']:.4f}, "
              f"policy {r['policy']:.4f}, return gap {r['return_gap']:.4f}", flush=True)

    command = command_line(__file__, argv)
    lines = [
        f"## {SECTION}", "",
        f"Command: `{command}`", "",
        (f"Default runs (default TrainConfig and VIPConfig, no per-task tuning; the local "
         "rows set algo.observation = local), seed "
         f"{args.seed}, {args.steps} environment steps each, audited by `hjbcheck.audit_critic` "
         "with its defaults (optimal-trajectory states from each task's initial distribution, "
         "audit seed 0). Errors are relative L2 against the task's ground truth; the return gap "
         "is (mean V*(x0) - J) / |mean V*(x0)| under the task's random dt. Training time is the "
         f"trainer's time_s ({args.jobs} run(s) at a time, 1 torch thread each). Shared 2-core "
         f"machine, load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the start; "
         f"whole benchmark {time.perf_counter() - wall0:.0f} s."), "",
        f"Code: {code}.", "",
        ("| task | state dim | algo | value rel L2 | grad V rel L2 | policy rel L2 | "
         "return gap | audit verdict | ground truth (states) | training time (s) |"),
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for label, algo, r in rows:
        methods = ", ".join(f"{k} {v}" for k, v in r["methods"].items())
        lines.append(f"| {label} | {r['state_dim']} | {algo} | {r['value']:.4f} | "
                     f"{r['gradient']:.4f} | {r['policy']:.4f} | {r['return_gap']:.4f} | "
                     f"{'PASS' if r['verdict'] else 'FAIL'} | {methods} | {r['time_s']:.0f} |")
    text = "\n".join(lines) + "\n"
    publish(SECTION, text, write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
