"""Benchmark: the torchrl baselines (MAPPO, MATD3, a library MADDPG) against the hand-written MADDPG.

Two results files, benchmarks/results/torchrl-baselines-throughput.md and
library-maddpg-against-the-hand-written-one.md (the baselines extra must be installed):

- "torchrl baselines throughput": in one process and one torch thread, each method trains
  `--throughput-steps` environment steps on the oscillator with its default settings
  (hjbcheck.training.loop.train); reported are the trainer's environment steps, updates and gradient
  steps per second of its time_s, and the cost of one update on a fixed replay batch (off-policy
  methods; median of `--repeats` timed blocks), each as a ratio to the hand-written MADDPG's
  measured in the same process (the methods alternate, block by block).
- "Library MADDPG against the hand-written one": default runs (5000 steps) of maddpg and
  maddpg-torchrl (and any other `--algos`) for each seed, audited as benchmarks/
  bench_vip_seeds.py audits (its train_one and audit_one).

    .venv/bin/python benchmarks/bench_torchrl_baselines.py [--seeds 111,112,113] \
        [--algos maddpg,maddpg-torchrl] [--steps 5000] [--out-dir runs/bench_torchrl] \
        [--throughput-steps 600] [--repeats 5] [--skip-seeds] [--no-write]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bench_vip_seeds import METRICS, _num, _stats, audit_one, run_path, train_one
from results import code_version, command_line, publish

from hjbcheck import tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train

THROUGHPUT = "torchrl baselines throughput"
SEEDS = "Library MADDPG against the hand-written one"
METHODS = ("maddpg", "maddpg-torchrl", "matd3", "mappo")
REFERENCE = "maddpg"


def _gradient_steps(name: str, config, updates: int) -> int:
    """Gradient steps of `updates` updates: MAPPO's are epochs x minibatches of a rollout."""
    if name == "mappo":
        return updates * config.epochs * -(-config.replay_size // config.batch_size)
    return updates


def _replay_batch(task, count: int, dt: float) -> dict:
    rng = np.random.default_rng(0)
    x = task.sample_box(rng, count)
    u = task.clip_action(rng.normal(0.0, 3.0, size=(count, task.action_dim)))
    s = tasks.Simulator(task).step(x, u, np.full(count, dt))
    raw = {"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward, "x_next": s.x_next,
           "dt": np.full(count, dt)}
    return {k: torch.as_tensor(np.asarray(v), dtype=torch.get_default_dtype())
            for k, v in raw.items()}


def throughput(steps: int, repeats: int) -> dict:
    task = tasks.make("oscillator")
    rows: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in METHODS:
            spec = get_algorithm(name)
            config = RunConfig(train=TrainConfig(), algo=spec.make_config())
            run = train(task, name, config, seed=0, steps=steps, out=Path(tmp) / f"{name}.pt",
                        progress=False)
            time_s = run.curves["time_s"][-1]
            updates = run.algo.updates
            rows[name] = {"steps_s": steps / time_s, "updates_s": updates / time_s,
                          "grad_s": _gradient_steps(name, config.algo, updates) / time_s,
                          "updates": updates, "update_ms": []}
    # One update on a fixed batch, the off-policy methods alternating block by block.
    off = [n for n in METHODS if n != "mappo"]
    algos = {}
    for name in off:
        spec = get_algorithm(name)
        algos[name] = spec.build(task, spec.make_config(), seed=0)
    batch = _replay_batch(task, 256, algos[REFERENCE].requirements.training_dt)
    block = 50
    for name in off:  # warm-up
        for k in range(5):
            algos[name].update(batch, k)
    for _ in range(repeats):
        for name in off:
            t0 = time.perf_counter()
            for k in range(block):
                algos[name].update(batch, k)
            rows[name]["update_ms"].append(1e3 * (time.perf_counter() - t0) / block)
    for row in rows.values():
        row["update_ms"] = statistics.median(row["update_ms"]) if row["update_ms"] else None
    return rows


def _throughput_section(command, rows, steps, repeats, load, threads) -> str:
    ref = rows[REFERENCE]
    lines = [f"## {THROUGHPUT}", "", f"Command: `{command}`", "",
             (f"Each method's default settings on the oscillator, {steps} environment steps "
              "of `hjbcheck.training.loop.train` (8 parallel episodes, seed 0) in one process, "
              f"{threads} torch thread; rates per second of the trainer's time_s (acting, "
              "environment and updates). A MAPPO update is one rollout (replay_size "
              "transitions, epochs x minibatches gradient steps); the others make one "
              "gradient step per update. Update cost: one update on a fixed batch of 256 "
              f"transitions, median of {repeats} blocks of 50, the methods alternating. "
              f"Ratios against the hand-written `{REFERENCE}` of the same process. Shared "
              f"2-core machine, load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at "
              f"the start."), "",
             f"Code: {code_version()}.", "",
             ("| algo | env steps/s | updates/s | gradient steps/s | gradient steps/s vs "
              f"{REFERENCE} | update (ms) | update vs {REFERENCE} |"),
             "|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        cost = "-" if r["update_ms"] is None else f"{r['update_ms']:.2f}"
        ratio = "-" if r["update_ms"] is None else f"{r['update_ms'] / ref['update_ms']:.2f}"
        lines.append(f"| {name} | {r['steps_s']:.0f} | {r['updates_s']:.1f} | "
                     f"{r['grad_s']:.0f} | {r['grad_s'] / ref['grad_s']:.2f} | {cost} | "
                     f"{ratio} |")
    return "\n".join(lines) + "\n"


def _seeds_section(command, algos, seeds, rows, args, load, wall) -> str:
    first = rows[algos[0], seeds[0]]
    lines = [f"## {SEEDS}", "", f"Command: `{command}`", "",
             (f"Default runs (`hjbcheck.training.loop.train`, default TrainConfig and algorithm "
              f"config) on the oscillator, {args.steps} environment steps each, seeds "
              f"{', '.join(map(str, seeds))}, one torch thread; each audited by "
              f"`hjbcheck.audit_critic` with its defaults ({first['states']} trajectory "
              "states, audit seed 0) as in benchmarks/bench_vip_seeds.py: relative L2 errors "
              "on the trajectory states, the critic V(x) = Q(x, pi(x)) for the DDPG family "
              "and V(x) for MAPPO; return gap against the LQR law clip(-Kx) on the same "
              "states and dt draws (dt ~ U(task.dt_range)), and against V*(x0). Shared "
              f"2-core machine, load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at "
              f"the start; whole part {wall:.0f} s."), "",
             f"Code: {code_version()}.", "",
             "Mean ± std (sample std over seeds) [min, max]:", "",
             "| algo | " + " | ".join(h for _, h in METRICS) + " |",
             "|---|" + "---|" * len(METRICS)]
    for algo in algos:
        cells = []
        for key, _ in METRICS:
            m, s, lo, hi = _stats(rows[algo, seed][key] for seed in seeds)
            fmt = ".0f" if key == "train_s" else ".4f"
            cells.append(f"{m:{fmt}} ± {s:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]")
        lines.append(f"| {algo} | " + " | ".join(cells) + " |")
    lines += ["", "Per run:", "", "| algo | seed | " + " | ".join(h for _, h in METRICS) + " |",
              "|---|---|" + "---|" * len(METRICS)]
    for algo in algos:
        for seed in seeds:
            r = rows[algo, seed]
            cells = [f"{_num(r[k]):.0f}" if k == "train_s" else f"{_num(r[k]):.4f}"
                     for k, _ in METRICS]
            lines.append(f"| {algo} | {seed} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="111,112,113")
    parser.add_argument("--algos", default="maddpg,maddpg-torchrl")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--out-dir", default="runs/bench_torchrl")
    parser.add_argument("--throughput-steps", type=int, default=600)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--skip-seeds", action="store_true",
                        help="the throughput section only")
    parser.add_argument("--skip-throughput", action="store_true",
                        help="the seeds section only")
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    seeds = [int(s) for s in args.seeds.split(",")]
    algos = args.algos.split(",")
    for name in algos:
        get_algorithm(name)  # unknown names fail before anything runs
    torch.set_num_threads(1)
    command = command_line(__file__, argv)
    if not args.skip_throughput:
        load = os.getloadavg()
        rows = throughput(args.throughput_steps, args.repeats)
        assert torch.get_num_threads() == 1  # nothing the library did changed it
        publish(THROUGHPUT, _throughput_section(command, rows, args.throughput_steps,
                                                args.repeats, load, torch.get_num_threads()),
                write=not args.no_write)
    if not args.skip_seeds:
        load, wall0 = os.getloadavg(), time.perf_counter()
        out_dir = Path(args.out_dir)
        for algo in algos:
            for seed in seeds:
                t = train_one(algo, seed, args.steps, str(run_path(out_dir, algo, seed)), 1)
                print(f"{algo} seed {seed}: {t['trained']}", flush=True)
        results = {(a, s): audit_one(run_path(out_dir, a, s), out_dir / "cache")
                   for a in algos for s in seeds}
        publish(SEEDS, _seeds_section(command, algos, seeds, results, args, load,
                                      time.perf_counter() - wall0), write=not args.no_write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
