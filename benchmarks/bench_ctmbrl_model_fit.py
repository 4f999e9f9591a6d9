"""CT-MBRL's update cost with the model fitted to single transitions or to sequences.

Section "CT-MBRL update cost by model fit": whole `CTMBRL.update` calls (CPU time, one torch
thread, the defaults of CTMBRLConfig past the actors' delay, so that every update steps the
model, the critic and the actors) on the oscillator, with algo.model_fit "transition" and
"sequence" (sequence_length 4, batch_size // 4 sequences: as many transitions fitted). The data
are the exact simulator's: batch_size random transitions and, for sequences, stretches of 4
from random states under random actions. --repeats rounds, the two fits alternately; the
ratio is per round, reported as the median with the rounds' min-max.

    .venv/bin/python benchmarks/bench_ctmbrl_model_fit.py [--updates 10] [--repeats 5]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from results import code_version, command_line, publish
from threadpoolctl import threadpool_limits

from hjbcheck import tasks
from hjbcheck.algorithms.baselines.ctmbrl import CTMBRL, CTMBRLConfig
from hjbcheck.algorithms.protocol import SEQUENCE_KEY

SECTION = "CT-MBRL update cost by model fit"


def _tensors(rows: dict) -> dict:
    return {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in rows.items()}


def batch_of(task, config: CTMBRLConfig, seed: int = 0) -> dict:
    """batch_size random transitions and batch_size // sequence_length sequences."""
    rng = np.random.default_rng(seed)
    sim = tasks.Simulator(task, seed=seed)
    M = config.batch_size
    x = task.sample_box(rng, M)
    u = rng.uniform(-1.0, 1.0, (M, task.action_dim))
    s = sim.step(x, u)
    batch = _tensors({"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward,
                      "x_next": s.x_next, "dt": s.dt})
    S, L = max(1, M // config.sequence_length), config.sequence_length
    x = task.sample_box(rng, S)
    rows = []
    for _ in range(L):
        u = rng.uniform(-1.0, 1.0, (S, task.action_dim))
        s = sim.step(x, u)
        rows.append({"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward,
                     "x_next": s.x_next, "dt": s.dt, "terminal": s.terminal.astype(float)})
        x = s.x_next
    batch[SEQUENCE_KEY] = _tensors({k: np.stack([r[k] for r in rows], 1) for k in rows[0]})
    return batch


def seconds_per_update(algo: CTMBRL, batch: dict, updates: int, step: int) -> float:
    start = time.process_time()
    for k in range(updates):
        algo.update(batch, step + k)
    return (time.process_time() - start) / updates


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    task = tasks.make("oscillator")
    fits = ("transition", "sequence")
    algos = {f: CTMBRL(task, CTMBRLConfig(model_fit=f, actor_delay_steps=0), seed=0)
             for f in fits}
    batch = batch_of(task, algos["sequence"].config)
    times: dict[str, list[float]] = {f: [] for f in fits}
    with threadpool_limits(limits=1, user_api="blas"):
        for f in fits:  # warm-up: the normalisation fit and the first allocations
            seconds_per_update(algos[f], batch, 2, 0)
        for r in range(args.repeats):
            for f in fits:
                times[f].append(seconds_per_update(algos[f], batch, args.updates,
                                                   2 + r * args.updates))
    ratio = np.array(times["sequence"]) / np.array(times["transition"])
    lines = [f"## {SECTION}", "",
             (f"Command: `{command_line(__file__, argv)}` ({code_version()}). CPU time per "
             f"`CTMBRL.update`, CTMBRLConfig's defaults (batch_size 256, ensemble_size 3, "
             f"horizon_steps 10) on the oscillator, one thread; median of {args.repeats} "
             f"rounds of {args.updates} updates, min-max in brackets."), "",
             "| model_fit | ms per update |", "|---|---|"]
    for f in fits:
        t = 1e3 * np.array(times[f])
        lines.append(f"| {f} | {np.median(t):.1f} [{t.min():.1f}, {t.max():.1f}] |")
    lines += ["", (f"Ratio sequence / transition, per round: {np.median(ratio):.2f} "
              f"[{ratio.min():.2f}, {ratio.max():.2f}].")]
    publish(SECTION, "\n".join(lines), write=not args.no_write)


if __name__ == "__main__":
    main()
