"""Benchmark: wall time for VIP to reach a grad V accuracy on the oscillator, against a supervised fit.

In one process (same machine state, same torch threads), on the paper's two-agent oscillator:

1. A supervised Sobolev fit of VIP's value network (hjbcheck.algorithms.networks.ValueNetwork with
   VIPConfig's default widths and activation, Adam at VIPConfig's critic learning rate, batch
   512) to the exact V* = -x'Px and grad V* = -2Px of analytic.lqr.solve_problem, on two state
   distributions: the box [-1, 1]^4 (a fresh uniform batch per update) and the states of LQR
   rollouts from the task's initial distribution (the simulator at dt ~ U(task.dt_range),
   replay_size states, batches drawn from them), the distribution VIP's data approach as its
   policy approaches the optimum. The loss is the two relative mean squares,
   mean (V - V*)^2 / mean V*^2 + mean |grad V - grad V*|^2 / mean |grad V*|^2.
2. VIP trained by the package's trainer (hjbcheck.training.loop.train) in chunks of --eval-every
   environment steps (each chunk a --resume of the run file, which reproduces one
   uninterrupted run), for each config of VIP_CONFIGS.

Both are evaluated on the same states, the trainer's LQR probe (hjbcheck.training.probe.LQRProbe:
states on exact optimal trajectories from the initial distribution, kept only where
analytic.lqr.bound_validity proves that |Kx(t)| stays inside u_max, so LQR is the constrained
optimum there), by the same code (LQRProbe.errors). Times exclude the evaluations: for VIP the
trainer's own time_s (environment steps and updates; not the logging, the checkpoints or the
chunks' reloads), for the fit the update loop. Each method stops when the smallest threshold
is reached or its training time exceeds --budget-s.

Prints the table and writes the section "VIP time to accuracy"
(benchmarks/results/vip-time-to-accuracy.md).

    .venv/bin/python benchmarks/bench_time_to_accuracy.py [--seed 111] [--budget-s 300] \
        [--steps-max 100000] [--threads 1]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from results import code_version, command_line, publish

from analytic import lqr
from hjbcheck import tasks
from hjbcheck.algorithms.hjb import value_and_grad
from hjbcheck.algorithms.networks import ValueNetwork
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.algorithms.vip import VIPConfig
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.probe import LQRProbe

SECTION = "VIP time to accuracy"
THRESHOLDS = (0.20, 0.10, 0.05, 0.02)
TARGET = 0.05  # the accuracy target; VIP should get there within 10x the fit's time
TARGET_RATIO = 10.0
FIT_BATCH = 512
# The VIP configs timed: label -> [algo] overrides of the defaults.
VIP_CONFIGS = {
    "default": {},
    "oracle (algo.oracle = true: the exact model, no model learning)": {"oracle": True},
}




class Progress:
    """Wall time to each threshold, and the best error seen, of one method."""

    def __init__(self):
        self.reached = {}  # threshold -> (time_s, count)
        self.best = (math.inf, 0, 0.0)  # error, count, time_s
        self.time_s = 0.0
        self.count = 0

    def record(self, error: float, time_s: float, count: int) -> None:
        self.time_s, self.count = time_s, count
        if error < self.best[0]:
            self.best = (error, count, time_s)
        for level in THRESHOLDS:
            if error <= level and level not in self.reached:
                self.reached[level] = (time_s, count)

    @property
    def done(self) -> bool:
        return min(THRESHOLDS) in self.reached


class _FittedCritic:
    """A bare value network behind the two methods LQRProbe.errors reads."""

    def __init__(self, net):
        self.net = net

    def value(self, x):
        return self.net(x)

    def value_grad(self, x):
        return value_and_grad(self.net, x)[1]


def lqr_rollout_states(task, solution, seed: int, count: int) -> np.ndarray:
    """States of LQR closed-loop episodes from the initial distribution, in the simulator."""
    sim = tasks.Simulator(task, seed=seed)
    episodes = max(1, count // task.episode_steps)
    x = sim.reset(episodes)
    states = []
    for _ in range(task.episode_steps):
        states.append(x)
        x = sim.step(x, task.clip_action(solution.control(x))).x_next
    return np.concatenate(states)


def supervised_fit(task, solution, probe: LQRProbe, sampler, seed: int, budget_s: float,
                   eval_every: int, box_states: np.ndarray | None = None
                   ) -> tuple[Progress, Progress | None]:
    """Fit VIP's value network to V* and grad V* on batches from `sampler()` (numpy (B, n)).

    Returns the progress on the probe states and, when `box_states` are given, the same
    gradient error on them (against the unconstrained -2Px, a measure of the fit's own accuracy).
    """
    cfg = VIPConfig()
    generator = torch.Generator().manual_seed(seed)
    net = ValueNetwork(task.state_dim, cfg.critic_hidden, cfg.activation, generator)
    optim = torch.optim.Adam(net.parameters(), lr=cfg.lr_critic)
    P = torch.as_tensor(solution.P, dtype=torch.get_default_dtype())
    critic = _FittedCritic(net)
    progress = Progress()
    on_box = None if box_states is None else Progress()
    if on_box is not None:
        box_x = torch.as_tensor(box_states, dtype=P.dtype)
        box_grad = solution.grad(box_states)

    def evaluate(elapsed, count):
        progress.record(probe.errors(critic)["grad_rel_l2_lqr"], elapsed, count)
        if on_box is not None:
            g = critic.value_grad(box_x).double().numpy()
            on_box.record(float(np.linalg.norm(g - box_grad) / np.linalg.norm(box_grad)),
                          elapsed, count)

    evaluate(0.0, 0)
    while not progress.done and progress.time_s < budget_s:
        t0 = time.perf_counter()
        for _ in range(eval_every):
            x = torch.as_tensor(sampler(), dtype=P.dtype)
            V, G = value_and_grad(net, x, create_graph=True)
            G_true = -2.0 * x @ P
            V_true = 0.5 * (G_true * x).sum(dim=1)  # -x'Px
            loss = ((V - V_true) ** 2).mean() / (V_true ** 2).mean() + \
                ((G - G_true) ** 2).sum(dim=1).mean() / (G_true ** 2).sum(dim=1).mean()
            optim.zero_grad(set_to_none=True)
            loss.backward()
            optim.step()
        evaluate(progress.time_s + time.perf_counter() - t0, progress.count + eval_every)
    return progress, on_box


def vip_run(task, overrides: dict, seed: int, budget_s: float, steps_max: int, eval_every: int,
            eval_states: int, out: Path) -> tuple[Progress, dict]:
    """VIP by hjbcheck.training.loop.train, resumed every eval_every steps until done or out of time."""
    config = RunConfig(
        train=TrainConfig(log_every=eval_every, checkpoint_every=eval_every,
                          probe_states=eval_states),
        algo=get_algorithm("vip").make_config(overrides),
    )
    progress = Progress()
    steps, wall0, last = 0, time.perf_counter(), {}
    while not progress.done and progress.time_s < budget_s and steps < steps_max:
        steps = min(steps + eval_every, steps_max)
        run = train(task, "vip", config, seed=seed, steps=steps, out=out, resume=out.exists(),
                    progress=False)
        curves = run.curves
        if progress.count == 0:  # the untrained critic, step 0
            progress.record(curves["grad_rel_l2_lqr"][0], 0.0, 0)
        progress.record(curves["grad_rel_l2_lqr"][-1], curves["time_s"][-1], steps)
        last = {"grad_rel_l2": curves["grad_rel_l2_lqr"][-1],
                "value_rel_l2": curves["value_rel_l2_lqr"][-1], "updates": curves["updates"][-1],
                "wall_s": time.perf_counter() - wall0}
    return progress, last


def _time_cell(progress: Progress, level: float, unit: str) -> str:
    if level not in progress.reached:
        return "not reached"
    t, count = progress.reached[level]
    return f"{t:.1f} s ({count} {unit})"


def _ratio_cell(vip: Progress, fit: Progress, level: float) -> str:
    if level not in fit.reached:
        return "fit did not reach it"
    if level not in vip.reached:
        return "VIP did not reach it"
    t_fit = fit.reached[level][0]
    return f"{vip.reached[level][0] / t_fit:.1f}x" if t_fit > 0 else "fit at step 0"


def _not_reached(progress: Progress, budget_s: float, unit: str) -> str:
    err, count, t = progress.best
    return (f"not reached within {budget_s:g} s (best error {err:.3g} at {unit} {count}, "
            f"{t:.1f} s; stopped at {progress.time_s:.1f} s, {unit} {progress.count})")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=111,
                        help="seed of the VIP runs and the fits (default 111)")
    parser.add_argument("--budget-s", type=float, default=300.0,
                        help="training-time budget of each method in seconds (default 300)")
    parser.add_argument("--steps-max", type=int, default=100_000,
                        help="most environment steps of a VIP run (default 100000)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--eval-every", type=int, default=100,
                        help="VIP environment steps between evaluations (default 100)")
    parser.add_argument("--fit-eval-every", type=int, default=50,
                        help="supervised updates between evaluations (default 50)")
    parser.add_argument("--eval-states", type=int, default=1024,
                        help="optimal trajectories of the evaluation set (default 1024)")
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    for name in ("budget_s", "steps_max", "threads", "eval_every", "fit_eval_every",
                 "eval_states"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0")

    torch.set_num_threads(args.threads)
    load = os.getloadavg()
    args.code = code_version()  # at the start: the sources this process imported
    wall0 = time.perf_counter()
    task = tasks.make("oscillator")
    solution = lqr.solve_problem(task)
    probe = LQRProbe(task, args.eval_states)
    validity = lqr.bound_validity(solution, task.sample_initial(np.random.default_rng(0),
                                                                args.eval_states), task.u_max)
    print(f"evaluation set: {len(probe.states)} of {args.eval_states} optimal-trajectory states "
          f"(bound valid on {validity.valid.mean():.1%} of the trajectories; largest |u| "
          f"{validity.max_abs_u.max():.2f} <= u_max {task.u_max.max():g})", flush=True)

    box_states = task.sample_box(np.random.default_rng(0), 4096)
    scales = (_rms(probe.grad), _rms(solution.grad(box_states)))
    rng = np.random.default_rng(args.seed)
    pool = lqr_rollout_states(task, solution, args.seed, VIPConfig().replay_size)
    samplers = {
        "box [-1, 1]^4": lambda: task.sample_box(rng, FIT_BATCH),
        f"LQR rollouts from the initial distribution ({len(pool)} states)":
            lambda: pool[rng.integers(len(pool), size=FIT_BATCH)],
    }
    fits, box_eval = {}, None
    for i, (label, sampler) in enumerate(samplers.items()):
        fits[label], on_box = supervised_fit(
            task, solution, probe, sampler, args.seed, args.budget_s, args.fit_eval_every,
            box_states=box_states if i == 0 else None)
        box_eval = box_eval or on_box
        print(f"fit on {label}: " + ", ".join(
            f"{lv:.0%} {_time_cell(fits[label], lv, 'updates')}" for lv in THRESHOLDS), flush=True)

    vips = {}
    with tempfile.TemporaryDirectory(prefix="bench_tta_") as tmp:
        for i, (label, overrides) in enumerate(VIP_CONFIGS.items()):
            vips[label] = vip_run(task, overrides, args.seed, args.budget_s, args.steps_max,
                                  args.eval_every, args.eval_states, Path(tmp) / f"vip{i}.pt")
            p = vips[label][0]
            print(f"VIP {label}: " + ", ".join(
                f"{lv:.0%} {_time_cell(p, lv, 'steps')}" for lv in THRESHOLDS)
                + f"; best {p.best[0]:.3g} at step {p.best[1]}", flush=True)

    command = command_line(__file__, argv)
    text = _section(command, args, load, probe, scales, fits, box_eval, vips,
                    time.perf_counter() - wall0)
    publish(SECTION, text, write=not args.no_write)
    return 0


def _rms(grad: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(grad ** 2, axis=1))))


def _section(command, args, load, probe, scales, fits, box_eval, vips, wall) -> str:
    heads = " | ".join(f"{lv:.0%}" for lv in THRESHOLDS)
    lines = [
        f"## {SECTION}", "",
        f"Command: `{command}`", "",
        ("Relative L2 error of grad V against the discounted LQR gradient -2Px on "
        f"{len(probe.states)} states of exact optimal trajectories from the oscillator's initial "
        "distribution (hjbcheck.training.probe.LQRProbe, seed 0; kept where analytic.lqr.bound_validity "
        "proves the bound inactive along the trajectory: all of them), the same states and "
        "code for every method. Wall time to each threshold, evaluations excluded (VIP: the "
        "trainer's time_s). One process, torch threads "
        f"{torch.get_num_threads()}, BLAS 1 thread in the trainer; shared 2-core machine, load "
        f"average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min) at the start; "
        f"whole benchmark {wall:.0f} s. Budget per method {args.budget_s:g} s of training "
        f"time, VIP at most {args.steps_max} environment steps, seed {args.seed}."), "",
        f"Code: {args.code}.", "",
        ("Supervised fit: VIP's value network (128-128 tanh, same init code), Adam "
        f"{VIPConfig().lr_critic:g}, batch {FIT_BATCH}, loss mean (V - V*)^2 / mean V*^2 + "
        "mean |grad V - grad V*|^2 / mean |grad V*|^2 on the exact LQR labels (on the box the "
        "labels are the unconstrained -x'Px also where the bound is active; the evaluation "
        "states are all bound-valid). VIP: `hjbcheck.training.loop.train` with the default TrainConfig "
        f"(8 envs, 1 update per step) resumed every {args.eval_every} steps."), "",
        (f"rms |grad V*| is {scales[0]:.3g} on the evaluation states and {scales[1]:.3g} on the "
         "box: the same absolute error is a larger relative error here than on the box, where "
         "the last fit row measures it."), "",
        f"| method | {heads} | best error |",
        "|---|" + "---|" * len(THRESHOLDS) + "---|",
    ]
    for label, p in fits.items():
        cells = " | ".join(_time_cell(p, lv, "updates") for lv in THRESHOLDS)
        lines.append(f"| fit, {label} | {cells} | {p.best[0]:.4f} |")
    cells = " | ".join(_time_cell(box_eval, lv, "updates") for lv in THRESHOLDS)
    lines.append(f"| fit on the box, error on 4096 box states (the fit's own measure; not the "
                 f"evaluation set) | {cells} | {box_eval.best[0]:.4f} |")
    for label, (p, _) in vips.items():
        cells = " | ".join(_time_cell(p, lv, "steps") for lv in THRESHOLDS)
        lines.append(f"| VIP {label} | {cells} | {p.best[0]:.4f} (step {p.best[1]}) |")
    lines += ["", "Ratio VIP time / supervised time:", "",
              f"| VIP config | against the fit on | {heads} |",
              "|---|---|" + "---|" * len(THRESHOLDS)]
    for vlabel, (vp, _) in vips.items():
        for flabel, fp in fits.items():
            cells = " | ".join(_ratio_cell(vp, fp, lv) for lv in THRESHOLDS)
            lines.append(f"| {vlabel} | {flabel.split(' (')[0]} | {cells} |")
    lines.append("")
    rollout_fit = list(fits.values())[1]
    for label, (p, last) in vips.items():
        if TARGET in p.reached and TARGET in rollout_fit.reached:
            ratio = p.reached[TARGET][0] / max(rollout_fit.reached[TARGET][0], 1e-9)
            verdict = "met" if ratio <= TARGET_RATIO else "not met"
            outcome = (f"reached {TARGET:.0%} in {p.reached[TARGET][0]:.1f} s, {ratio:.1f}x "
                       f"the fit on the rollout states: target (within {TARGET_RATIO:g}x) "
                       f"{verdict}")
        else:
            outcome = (f"{TARGET:.0%} {_not_reached(p, args.budget_s, 'step')}: target "
                       f"(within {TARGET_RATIO:g}x) not met")
        lines.append(f"- VIP {label}: {outcome}. At the end (step {p.count}): grad V rel L2 "
                     f"{last['grad_rel_l2']:.3g}, value rel L2 {last['value_rel_l2']:.3g}, "
                     f"{int(last['updates'])} updates, "
                     f"{last['wall_s']:.0f} s wall with evaluations and reloads.")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
