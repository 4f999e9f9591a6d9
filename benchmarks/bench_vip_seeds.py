"""Benchmark: VIP and VIP without VGI on the oscillator over seeds, audited against LQR.

For each algorithm (default vip and vip-novgi) and seed (default 111..115, the first five of
the paper's 111-120), trains a default run with hjbcheck.training.loop.train (the demo's 5000 steps by
default) into OUT_DIR/ALGO/seedSEED/run.pt and audits it with hjbcheck.audit_critic (the call
behind `hjbcheck audit`, default settings: 512 states per distribution, seed 0). Reported per
run, on the audit's "trajectory" states (optimal trajectories from the initial distribution,
ground truth LQR where the bound is inactive, trajectory optimisation where it is not):

- value, gradient and policy relative L2 errors (against V*, grad V*, u*);
- the mean discounted return of the learned policy from the audit's initial states, under the
  task's random dt, against the return of the LQR law u = clip(-Kx) on the same initial
  states and the same dt draws (the audit's `compare`), as the gap (J_LQR - J) / |J_LQR|, and
  the audit's own gap against the continuous-time optimum mean V*(x0).

Targets (issue 3): gradient error <= 5 %, value error <= 5 %, return within 2 % of the LQR
return. Runs already complete in OUT_DIR are audited without training again; a run file with
fewer steps (an interrupted run) is resumed; one trained with other settings than the defaults
is refused (runs are matched by settings, not by code: use a fresh OUT_DIR after a change).
Runs can train in parallel (--jobs); the audits run one after the other.

Prints the table and writes the section "VIP and VIP w/o VGI over seeds"
(benchmarks/results/vip-and-vip-w-o-vgi-over-seeds.md).

    .venv/bin/python benchmarks/bench_vip_seeds.py [--seeds 111,112,113,114,115] \
        [--steps 5000] [--out-dir runs/bench_vip_seeds] [--jobs 1] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch
from results import code_version, command_line, map_jobs, publish

from analytic import lqr
from hjbcheck import audit_critic, tasks
from hjbcheck.algorithms.registry import get_algorithm
from hjbcheck.support.config import to_dict
from hjbcheck.support.files import write_text
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import DEFAULT_STEPS, train
from hjbcheck.training.runfile import load_run

SECTION = "VIP and VIP w/o VGI over seeds"
ALGOS = ("vip", "vip-novgi")
DEFAULT_SEEDS = (111, 112, 113, 114, 115)
TARGETS = {"gradient": 0.05, "value": 0.05, "return_gap_lqr": 0.02}
METRICS = (  # key, column heading
    ("value", "value rel L2"),
    ("gradient", "grad V rel L2"),
    ("policy", "policy rel L2"),
    ("return_gap_lqr", "return gap vs LQR"),
    ("return_gap_opt", "return gap vs V*(x0)"),
    ("train_s", "training time (s)"),
)




def run_path(out_dir: Path, algo: str, seed: int) -> Path:
    return out_dir / algo / f"seed{seed}" / "run.pt"


def train_one(algo: str, seed: int, steps: int, path: str, threads: int) -> dict:
    """Train (or finish) one default oscillator run; in a worker process with --jobs > 1."""
    torch.set_num_threads(threads)
    path = Path(path)
    done = 0
    if path.exists():
        previous = load_run(path)
        default = RunConfig(train=TrainConfig(), algo=get_algorithm(algo).make_config())
        if to_dict(previous.config) != to_dict(default) or \
                previous.task.params() != tasks.make("oscillator").params():
            raise SystemExit(f"{path} was trained with other settings than today's defaults; "
                             "use another --out-dir")
        done = previous.steps
    if done > steps:
        raise SystemExit(f"{path} has {done} steps, more than --steps {steps}; "
                         "use another --out-dir")
    if done == steps:
        return {"algo": algo, "seed": seed, "trained": "existing run"}
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    train(tasks.make("oscillator"), algo, seed=seed, steps=steps, out=path, resume=done > 0,
          progress=False)
    how = f"resumed from step {done}" if done else "trained"
    return {"algo": algo, "seed": seed, "trained": how, "wall_s": time.perf_counter() - t0}


def audit_one(path: Path, cache_dir: Path) -> dict:
    """The audit's numbers for one run, with the LQR law compared on the same rollouts."""
    run = load_run(path)
    solution = lqr.solve_problem(run.task)
    task = run.task

    def lqr_law(x):
        return task.clip_action(solution.control(x))

    result = audit_critic(run.critic, task, policy=run.algo.policy, models=run.algo.models,
                          cache_dir=cache_dir, compare={"lqr": lqr_law},
                          source=f"{path} ({run.algo_name}, seed {run.seed})")
    audit = result.to_dict()
    lqr_return = audit["dt_sweep"]["policies"]["lqr"]["random_dt"]["mean_return"]
    own = audit["policy"]["return"]
    gap = (lqr_return - own) / abs(lqr_return) if own is not None else math.inf
    return {
        "value": audit["value"]["rel_l2"],
        "gradient": audit["gradient"]["rel_l2"],
        "policy": audit["policy"]["rel_l2"],
        "return": own,
        "lqr_return": lqr_return,
        "optimal_return": audit["policy"]["optimal_return"],
        "return_gap_lqr": gap,
        "return_gap_opt": audit["policy"]["return_gap"],
        "lqr_gap_opt": (audit["policy"]["optimal_return"] - lqr_return)
        / abs(audit["policy"]["optimal_return"]),
        "train_s": run.curves["time_s"][-1],
        "steps": run.steps,
        "states": audit["ground_truth"]["n_states"],
        "methods": audit["ground_truth"]["methods"],
        "rollouts": audit["policy"]["return_how"]["count"],
    }


