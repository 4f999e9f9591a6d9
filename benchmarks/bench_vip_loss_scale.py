"""VIP critic loss scaling: how fast the critic alone learns V and grad V under each scaling.

Critic-only policy evaluation with the exact model (VIPConfig(oracle=True), `VIP.update_critic`
with its soft target update): the LQR policy u = -Kx (clipped to u_max) on the paper's
oscillator data (400 episodes of 50 steps from positions in [0.9, 1.1], velocities 0, dt drawn
from [0.01, 0.1]), minibatches of VIPConfig.batch_size drawn uniformly. Every few thousand
updates it records the relative L2 errors of V and grad V against the LQR value -x'Px and
gradient -2Px at every 10th data state. It also gives the floor that VGI itself pulls towards:
the fixed point of the VGI target with the exact model along the same trajectories (iterated
backwards from the exact gradient at the last state), which differs from -2Px by O(dt) because
the action is held over each step.

Prints a table and writes it as the section "VIP critic loss scaling"
(benchmarks/results/vip-critic-loss-scaling.md).

    .venv/bin/python benchmarks/bench_vip_loss_scale.py [--updates 8000] [--seeds 2] [--workers 2]
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import torch
from results import write_section

from analytic import lqr
from hjbcheck import tasks
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.algorithms.vip import VIP, VIPConfig, vgi_target

SECTION = "VIP critic loss scaling"
EPISODES = 400

# The critic evaluates the data's (LQR) policy: the paper's data-action residual and VGI target.
DATA_ACTIONS = {"residual_action": "data", "vgi_action": "data", "vgi_quadrature": "left",
                "state_jitter": 0.0}

# label -> VIPConfig keyword arguments (all with oracle=True and DATA_ACTIONS)
SETTINGS = {
    "relative (default): lambda_anchor 0.01, lambda_g 1": {},
    "relative, vip-novgi": {"variant": "vip-novgi"},
    "relative, lambda_anchor 1": {"lambda_anchor": 1.0},
    "paper: lambda_anchor 1, lambda_g 1": {"loss_scale": "paper", "lambda_anchor": 1.0},
    "paper: lambda_anchor 1, lambda_g 300": {"loss_scale": "paper", "lambda_anchor": 1.0,
                                             "lambda_g": 300.0},
    "paper, vip-novgi: lambda_anchor 1": {"loss_scale": "paper", "lambda_anchor": 1.0,
                                          "variant": "vip-novgi"},
}


def lqr_data(task, seed=0):
    """The LQR policy's transitions, step-major: dict of float32 tensors."""
    sol = lqr.solve_problem(task)
    sim = tasks.Simulator(task, seed=seed)
    x = sim.reset(EPISODES)
    rows = []
    for _ in range(task.episode_steps):
        u = task.clip_action(-x @ sol.K.T)
        s = sim.step(x, u)
        rows.append((x, u, s.reward_rate, s.discounted_reward, s.x_next, s.dt))
        x = s.x_next
    keys = ("x", "u", "r", "R", "x_next", "dt")
    return {k: torch.as_tensor(np.concatenate([row[i] for row in rows]), dtype=torch.float32)
            for i, k in enumerate(keys)}, sol


def vgi_floor(task, data, sol) -> float:
    """Relative L2 error against -2Px of the exact-model VGI fixed point on the trajectories."""
    steps = task.episode_steps
    P = torch.as_tensor(sol.P, dtype=torch.float64)
    model = TrueModel(task)
    view = {k: v.double().view(steps, EPISODES, *v.shape[1:]) for k, v in data.items()}
    zeta = -2 * view["x_next"][-1] @ P
    fixed = [None] * steps
    for k in reversed(range(steps)):
        # g = grad r dt + e^{-rho dt} J' zeta, zeta the fixed point one step later: the
        # "value" z . zeta has that gradient at every next state.
        zeta = vgi_target(lambda z, zn=zeta: (z * zn).sum(1), model.next_state, model.reward,
                          view["x"][k], view["u"][k], view["dt"][k], task.rho,
                          x_next=view["x_next"][k])
        fixed[k] = zeta
    fixed = torch.cat(fixed)[::10]
    true = -2 * data["x"].double()[::10] @ P
    return float((fixed - true).norm() / true.norm())


