"""VIP update cost against the state dimension: oscillator chains of N = 2, 4, 8, 16 agents.

For each N it builds hjbcheck.algorithms.vip.VIP with the default VIPConfig (learned SiLU models, the
on-policy residual and VGI target with the policy Jacobian, one actor per agent) on a batch of
--batch simulated transitions (states uniform in the task's box, actions uniform within u_max),
past the actors' delay so that every update trains the models, the critic and the actors, and
times with one torch thread (CPU time, best of --repeats):

- whole updates (`VIP.update`) per second, and its growth: the time ratio per doubling of N
  (2.0 is linear in the state dimension n = 2N);
- the three parts (`update_models`, `update_critic`, `update_actor`) and, inside the critic
  step, the VGI target alone (`vgi_target` with the policy), to show where the time goes.

Prints the table and writes the section "VIP update cost against state dimension"
(benchmarks/results/vip-update-cost-against-state-dimension.md).

    .venv/bin/python benchmarks/bench_vip_scaling.py [--batch 256] [--updates 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import time

import numpy as np
import torch
from results import code_version, command_line, publish

from hjbcheck import tasks
from hjbcheck.algorithms.vip import VIP, VIPConfig, vgi_target

SECTION = "VIP update cost against state dimension"
AGENTS = (2, 4, 8, 16)


def _batch(task, size, seed):
    """`size` simulated transitions as the trainer's batch dict of float32 tensors."""
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, size)
    u = rng.uniform(-1.0, 1.0, (size, task.action_dim)) * (
        1.0 if task.u_max is None else task.u_max)
    step = tasks.Simulator(task, seed=seed).step(x, u)
    values = {"x": x, "u": u, "r": step.reward_rate, "R": step.discounted_reward,
              "x_next": step.x_next, "dt": step.dt}
    return {k: torch.as_tensor(np.asarray(v), dtype=torch.float32) for k, v in values.items()}


def _seconds(fn, calls, repeats):
    """CPU seconds per call of fn(), the best of `repeats` runs of `calls` calls."""
    best = np.inf
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(calls):
            fn()
        best = min(best, (time.process_time() - t0) / calls)
    return best


def measure(n_agents, batch_size, calls, repeats, seed=0):
    """Seconds per call: update, models, critic, actor, VGI target."""
    task = tasks.make("oscillator", n_agents=n_agents)
    config = VIPConfig(batch_size=batch_size)
    vip = VIP(task, config, seed=seed)
    vip.env_step = config.actor_delay_steps  # every update trains the actors too
    raw = _batch(task, batch_size, seed)
    batch = {k: vip._tensor(v) for k, v in raw.items()}
    for _ in range(3):  # fits the models' standardisation; warms the allocator
        vip.update(raw)

    def vgi():
        vgi_target(vip.critic, vip.dynamics.next_state, vip.reward_model.reward, batch["x"],
                   batch["u"], batch["dt"], vip.rho, policy=vip._mean_action,
                   quadrature=config.vgi_quadrature)

    return {
        "update": _seconds(lambda: vip.update(raw), calls, repeats),
        "models": _seconds(lambda: vip.update_models(batch), calls, repeats),
        "critic": _seconds(lambda: vip.update_critic(batch), calls, repeats),
        "actor": _seconds(lambda: vip.update_actor(batch), calls, repeats),
        "vgi": _seconds(vgi, calls, repeats),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=20, help="calls per timed run")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    load = os.getloadavg()[0]
    rows = {}
    for n in AGENTS:
        rows[n] = measure(n, args.batch, args.updates, args.repeats)
        print(f"N={n}: " + ", ".join(f"{k} {1e3 * v:.1f} ms" for k, v in rows[n].items()),
              flush=True)
    lines = [
        f"## {SECTION}",
        "",
        f"Command: `{command_line(__file__, argv)}`",
        "",
        (f"VIP with the default VIPConfig on oscillator chains, batch {args.batch}, one torch"
         f" thread, CPU time per call, best of {args.repeats} runs of {args.updates} calls;"
         f" {code_version()}. The machine was loaded (2 cores shared with other jobs, load"
         f" average {load:.1f} at start): CPU times are less affected than wall times, and"
         " the ratios are what counts. Growth: the time ratio to the row above (N doubled;"
         " 2.0 is linear in the state dimension). The parts are timed separately (the"
         " update is about their sum); the VGI target is part of the critic step."),
        "",
        ("| agents N | state dim | updates/s | growth | models (ms) | critic (ms) |"
         " of which VGI target (ms) | actors (ms) | growth critic / actors |"),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    previous = None
    for n, r in rows.items():
        growth = "-" if previous is None else f"{r['update'] / previous['update']:.2f}"
        parts = ("-" if previous is None else
                 f"{r['critic'] / previous['critic']:.2f} / {r['actor'] / previous['actor']:.2f}")
        lines.append(
            f"| {n} | {2 * n} | {1 / r['update']:.1f} | {growth} | {1e3 * r['models']:.1f} |"
            f" {1e3 * r['critic']:.1f} | {1e3 * r['vgi']:.1f} | {1e3 * r['actor']:.1f} |"
            f" {parts} |")
        previous = r
    worst = max(rows[b]["update"] / rows[a]["update"] for a, b in itertools.pairwise(rows))
    lines += [
        "",
        (f"Largest growth per doubling: {worst:.2f} ("
         + ("no faster than linear in the state dimension" if worst <= 2.05 else
            "faster than linear in the state dimension") + "). Why: the critic, the dynamics"
         " and reward models have fixed 128-wide hidden layers, so their cost is a constant"
         " plus a small term linear in n (first and last layers); the VGI target needs no"
         " per-sample Jacobian (one batched vector-Jacobian product through the one-step map,"
         " the policy and the reward, `torch.func.vjp`), so it grows like one forward and"
         " backward pass, through the policy's N actor networks included. The actors' step is"
         " the part that grows fastest, linearly in N: one 128-128-64 network per agent, each"
         " on the whole state, evaluated (and back-propagated) on the batch, and the"
         " counterfactual advantages evaluate the models on (N + 1) x batch rows. Each of those"
         " rows costs O(n + m) in the models' first layer, so that term is O(N^2) and would"
         " dominate only well beyond N = 16, where the first layer (3N x 128) outgrows the"
         " 128 x 128 ones."),
    ]
    publish(SECTION, "\n".join(lines) + "\n\n", write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