def _num(v) -> float:
    return math.inf if v is None else float(v)


def _passes(row: dict) -> list[str]:
    """The targets a run misses (empty: all met)."""
    return [k for k, limit in TARGETS.items() if not _num(row[k]) <= limit]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default=",".join(map(str, DEFAULT_SEEDS)),
                        help="comma-separated training seeds (default 111,...,115)")
    parser.add_argument("--algos", default=",".join(ALGOS),
                        help="comma-separated algorithms (default vip,vip-novgi)")
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS,
                        help=f"environment steps per run (default {DEFAULT_STEPS}, the demo's)")
    parser.add_argument("--out-dir", default="runs/bench_vip_seeds",
                        help="where the runs go (default runs/bench_vip_seeds); complete runs "
                             "there are audited without training again")
    parser.add_argument("--jobs", type=int, default=1,
                        help="runs trained in parallel (default 1: the machine is shared)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per training process (default 1)")
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        parser.error(f"--seeds {args.seeds!r}: expected comma-separated integers")
    algos = args.algos.split(",")
    unknown = [a for a in algos if a not in ALGOS]
    if unknown:
        parser.error(f"--algos: unknown {', '.join(unknown)}; choose from {', '.join(ALGOS)}")
    for name in ("steps", "jobs", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1")

    torch.set_num_threads(args.threads)
    out_dir = Path(args.out_dir)
    load = os.getloadavg()
    args.code = code_version()  # at the start: the sources this process imported
    wall0 = time.perf_counter()
    jobs = [(a, s, args.steps, str(run_path(out_dir, a, s)), args.threads)
            for a in algos for s in seeds]
    trained = map_jobs(train_one, jobs, args.jobs)
    train_wall = time.perf_counter() - wall0
    for t in trained:
        print(f"{t['algo']} seed {t['seed']}: {t['trained']}"
              + (f" in {t['wall_s']:.0f} s" if "wall_s" in t else ""), flush=True)

    rows = {}
    for algo in algos:
        for seed in seeds:
            rows[algo, seed] = audit_one(run_path(out_dir, algo, seed), out_dir / "cache")
            r = rows[algo, seed]
            print(f"{algo} seed {seed}: " + ", ".join(
                f"{k} {_num(r[k]):.4g}" for k, _ in METRICS), flush=True)
    write_text(out_dir / "results.json", json.dumps(
        {f"{a}/{s}": r for (a, s), r in rows.items()}, indent=1))

    command = command_line(__file__, argv)
    text = _section(command, args, algos, seeds, rows, trained, load, train_wall,
                    time.perf_counter() - wall0)
    publish(SECTION, text, write=not args.no_write)
    return 0


def _stats(values) -> tuple[float, float, float, float]:
    v = np.array([_num(x) for x in values], dtype=float)
    std = float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
    return float(np.mean(v)), std, float(np.min(v)), float(np.max(v))


def _section(command, args, algos, seeds, rows, trained, load, train_wall, wall) -> str:
    first = rows[algos[0], seeds[0]]
    fresh = sum(1 for t in trained if "wall_s" in t)
    lqr_gap = np.array([r["lqr_gap_opt"] for r in rows.values()])
    steps_note = ("the demo's" if args.steps == DEFAULT_STEPS else
                  f"{'fewer' if args.steps < DEFAULT_STEPS else 'more'} than the demo's "
                  f"{DEFAULT_STEPS}")
    lines = [
        f"## {SECTION}", "",
        f"Command: `{command}`", "",
        (f"Default runs (`hjbcheck.training.loop.train`, default TrainConfig and VIPConfig) on the "
         f"oscillator, {args.steps} environment steps each ({steps_note}), seeds "
         f"{', '.join(map(str, seeds))}; "
         f"each audited by `hjbcheck.audit_critic` with its defaults ({first['states']} "
         f"trajectory states, ground truth {first['methods']}, audit seed 0). Errors are "
         "relative L2 on the trajectory states; returns are the mean discounted return of the "
         f"{first['rollouts']} rollouts from the audit's initial states under dt ~ "
         "U(task.dt_range), the LQR law clip(-Kx) on the same states and dt draws, and the "
         "continuous-time optimum mean V*(x0). Gap = (reference - J) / |reference|. The LQR "
         f"law's own gap to V*(x0) (sampled-data hold) is {lqr_gap.min():.2e} to "
         f"{lqr_gap.max():.2e}."), "",
        (f"Training: {fresh} of {len(trained)} runs trained by this command, {args.jobs} at a "
         f"time, {args.threads} torch thread(s) each, in {train_wall:.0f} s wall; the training "
         "time column is the trainer's time_s. Shared 2-core machine, load average "
         f"{load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} at the start; whole benchmark "
         f"{wall:.0f} s."), "",
        f"Code: {args.code}.", "",
        "Mean ± std (sample std over seeds) [min, max]:", "",
        "| algo | " + " | ".join(h for _, h in METRICS) + " | runs meeting all targets |",
        "|---|" + "---|" * len(METRICS) + "---|",
    ]
    for algo in algos:
        cells = []
        for key, _ in METRICS:
            m, s, lo, hi = _stats(rows[algo, seed][key] for seed in seeds)
            fmt = ".0f" if key == "train_s" else ".4f"
            cells.append(f"{m:{fmt}} ± {s:{fmt}} [{lo:{fmt}}, {hi:{fmt}}]")
        ok = sum(1 for seed in seeds if not _passes(rows[algo, seed]))
        lines.append(f"| {algo} | " + " | ".join(cells) + f" | {ok} / {len(seeds)} |")
    lines += ["", "Per run:", "",
              "| algo | seed | " + " | ".join(h for _, h in METRICS)
              + " | return J | LQR return | targets missed |",
              "|---|---|" + "---|" * (len(METRICS) + 3)]
    for algo in algos:
        for seed in seeds:
            r = rows[algo, seed]
            cells = [f"{_num(r[k]):.0f}" if k == "train_s" else f"{_num(r[k]):.4f}"
                     for k, _ in METRICS]
            missed = ", ".join(_passes(r)) or "none"
            lines.append(f"| {algo} | {seed} | " + " | ".join(cells)
                         + f" | {_num(r['return']):.5f} | {_num(r['lqr_return']):.5f} | "
                         f"{missed} |")
    lines += ["", ("Targets (gradient <= 5 %, value <= 5 %, return within 2 % of the LQR "
                   "return), judged on the mean over seeds:"), ""]
    for algo in algos:
        verdicts = []
        for key, limit in TARGETS.items():
            m = _stats(rows[algo, seed][key] for seed in seeds)[0]
            verdicts.append(f"{key} {m:.4f} {'<=' if m <= limit else '>'} {limit:g}: "
                            f"{'PASS' if m <= limit else 'FAIL'}")
        lines.append(f"- {algo}: " + "; ".join(verdicts))
    if set(ALGOS) <= set(algos):
        diff = [_num(rows["vip", s]["gradient"]) - _num(rows["vip-novgi", s]["gradient"])
                for s in seeds]
        lower = sum(d < 0 for d in diff)
        m, s, lo, hi = _stats(diff)
        lines += ["", (f"VGI and the gradient error, paired by seed (vip minus vip-novgi): "
                       f"{m:+.4f} ± {s:.4f} [{lo:+.4f}, {hi:+.4f}]; vip lower on {lower} of "
                       f"{len(seeds)} seeds. The paper claims VGI lowers the gradient error: "
                       + ("this measurement agrees." if m < 0 and lower > len(seeds) / 2
                          else "this measurement does not show it."))]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
