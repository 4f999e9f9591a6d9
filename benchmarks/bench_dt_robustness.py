"""Benchmark: VIP against the fixed-dt MADDPG baseline when the decision interval changes.

The paper's DT-MARL comparison: a discrete-time method trained at one dt (MADDPG at
MADDPGConfig.train_dt = 0.05) against VIP trained with dt ~ U(task.dt_range), both evaluated at
every dt of the audit's grid (0.01 ... 0.3). For each seed, default vip and maddpg runs (default
configs, 5000 environment steps unless --maddpg-steps gives the baseline more) are trained into
OUT_DIR/ALGO/seedSEED/run.pt (a complete run there is kept), and the VIP run
is audited by hjbcheck.audit_critic with compare = {maddpg policy, LQR law clip(-Kx)}: the
audit's dt sweep rolls every policy out from the same 64 initial states with the same dt
(zero-order hold, fixed dt per rollout) and gives the return gap (mean V*(x0) - J) / |mean
V*(x0)| against the continuous-time optimum. The LQR law's gap is what holding the optimal
feedback over dt costs by itself.

Prints the table and writes the section "VIP and fixed-dt MADDPG across dt"
(benchmarks/results/vip-and-fixed-dt-maddpg-across-dt.md).

    .venv/bin/python benchmarks/bench_dt_robustness.py [--seeds 111,112,113] [--steps 5000] \
        [--maddpg-steps 20000] [--jobs 2] [--out-dir runs/bench_dt_robustness]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from results import code_version, command_line, map_jobs, publish

from analytic import lqr
from hjbcheck import audit_critic, tasks
from hjbcheck.algorithms.baselines.maddpg import MADDPGConfig
from hjbcheck.training.loop import DEFAULT_STEPS, train
from hjbcheck.training.runfile import load_run

SECTION = "VIP and fixed-dt MADDPG across dt"
ALGOS = ("vip", "maddpg")


def train_one(algo: str, seed: int, steps: int, path: str) -> float:
    """Train one default oscillator run (or keep a complete one); its training time_s."""
    torch.set_num_threads(1)
    path = Path(path)
    previous = load_run(path) if path.exists() else None
    if previous is not None and previous.steps == steps:
        return previous.curves["time_s"][-1]
    path.parent.mkdir(parents=True, exist_ok=True)
    run = train(tasks.make("oscillator"), algo, seed=seed, steps=steps, out=path, progress=False,
                force=True)
    return run.curves["time_s"][-1]


def sweep(vip_path: Path, maddpg_path: Path, cache_dir: Path) -> dict:
    """label -> return gaps on the dt grid (and 'dt_grid', 'random_dt' gaps)."""
    vip, maddpg = load_run(vip_path), load_run(maddpg_path)
    task = vip.task
    solution = lqr.solve_problem(task)
    d = audit_critic(vip.critic, task, policy=vip.algo.policy, models=vip.algo.models,
                     cache_dir=cache_dir,
                     compare={"maddpg": maddpg.algo.policy,
                              "lqr": lambda x: task.clip_action(solution.control(x))}).to_dict()
    s = d["dt_sweep"]
    out = {"dt_grid": s["dt_grid"], "count": s["count"]}
    for label, p in s["policies"].items():
        out[label] = {"by_dt": p["return_gap"], "random_dt": p["random_dt"]["return_gap"]}
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="111,112,113", help="comma-separated seeds")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                        help=f"environment steps per run (default {DEFAULT_STEPS})")
    parser.add_argument("--maddpg-steps", type=int, default=None,
                        help="environment steps of the maddpg runs (default: --steps)")
    parser.add_argument("--out-dir", default="runs/bench_dt_robustness",
                        help="where the runs go; a complete run there is not trained again")
    parser.add_argument("--jobs", type=int, default=1, help="runs trained in parallel (default 1)")
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds {args.seeds!r}: expected comma-separated integers")
    args.maddpg_steps = args.maddpg_steps or args.steps
    if min(args.steps, args.maddpg_steps, args.jobs) < 1:
        parser.error("--steps, --maddpg-steps and --jobs must be >= 1")
    steps = {"vip": args.steps, "maddpg": args.maddpg_steps}

    out_dir = Path(args.out_dir)
    load = os.getloadavg()
    code = code_version()
    wall0 = time.perf_counter()

    def path(algo, seed):
        return out_dir / algo / f"seed{seed}" / "run.pt"

    jobs = [(a, s, steps[a], str(path(a, s))) for s in seeds for a in ALGOS]
    times = map_jobs(train_one, jobs, args.jobs)
    sweeps = [sweep(path("vip", s), path("maddpg", s), out_dir / "cache") for s in seeds]
    grid = sweeps[0]["dt_grid"]
    labels = {"audited": "vip (dt ~ U(0.01, 0.1))",
              "maddpg": f"maddpg (trained at dt {MADDPGConfig().train_dt:g})",
              "lqr": "LQR law clip(-Kx)"}

    command = command_line(__file__, argv)
    train_s = {a: np.mean([t for (algo, *_), t in zip(jobs, times) if algo == a]) for a in ALGOS}
    lines = [
        f"## {SECTION}", "",
        f"Command: `{command}`", "",
        (f"Oscillator, default configs, {args.steps} environment steps per vip run and "
         f"{args.maddpg_steps} per maddpg run, seeds "
         f"{', '.join(map(str, seeds))} (mean training time vip {train_s['vip']:.0f} s, maddpg "
         f"{train_s['maddpg']:.0f} s). Return gap (mean V*(x0) - J) / |mean V*(x0)| of each "
         f"policy from the audit's {sweeps[0]['count']} initial states, held over each fixed dt; "
         "mean ± std over seeds (the LQR law is the same for every seed). Shared 2-core "
         f"machine, load average {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the start; "
         f"whole benchmark {time.perf_counter() - wall0:.0f} s."), "",
        f"Code: {code}.", "",
        "| policy | " + " | ".join(f"dt {dt:g}" for dt in grid) + " | dt ~ U(0.01, 0.1) |",
        "|---|" + "---|" * (len(grid) + 1),
    ]
    for key, label in labels.items():
        by_dt = np.array([s[key]["by_dt"] for s in sweeps], dtype=float)
        rand = np.array([s[key]["random_dt"] for s in sweeps], dtype=float)
        cells = [f"{m:.4f} ± {v:.4f}" for m, v in zip(by_dt.mean(0), by_dt.std(0))]
        lines.append(f"| {label} | " + " | ".join(cells)
                     + f" | {rand.mean():.4f} ± {rand.std():.4f} |")
    lines += ["", "Per seed:", "",
              "| policy | seed | " + " | ".join(f"dt {dt:g}" for dt in grid)
              + " | dt ~ U(0.01, 0.1) |",
              "|---|---|" + "---|" * (len(grid) + 1)]
    for key in ("audited", "maddpg"):
        for seed, sw in zip(seeds, sweeps):
            lines.append(f"| {labels[key]} | {seed} | "
                         + " | ".join(f"{v:.4f}" for v in sw[key]["by_dt"])
                         + f" | {sw[key]['random_dt']:.4f} |")
    mean = {k: np.mean([s[k]["by_dt"] for s in sweeps], axis=0) for k in labels}
    train_dt = MADDPGConfig().train_dt
    if train_dt in grid:
        i, last = grid.index(train_dt), len(grid) - 1
        lines += ["", (
            f"At maddpg's own training dt {train_dt:g} its gap is {mean['maddpg'][i]:.3f}, "
            f"vip's {mean['audited'][i]:.4f} and the LQR law's {mean['lqr'][i]:.4f}. "
            + ("At this step count the fixed-dt baseline is not converged at its own dt, so the "
               "table measures its training efficiency as much as its dt sensitivity. "
               if mean["maddpg"][i] > 2 * mean["audited"][i] + 0.01 else "")
            + f"From dt {train_dt:g} to dt {grid[last]:g} maddpg's gap grows by "
            f"{mean['maddpg'][last] - mean['maddpg'][i]:+.3f}, vip's by "
            f"{mean['audited'][last] - mean['audited'][i]:+.3f}, the LQR law's by "
            f"{mean['lqr'][last] - mean['lqr'][i]:+.3f}.")]
    text = "\n".join(lines) + "\n"
    publish(SECTION, text, write=not args.no_write)
    return 0


if __name__ == "__main__":
    sys.exit(main())
