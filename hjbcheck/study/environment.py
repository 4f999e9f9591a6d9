"""An environment task's audit in a study: the task has no analytic truth, so each run gets the
Monte-Carlo audit of `hjbcheck audit` (audit.json and report.md, hjbcheck.audit.monte_carlo) and
beside it policy-return.json, the returns of the run's deterministic policy that the study's
tables compare."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from hjbcheck.support import files

__all__ = ["EPISODES", "POLICY_RETURN", "POLICY_RETURN_SCHEMA", "audit_environment_run",
           "monte_carlo_settings"]

# Beside an environment task's Monte-Carlo audit.json: the policy's returns (mean over the
# audit's states; over EPISODES episodes of the task, the same for every run).
POLICY_RETURN = "policy-return.json"
POLICY_RETURN_SCHEMA = "hjbcheck.study.policy_return/1"
EPISODES = 100


# wired to the audit library by the lead
def _audit_command(argv: list[str], run: bool) -> argparse.Namespace:
    """`hjbcheck audit`'s options parsed from `argv` by its own parser (its defaults and
    checks); with `run`, that audit run on them, its summary on stdout suppressed (the study
    has results.md)."""
    import contextlib
    import io

    from hjbcheck.commands import audit as command

    parser = argparse.ArgumentParser(prog="hjbcheck audit")
    command.add_arguments(parser)
    args = parser.parse_args(argv)
    if run:
        with contextlib.redirect_stdout(io.StringIO()):
            command.run(args)
    return args


def monte_carlo_settings(given: dict) -> dict:
    """The jobs' Monte-Carlo audit settings from the study file's [audit] `given` (seed,
    mc_states, mc_dt, episodes): {"method": "monte_carlo", "states", "dt", "seed",
    "episodes"}, `hjbcheck audit`'s defaults (and EPISODES) for those it leaves out."""
    defaults = _audit_command(["run.pt"], run=False)
    return {"method": "monte_carlo", "states": given.get("mc_states", defaults.mc_states),
            "dt": given.get("mc_dt", defaults.mc_dt), "seed": given.get("seed", defaults.seed),
            "episodes": given.get("episodes", EPISODES)}


def _episode_returns(env, policy, count: int, seed: int):
    """Discounted returns (count,) of `policy` over `count` episodes of the task from its
    initial states at its own dt law, discounted from each episode's start as the trainer's
    returns are; seeded, so every run meets the same episodes (and dt draws)."""
    import numpy as np

    env.seed(int(seed))
    x = env.reset(count)
    t, total = np.zeros(count), np.zeros(count)
    for _ in range(env.episode_steps):
        dt = env.draw_dt(count)
        s = env.step(env.clip_action(np.asarray(policy(x, dt), dtype=float)), dt)
        total += np.exp(-env.rho * t) * s.discounted_reward
        t, x = t + dt, s.x_next
    return total


def audit_environment_run(run_file: str, audit_dir: str, settings: dict) -> None:
    """Audit the run file of an environment task into `audit_dir`.

    First `hjbcheck audit RUN.pt` itself (the Monte-Carlo audit.json and report.md), then
    policy-return.json with the run's deterministic policy's returns: the mean over the audit's
    states of the Monte-Carlo value the audit compares V with (audit.json keeps only the
    comparison), and the mean over the task's episodes (`_episode_returns`), the one return
    every run of a study is measured on alike.

    Parameters
    ----------
    run_file : str
        The run file (hjbcheck.training.runfile).
    audit_dir : str
        Where the audit's files go.
    settings : dict
        `monte_carlo_settings`'s: states, dt, seed, episodes.
    """
    import numpy as np

    from hjbcheck import tasks
    from hjbcheck.audit.environment import monte_carlo
    from hjbcheck.training.runfile import load_run

    a = settings
    _audit_command([run_file, "--out", audit_dir, "--mc-states", str(a["states"]),
                    "--mc-dt", repr(a["dt"]), "--seed", str(a["seed"])], run=True)
    run = load_run(run_file)
    # The audit's states and rollouts (monte_carlo.audit_run): the same seed and dt.
    env = tasks.environment(run.task, a["seed"])
    policy = monte_carlo.policy_of(run.algo)
    states = monte_carlo.sample_states(env, policy, a["states"], a["seed"])
    value = monte_carlo.monte_carlo_value(env, policy, states, dt=a["dt"], seed=a["seed"])
    episodes = _episode_returns(env, policy, a["episodes"], a["seed"])
    files.write_json(Path(audit_dir) / POLICY_RETURN, {
        "schema": POLICY_RETURN_SCHEMA, "method": "monte_carlo",
        "source": f"{run_file} ({run.algo_name}, seed {run.seed}, {run.steps} steps)",
        "settings": {k: a[k] for k in ("states", "dt", "seed", "episodes")},
        "mean": float(np.mean(value.value)),
        "std": float(np.std(value.value, ddof=1)) if len(value.value) > 1 else None,
        "uncertainty_mean": float(np.mean(value.uncertainty)),
        "episodes": {"count": len(episodes), "steps": run.task.episode_steps,
                     "mean": float(np.mean(episodes)),
                     "standard_error": float(np.std(episodes, ddof=1) / math.sqrt(len(episodes)))
                     if len(episodes) > 1 else None}})
