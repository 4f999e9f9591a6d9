"""Benchmark: the training cost of every registered algorithm on the oscillator, in one process.

Section "Training cost per method" (benchmarks/results/training-cost-per-method.md). Every algorithm
of hjbcheck.algorithms.registry.ALGORITHMS (one whose optional extra is missing is skipped, with the
reason) trains `--steps` environment steps on the oscillator through hjbcheck.training.loop.train
with the settings that the study file `--study` (default studies/osc_baselines.toml) gives its
variant (VIP and vip-novgi with studies/oscillator_vip.toml, the baselines with their defaults), one
torch thread. The methods take turns, round-robin, `--rounds` times (every second round in reverse
order), so that a change of the machine's load falls on all of them; reported per method is the
least time per environment step over the rounds (the trainer's time_s: acting, environment and
updates, not logging or checkpoints), its ratio to VIP's of the same process, where in the window
the first update and the first actor update fall (from the configs), and the full-budget estimate
beside the training time the study's runs measured (`--study-results`, the "Runs" table of its
results.md).

    .venv/bin/python benchmarks/bench_training_cost.py [--steps 1000] [--rounds 2] \
        [--steps-for ctmbrl=500] [--algos vip,maddpg] [--seed 111] \
        [--study studies/osc_baselines.toml] \
        [--study-results paper_figs/osc_baselines/results.md] [--no-write]

For a quick try: `--steps 100 --rounds 1 --algos vip,maddpg --no-write`.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from results import code_version, command_line, publish

from hjbcheck import tasks
from hjbcheck.algorithms.registry import ALGORITHMS, get_algorithm
from hjbcheck.study import Job, expand, load_study
from hjbcheck.support import config as hconfig
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train

SECTION = "Training cost per method"
REFERENCE = "vip"


@dataclass
class Method:
    """One registered algorithm: the study's settings for it and what its rounds measured."""

    name: str
    variant: str | None
    """The study variant whose settings it trains with (None: not in the study, defaults)."""
    job: Job
    steps: int
    on_policy: bool = False
    skipped: str | None = None
    window_s: list[float] = field(default_factory=list)
    """time_s of each round's `steps` steps."""
    steady_s: list[float] = field(default_factory=list)
    """Per step, each round, from the first log row after the first actor update on."""
    cpu_s: list[float] = field(default_factory=list)
    """Process CPU time of each round's whole train call (logging and checkpoint included)."""
    updates: int = 0

    @property
    def per_step(self) -> float:
        return min(self.window_s) / self.steps

    @property
    def steady(self) -> float | None:
        return min(self.steady_s) if self.steady_s else None

    def estimate(self, budget: int) -> float:
        """Seconds for `budget` steps: the window's least time, the rest at the after-actors
        rate (the window's rate where there is none)."""
        rest = self.steady if self.steady is not None else self.per_step
        return min(self.window_s) + rest * max(budget - self.steps, 0)


def _jobs(study_path: Path, steps: int, seed: int) -> dict[str, Job]:
    """The study's job for each algorithm it trains (the first variant of that algorithm)."""
    study = load_study(study_path)
    with tempfile.TemporaryDirectory() as tmp:
        jobs = expand(study, tmp, steps=steps, seeds=[seed])
    out: dict[str, Job] = {}
    for job in jobs:
        out.setdefault(job.algo, job)
    return out


def _default_job(name: str, steps: int, seed: int) -> Job:
    """An algorithm the study lacks: the default TrainConfig and algorithm config."""
    spec = get_algorithm(name)
    return Job(variant="", seed=seed, algo=name, task="oscillator",
               task_params=tasks.make("oscillator").params(),
               train=hconfig.to_dict(TrainConfig()),
               algo_config=hconfig.to_dict(spec.make_config()), steps=steps, run="",
               audit_dir="", audit={})


def _run_config(job: Job) -> RunConfig:
    """The job's settings, built as hjbcheck.study builds them for its runs."""
    return RunConfig(
        train=hconfig.from_dict(TrainConfig, job.train, "train"),
        algo=get_algorithm(job.algo).make_config(job.algo_config))