def _run(args):
    label, kwargs, seed, updates, marks = args
    torch.set_num_threads(1)
    task = tasks.make("oscillator")
    data, sol = lqr_data(task)
    probe = data["x"][::10]
    P = torch.as_tensor(sol.P, dtype=torch.float32)
    v_true, g_true = -((probe @ P) * probe).sum(1), -2 * probe @ P
    agent = VIP(task, VIPConfig(oracle=True, **DATA_ACTIONS, **kwargs), seed=seed)
    gen = torch.Generator().manual_seed(seed)
    rows, c0 = {}, time.process_time()
    for it in range(1, updates + 1):
        idx = torch.randint(len(data["x"]), (agent.config.batch_size,), generator=gen)
        agent.update_critic({k: v[idx] for k, v in data.items()})
        if it in marks:
            with torch.no_grad():
                v = agent.value(probe)
            g = agent.value_grad(probe)
            rows[it] = (float((g - g_true).norm() / g_true.norm()),
                        float((v - v_true).norm() / v_true.norm()))
    return label, seed, rows, (time.process_time() - c0) / updates


def run(updates: int, seeds: int, workers: int) -> dict:
    marks = sorted({updates // 4, updates // 2, updates})
    jobs = [(label, kw, seed, updates, marks) for label, kw in SETTINGS.items()
            for seed in range(seeds)]
    with ProcessPoolExecutor(workers) as pool:
        results = list(pool.map(_run, jobs))
    task = tasks.make("oscillator")
    data, sol = lqr_data(task)
    return {"results": results, "marks": marks, "seeds": seeds, "updates": updates,
            "floor": vgi_floor(task, data, sol), "states": len(data["x"][::10]),
            "batch": VIPConfig().batch_size}


def report(out: dict, command: str) -> str:
    marks, seeds = out["marks"], out["seeds"]
    by_label = {}
    for label, seed, rows, cpu in out["results"]:
        by_label.setdefault(label, []).append((rows, cpu))
    head = " | ".join(f"grad / V after {m}" for m in marks)
    lines = [
        f"## {SECTION}",
        "",
        f"Command: `{command}`",
        "",
        ("Critic alone (`VIP.update_critic`, oracle: exact model), the LQR policy on the paper's "
        f"oscillator data ({EPISODES} episodes x 50 steps, positions from [0.9, 1.1], dt from "
        f"[0.01, 0.1]), batch {out['batch']}, Adam 1e-3, tau 0.001. Relative L2 errors of grad V "
        f"and V against -2Px and -x'Px at {out['states']} data states (every 10th), mean over "
        f"seeds 0..{seeds - 1} (each seed: network initialisation and minibatches)."),
        "",
        f"| setting | {head} | CPU per update (ms) |",
        "|---|" + "---|" * len(marks) + "---|",
    ]
    for label, runs in by_label.items():
        cells = []
        for m in marks:
            g = np.mean([r[m][0] for r, _ in runs])
            v = np.mean([r[m][1] for r, _ in runs])
            cells.append(f"{100 * g:.1f}% / {100 * v:.1f}%")
        cpu = 1e3 * np.mean([c for _, c in runs])
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {cpu:.1f} |")
    lines += [
        "",
        (f"VGI's own floor: the exact-model VGI fixed point along these trajectories is "
        f"{100 * out['floor']:.1f}% from -2Px (O(dt): the action is held over each step, so the "
        "fixed point is the gradient of the held-action return, not of V*)."),
        "",
    ]
    return "\n".join(lines)



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--updates", type=int, default=8000)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    out = run(args.updates, args.seeds, args.workers)
    command = ".venv/bin/python benchmarks/bench_vip_loss_scale.py"
    if (args.updates, args.seeds) != (8000, 2):
        command += f" --updates {args.updates} --seeds {args.seeds}"
    text = report(out, command)
    print(text)
    write_section(SECTION, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
