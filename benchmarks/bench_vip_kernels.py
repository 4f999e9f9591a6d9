"""Batched VGI target and HJB residual (hjbcheck.algorithms.vip) against per-sample Python loops.

On a batch of oscillator transitions (default 1024) with the paper's network sizes (value
network 128-128 tanh, dynamics and reward models 128-128 ReLU, normalisation fitted), it times

- the VGI target g = grad r dt + e^{-rho dt} J' grad V(x'):
  `vgi_target` (one batched vector-Jacobian product, torch.func.vjp), the same with the full
  Jacobians by torch.func.vmap(jacrev), and a per-sample loop (torch.autograd.functional.jacobian
  of the one-step map, grad V and grad r by autograd, one sample at a time);
- the HJB residual R = -rho V + grad V' f + r: `hjb_residual` against a per-sample autograd
  loop, for the values alone and for a training step (create_graph, L1 loss, backward);

checks that the fast and slow results agree, prints a table and writes it as the section
"Batched VGI target and HJB residual" (benchmarks/results/batched-vgi-target-and-hjb-residual.md).

    .venv/bin/python benchmarks/bench_vip_kernels.py [--batch 1024] [--threads 1]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from results import write_section
from torch.func import jacrev, vmap

from hjbcheck import tasks
from hjbcheck.algorithms.hjb import hjb_residual
from hjbcheck.algorithms.networks import DynamicsModel, RewardModel, ValueNetwork
from hjbcheck.algorithms.vip import vgi_target

SECTION = "Batched VGI target and HJB residual"


def _timed(fn, min_time=0.3, max_repeats=30):
    """Median CPU and wall seconds of fn() over repeats filling about min_time CPU seconds."""
    cpu, wall = [], []
    result = None
    while len(cpu) < max_repeats and (len(cpu) < 3 or sum(cpu) < min_time):
        c0, w0 = time.process_time(), time.perf_counter()
        result = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return float(np.median(cpu)), float(np.median(wall)), result


def _setup(batch: int, seed: int):
    task = tasks.make("oscillator")
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, batch)
    u = rng.uniform(-10, 10, (batch, task.action_dim))
    s = tasks.Simulator(task, seed=seed).step(x, u)
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    b = {"x": t(x), "u": t(u), "r": t(s.reward_rate), "x_next": t(s.x_next), "dt": t(s.dt)}
    g = torch.Generator().manual_seed(seed)
    value = ValueNetwork(4, (128, 128), "tanh", g)
    dyn = DynamicsModel(4, 2, (128, 128), "relu", g)
    rew = RewardModel(4, 2, (128, 128), "relu", g)
    dyn.fit_normalisation(b["x"], b["u"], b["dt"], b["x_next"])
    rew.fit_normalisation(b["x"], b["u"], b["r"])
    return task, b, value, dyn, rew


def vgi_loop(value, dyn, rew, b, rho):
    """The slow reference: one sample at a time, full Jacobian by autograd.functional."""
    out = []
    for k in range(len(b["x"])):
        uk, dtk = b["u"][k:k + 1], b["dt"][k:k + 1]
        J = torch.autograd.functional.jacobian(
            lambda z, uk=uk, dtk=dtk: dyn.next_state(z[None], uk, dtk)[0], b["x"][k])
        xn = b["x_next"][k:k + 1].clone().requires_grad_(True)
        (gv,) = torch.autograd.grad(value(xn)[0], xn)
        xk = b["x"][k:k + 1].clone().requires_grad_(True)
        (gr,) = torch.autograd.grad(rew.reward(xk, uk)[0], xk)
        out.append(gr[0] * dtk + torch.exp(-rho * dtk) * (J.T @ gv[0]))
    return torch.stack(out)


def vgi_vmap_jacrev(value, dyn, rew, b, rho):
    """Batched with full per-sample Jacobians (vmap of jacrev), then J' grad V."""
    x, u, dt = b["x"], b["u"], b["dt"]
    J = vmap(jacrev(lambda z, a, d: dyn.next_state(z[None], a[None], d[None])[0]))(x, u, dt)
    gv = vmap(jacrev(lambda z: value(z[None])[0]))(b["x_next"])
    gr = vmap(jacrev(lambda z, a: rew.reward(z[None], a[None])[0]))(x, u)
    return (gr * dt[:, None] + torch.exp(-rho * dt)[:, None] * torch.einsum("mij,mi->mj", J, gv)).detach()


def residual_loop(value, f, b, rho, train: bool):
    """Per-sample autograd; with train, the L1 loss is accumulated and back-propagated."""
    total, out = 0.0, []
    for k in range(len(b["x"])):
        xk = b["x"][k:k + 1].clone().requires_grad_(True)
        vk = value(xk)
        (gk,) = torch.autograd.grad(vk.sum(), xk, create_graph=train)
        rk = -rho * vk[0] + gk[0] @ f[k] + b["r"][k]
        if train:
            total = total + rk.abs() / len(b["x"])
        out.append(rk.detach())
    if train:
        total.backward()
    return torch.stack(out)