def first_updates(method: Method) -> tuple[int, int | None, str]:
    """(step of the first update, step of the first actor update or None, how the actors
    start), steps counted from 1, read off the config as the trainer and the algorithm use
    it: an on-policy method updates once its rollout of replay_size transitions is full, an
    off-policy one once the buffer holds batch_size; the actors then start at once, from
    environment step actor_delay_steps on, or (off-policy evaluation/improvement phases, DPI)
    after evaluation_steps updates."""
    config = _run_config(method.job)
    tc, ac = config.train, config.algo
    n = tc.n_envs
    if method.on_policy:
        period = ac.replay_size // n
        return period, period, f"every update (one per {period} steps) trains the actors"
    first = -(-ac.batch_size // n)
    if hasattr(ac, "actor_delay_steps"):
        # update(batch, step) gets the 0-based step and trains the actors when step >= delay.
        return first, max(first, ac.actor_delay_steps + 1), \
            f"actors from step index {ac.actor_delay_steps} on (actor_delay_steps)"
    if hasattr(ac, "evaluation_steps") and hasattr(ac, "improvement_steps"):
        actor = first + ac.evaluation_steps // tc.updates_per_step
        return first, actor, (f"{ac.evaluation_steps} evaluation updates, then "
                              f"{ac.improvement_steps} improvement updates, in turn")
    if hasattr(ac, "policy_delay"):
        return first, first, f"actors every policy_delay = {ac.policy_delay} updates, from the first"
    return first, first, "actors in every update"


def measure(method: Method, tmp: Path, round_: int) -> None:
    """One training of `method.steps` steps; appends its times to the method's lists."""
    job = method.job
    out = tmp / f"{method.name}-{round_}.pt"
    cpu0 = time.process_time()
    run = train(tasks.from_params(job.task_params), method.name, _run_config(job),
                seed=job.seed, steps=method.steps, out=out, progress=False)
    method.cpu_s.append(time.process_time() - cpu0)
    curves = run.curves
    steps, time_s = list(curves["step"]), list(curves["time_s"])
    method.window_s.append(time_s[-1])
    method.updates = int(curves["updates"][-1])
    first, actor, _ = first_updates(method)
    # An on-policy method updates once per rollout: the span must hold whole rollouts.
    period = first if method.on_policy else 1
    start = next((i for i, s in enumerate(steps)
                  if actor is not None and s >= actor and (steps[-1] - s) % period == 0), None)
    if start is not None and steps[-1] > steps[start]:
        method.steady_s.append((time_s[-1] - time_s[start]) / (steps[-1] - steps[start]))
    out.unlink()
    out.with_suffix(".csv").unlink(missing_ok=True)
    out.with_suffix(".png").unlink(missing_ok=True)


def study_train_s(path: Path) -> tuple[dict[str, tuple[float, int]], str | None]:
    """Mean "train s" of the successful runs per variant, from the "## Runs" table of a study's
    results.md: ({variant: (mean, n)}, None), or ({}, why not) when the file or its table is
    missing or has no such columns. Cells that are not numbers are left out."""
    if not path.is_file():
        return {}, f"{path} does not exist"
    lines = path.read_text().splitlines()
    try:
        start = lines.index("## Runs")
    except ValueError:
        return {}, f"{path} has no '## Runs' section"
    rows = []
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.strip().startswith("|"):
            rows.append([c.strip() for c in line.strip().strip("|").split("|")])
    if not rows or not {"variant", "train s"} <= set(rows[0]):
        return {}, f"the Runs table of {path} has no 'variant' and 'train s' columns"
    head = rows[0]
    col = {k: head.index(k) for k in ("variant", "train s")}
    status = head.index("status") if "status" in head else None
    values: dict[str, list[float]] = {}
    for row in rows[1:]:
        if len(row) != len(head) or re.fullmatch(r"[-: ]+", row[0]):
            continue  # the separator row, or a malformed one
        if status is not None and row[status] != "ok":
            continue
        try:
            value = float(row[col["train s"]])
        except ValueError:
            continue
        if math.isfinite(value):
            values.setdefault(row[col["variant"]], []).append(value)
    return {k: (statistics.mean(v), len(v)) for k, v in values.items()}, None


def _section(command, methods, args, budget, study_times, study_note, load, load_end) -> str:
    ran = [m for m in methods if m.skipped is None]
    ref = next(m for m in ran if m.name == REFERENCE)
    fewer = [f"{m.name} {m.steps}" for m in ran if m.steps != args.steps]
    spread, widest = max((max(m.window_s) / min(m.window_s) - 1, m.name) for m in ran)
    rounds = (f"{args.rounds} rounds (every second in reverse order)" if args.rounds > 1
              else "1 round")
    lines = [f"## {SECTION}", "", f"Command: `{command}`", "",
             (f"Every algorithm of `hjbcheck.algorithms.registry.ALGORITHMS` on the oscillator, "
              f"`hjbcheck.training.loop.train` with the settings `{args.study}` gives it (VIP and "
              "vip-novgi: studies/oscillator_vip.toml; the baselines: their defaults), seed "
              f"{args.seed}, {args.steps} environment steps per measurement"
              + (f" (**fewer for {', '.join(fewer)}**, set with --steps-for)" if fewer else "")
              + f", in one process, {torch.get_num_threads()} torch thread. The methods take "
              f"turns, {rounds}; 'ms/step' is the **least** over the rounds of the trainer's "
              "time_s per environment step (acting, environment and updates; not logging, "
              "probe or checkpoints), 'rounds' each round's, 'vs "
              f"{REFERENCE}' the ratio to `{REFERENCE}`'s least. 'CPU' is the process CPU time "
              "of the whole train call per step (logging included; least over the rounds), "
              f"less sensitive than wall time to the other processes, 'CPU vs {REFERENCE}' its "
              f"ratio to {REFERENCE}'s. Shared 2-core machine "
              f"with other work on it: load average {load[0]:.2f} / {load[1]:.2f} / "
              f"{load[2]:.2f} at the start, {load_end[0]:.2f} / {load_end[1]:.2f} / "
              f"{load_end[2]:.2f} at the end."
              + (f" One method's rounds differ by up to {100 * spread:.0f} % ({widest}): "
                 "read the wall-time ratios with that uncertainty." if args.rounds > 1
                 else "")), "",
             ("The window is not the same phase for every method. The off-policy methods "
              "update in every step once the buffer holds batch_size transitions; the "
              "on-policy ones (IPI, HJBPPO, MAPPO) once per rollout of replay_size "
              "transitions; VIP and CT-MBRL train no actor before step 500 "
              "(actor_delay_steps); DPI alternates evaluation and improvement updates. "
              "'first update / actor' is, from each config, the step (counted from 1) whose "
              "update is the first, and the first that trains an actor (how the actors start: "
              "below the table); 'updates' the updates the window held. 'after actors' is the "
              "time per step from the first log row after the first actor update to the "
              "window's end (whole rollouts for the on-policy methods; least over the rounds; "
              "'-' where the window ends first)."), "",
             (f"'est. {budget}' is the study's budget of {budget} steps at the window's time "
              f"per step ('window x {budget}'), and the window's time plus the remaining steps "
              "at the 'after actors' rate ('extrapolated'; nearer the cost of a method whose "
              "actors start late in the window). 'study train s' is the mean time_s of the "
              f"study's runs (`{args.study_results}`, its Runs table), which ran at other times "
              "beside other loads; 'study / est.' divides it by the extrapolated estimate: "
              "how far that load stretched each method."
              + (f" Study times not available: {study_note}." if study_note else "")), "",
             f"Code: {code_version()}.", "",
             (f"| algo | study variant | steps | updates | first update / actor | ms/step | "
              f"rounds (ms/step) | vs {REFERENCE} | after actors (ms/step) | CPU (ms/step) | "
              f"CPU vs {REFERENCE} | "
              f"est. {budget}: window x {budget} (s) | est. {budget}: extrapolated (s) | "
              "study train s (runs) | study / est. |"),
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    starts = []
    for m in methods:
        variant = m.variant or "(not in the study: defaults)"
        if m.skipped is not None:
            lines.append(f"| {m.name} | {variant} | skipped: {m.skipped} |" + " |" * 12)
            continue
        first, actor, how = first_updates(m)
        starts.append(f"- {m.name}: {how}.")
        actor_cell = "-" if actor is None else \
            (f"{actor}" if actor <= m.steps else f"{actor} (after the window)")
        est = m.estimate(budget)
        study = study_times.get(m.variant or "")
        cells = [m.name, variant, str(m.steps), str(m.updates), f"{first} / {actor_cell}",
                 f"{1e3 * m.per_step:.2f}",
                 ", ".join(f"{1e3 * t / m.steps:.2f}" for t in m.window_s),
                 f"{m.per_step / ref.per_step:.2f}",
                 "-" if m.steady is None else f"{1e3 * m.steady:.2f}",
                 f"{1e3 * min(m.cpu_s) / m.steps:.2f}",
                 f"{min(m.cpu_s) / m.steps / (min(ref.cpu_s) / ref.steps):.2f}",
                 f"{m.per_step * budget:.0f}",
                 f"{est:.0f}", "-" if study is None else f"{study[0]:.0f} ({study[1]})",
                 "-" if study is None else f"{study[0] / est:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "How the actors start (from the configs):", "", *starts]
    return "\n".join(lines) + "\n"


def _steps_for(parser, items: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in ALGORITHMS or not value.isdigit() or int(value) < 1:
            parser.error(f"--steps-for {item!r}: expected NAME=STEPS with NAME a registered "
                         "algorithm, e.g. ctmbrl=500")
        out[name] = int(value)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000,
                        help="environment steps per measurement (default %(default)s)")
    parser.add_argument("--steps-for", action="append", default=[], metavar="NAME=STEPS",
                        help="another step count for one algorithm (repeatable)")
    parser.add_argument("--rounds", type=int, default=2, help="round-robin rounds (2)")
    parser.add_argument("--algos", default=",".join(ALGORITHMS),
                        help="registered algorithms to measure (default: all; vip needed)")
    parser.add_argument("--seed", type=int, default=111)
    parser.add_argument("--study", type=Path, default=Path("studies/osc_baselines.toml"))
    parser.add_argument("--study-results", type=Path,
                        default=Path("paper_figs/osc_baselines/results.md"))
    parser.add_argument("--no-write", action="store_true", help="print only, write no results file")
    args = parser.parse_args(argv)
    names = args.algos.split(",")
    unknown = [n for n in names if n not in ALGORITHMS]
    if unknown:
        parser.error(f"--algos: unknown {', '.join(unknown)}; known: {', '.join(ALGORITHMS)}")
    if REFERENCE not in names:
        parser.error(f"--algos must include {REFERENCE!r}, the reference of the ratios")
    if args.steps < 1 or args.rounds < 1:
        parser.error("--steps and --rounds must be positive")
    steps_for = _steps_for(parser, args.steps_for)
    torch.set_num_threads(1)
    command = command_line(__file__, argv)
    study = load_study(args.study)
    jobs = _jobs(args.study, args.steps, args.seed)
    task = tasks.make(study.task, **study.task_params)
    methods = []
    for name in names:
        job = jobs.get(name) or _default_job(name, args.steps, args.seed)
        m = Method(name, job.variant or None, job, steps_for.get(name, args.steps))
        try:  # builds it once untimed: imports, and a missing extra's UserError
            built = get_algorithm(name).build(task, _run_config(job).algo, seed=args.seed)
            m.on_policy = built.requirements.on_policy
        except UserError as exc:
            m.skipped = str(exc).splitlines()[0]
        methods.append(m)
    study_times, study_note = study_train_s(args.study_results)
    load = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            order = methods if r % 2 == 0 else methods[::-1]
            for m in order:
                if m.skipped is None:
                    measure(m, Path(tmp), r)
                    print(f"round {r + 1} {m.name}: {1e3 * m.window_s[-1] / m.steps:.2f} "
                          "ms/step", flush=True)
    assert torch.get_num_threads() == 1  # nothing the library did changed it
    publish(SECTION, _section(command, methods, args, study.steps, study_times, study_note,
                              load, os.getloadavg()), write=not args.no_write)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