def residual_batched(value, f, b, rho, train: bool):
    res = hjb_residual(value, b["x"], f, b["r"], rho, create_graph=train)
    if train:
        res.abs().mean().backward()
    return res.detach()


def run(batch: int, threads: int, seed: int) -> dict:
    torch.set_num_threads(threads)
    task, b, value, dyn, rew = _setup(batch, seed)
    rho = task.rho
    with torch.no_grad():
        f = dyn.rate(b["x"], b["u"], torch.zeros_like(b["dt"]))
    rows = {}
    fast = lambda: vgi_target(value, dyn.next_state, rew.reward, b["x"], b["u"], b["dt"], rho,
                              x_next=b["x_next"])
    rows["vgi_vjp"] = _timed(fast)
    rows["vgi_jacrev"] = _timed(lambda: vgi_vmap_jacrev(value, dyn, rew, b, rho))
    rows["vgi_loop"] = _timed(lambda: vgi_loop(value, dyn, rew, b, rho), min_time=0.0,
                              max_repeats=3)
    for train in (False, True):
        key = "train" if train else "values"
        rows[f"res_batched_{key}"] = _timed(lambda t=train: residual_batched(value, f, b, rho, t))
        rows[f"res_loop_{key}"] = _timed(lambda t=train: residual_loop(value, f, b, rho, t),
                                         min_time=0.0, max_repeats=3)
    ref = rows["vgi_loop"][2]
    agree = {
        "vgi_vjp": float((rows["vgi_vjp"][2] - ref).abs().max() / ref.abs().max()),
        "vgi_jacrev": float((rows["vgi_jacrev"][2] - ref).abs().max() / ref.abs().max()),
    }
    for key in ("values", "train"):
        r_ref = rows[f"res_loop_{key}"][2]
        agree[f"res_{key}"] = float((rows[f"res_batched_{key}"][2] - r_ref).abs().max()
                                    / r_ref.abs().max())
    return {"rows": rows, "agree": agree, "batch": batch, "threads": threads, "seed": seed}


def report(result: dict, command: str) -> str:
    rows, agree = result["rows"], result["agree"]
    ms = lambda key: 1e3 * rows[key][0]
    wall = lambda key: 1e3 * rows[key][1]
    lines = [
        f"## {SECTION}",
        "",
        f"Command: `{command}`",
        "",
        (f"Oscillator (2 agents), batch {result['batch']} (states uniform in [-1, 1]^4, u uniform in "
        f"[-10, 10]^2, dt from the task's range, seed {result['seed']}); value network 128-128 "
        "tanh, dynamics and reward models 128-128 ReLU, float32, "
        f"torch.set_num_threads({result['threads']}). Medians of CPU time (process time; "
        "wall time beside it is noisy on the shared 2-core machine). The per-sample loops are the "
        "references of tests/test_vip.py; max |fast - loop| / max |loop| is the agreement."),
        "",
        "| kernel | method | CPU (ms) | wall (ms) | speed-up vs loop (CPU) | agreement |",
        "|---|---|---|---|---|---|",
        (f"| VGI target | `vgi_target`: one batched torch.func.vjp | {ms('vgi_vjp'):.2f} | "
        f"{wall('vgi_vjp'):.2f} | {ms('vgi_loop') / ms('vgi_vjp'):.0f}x | {agree['vgi_vjp']:.1e} |"),
        (f"| VGI target | vmap(jacrev): full Jacobians, batched | {ms('vgi_jacrev'):.2f} | "
        f"{wall('vgi_jacrev'):.2f} | {ms('vgi_loop') / ms('vgi_jacrev'):.0f}x | "
        f"{agree['vgi_jacrev']:.1e} |"),
        (f"| VGI target | per-sample loop (autograd.functional.jacobian) | {ms('vgi_loop'):.1f} | "
        f"{wall('vgi_loop'):.1f} | 1x | |"),
    ]
    for key, label in (("values", "values"), ("train", "L1 loss + backward (create_graph)")):
        lines += [
            (f"| HJB residual, {label} | `hjb_residual`, batched | {ms(f'res_batched_{key}'):.2f} | "
            f"{wall(f'res_batched_{key}'):.2f} | "
            f"{ms(f'res_loop_{key}') / ms(f'res_batched_{key}'):.0f}x | {agree[f'res_{key}']:.1e} |"),
            (f"| HJB residual, {label} | per-sample autograd loop | {ms(f'res_loop_{key}'):.1f} | "
            f"{wall(f'res_loop_{key}'):.1f} | 1x | |"),
        ]
    lines += [
        "",
        ("J' grad V(x') is a vector-Jacobian product, so `vgi_target` never forms J: one reverse "
        "pass through the one-step map of the whole batch gives every sample's product (the "
        "networks act on each row alone). vmap(jacrev) forms the n x n Jacobians first."),
        "",
    ]
    return "\n".join(lines)



def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    result = run(args.batch, args.threads, args.seed)
    command = ".venv/bin/python benchmarks/bench_vip_kernels.py"
    if (args.batch, args.threads, args.seed) != (1024, 1, 0):
        command += f" --batch {args.batch} --threads {args.threads} --seed {args.seed}"
    text = report(result, command)
    print(text)
    write_section(SECTION, text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
