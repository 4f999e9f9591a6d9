"""An environment task's audit in a study: the task has no analytic truth, so each run gets the
Monte-Carlo audit that `hjbcheck audit` writes (hjbcheck.audit.environment.write_audit) and
beside it policy-return.json, the returns of the run's deterministic policy that the study's
tables compare."""

from __future__ import annotations

import math
from pathlib import Path

from hjbcheck.support import files

__all__ = ["EPISODES", "POLICY_RETURN", "POLICY_RETURN_SCHEMA", "audit_environment_run",
           "monte_carlo_settings"]

# Beside an environment task's Monte-Carlo audit.json: the policy's returns (mean over the
# audit's states; over EPISODES episodes of the task, the same for every run).
POLICY_RETURN = "policy-return.json"
# /2: with the zero action's and the scripted policy's returns beside the policy's (a /1 file
# lacks them, so a study redoes its audit)
POLICY_RETURN_SCHEMA = "hjbcheck.study.policy_return/2"
EPISODES = 100


def monte_carlo_settings(given: dict) -> dict:
    """The jobs' Monte-Carlo audit settings from the study file's [audit] `given` (seed,
    mc_states, mc_dt, mc_repeats, gradient_repeats, episodes): {"method": "monte_carlo",
    "states", "dt", "repeats", "gradient_repeats", "seed", "episodes"}, `hjbcheck audit`'s
    defaults (and EPISODES) for those it leaves out."""
    from hjbcheck.audit.environment import DEFAULT_DT, DEFAULT_REPEATS, DEFAULT_STATES
    from hjbcheck.audit.environment.writer import DEFAULT_GRADIENT_REPEATS

    return {"method": "monte_carlo", "states": given.get("mc_states", DEFAULT_STATES),
            "dt": given.get("mc_dt", DEFAULT_DT),
            "repeats": given.get("mc_repeats", DEFAULT_REPEATS),
            "gradient_repeats": given.get("gradient_repeats", DEFAULT_GRADIENT_REPEATS),
            "seed": given.get("seed", 0),
            "episodes": given.get("episodes", EPISODES)}


def _episode_returns(env, policy, count: int, seed: int):
    """Discounted returns (count,) of `policy` over `count` episodes of the task from its
    initial states at its own dt law, discounted from each episode's start as the trainer's
    returns are, stopped at terminal states; seeded, so every run meets the same episodes (and
    dt draws)."""
    from hjbcheck.tasks.rollout import rollout

    return rollout(env, policy, count, seed=seed, steps=env.episode_steps).returns


def audit_environment_run(run_file: str, audit_dir: str, settings: dict,
                          device: str = "cpu") -> None:
    """Audit the run file of an environment task into `audit_dir`.

    First the audit `hjbcheck audit RUN.pt` writes (write_audit: audit.json, report.md and the
    figures), then
    policy-return.json with the run's deterministic policy's returns: the mean over the audit's
    states of the primary Monte-Carlo value the audit compares V with (the task's law; the
    audit's value section), and the mean over the task's episodes (`_episode_returns`), the one
    return every run of a study is measured on alike. Beside each, under "baselines", the zero
    action's and the task's scripted policy's (audit.environment.baselines.reference_policies)
    from the same states and episodes with the same seed, and the paired difference (policy -
    baseline) with its standard error (at the states: FIXED_REPEATS rollouts per state of the
    policy and of each baseline, with the same seeds).

    Parameters
    ----------
    run_file : str
        The run file (hjbcheck.training.runfile).
    audit_dir : str
        Where the audit's files go.
    settings : dict
        `monte_carlo_settings`'s: states, dt, repeats, gradient_repeats (where missing,
        DEFAULT_GRADIENT_REPEATS), seed, episodes.
    device : str
        The torch device of the run's networks.
    """
    import numpy as np

    from hjbcheck import tasks
    from hjbcheck.algorithms.protocol import policy_of
    from hjbcheck.audit.environment import baselines, monte_carlo, write_audit
    from hjbcheck.audit.environment.references import FIXED_REPEATS
    from hjbcheck.audit.environment.sections import ReturnBaseline
    from hjbcheck.audit.environment.writer import DEFAULT_GRADIENT_REPEATS
    from hjbcheck.training.runfile import load_run

    a = settings
    run = load_run(run_file, device=device)
    audit = write_audit(run, audit_dir, states=a["states"], dt=a["dt"], repeats=a["repeats"],
                        gradient_repeats=a.get("gradient_repeats", DEFAULT_GRADIENT_REPEATS),
                        seed=a["seed"], source=run_file)
    value = audit.sections.value  # the primary reference: the task's law
    # The audit's states (references.audit_run: the same seed).
    env = tasks.environment(run.task, a["seed"])
    policy = policy_of(run.algo)
    states = monte_carlo.sample_states(env, policy, a["states"], a["seed"])

    def value_of(pol):  # under the task's law at the audit's states, paired by the seeds
        return monte_carlo.monte_carlo_value(env, pol, states, repeats=FIXED_REPEATS,
                                             seed=a["seed"]).value

    own = value_of(policy)
    at_states = {k: ReturnBaseline(policy=r.name, law=r.description,
                                   **vars(baselines.paired(own, value_of(r.policy))))
                 for k, r in baselines.reference_policies(env).items()}
    episodes = _episode_returns(env, policy, a["episodes"], a["seed"])
    # the same episodes (initial states, dt and other agents' draws) as the policy's
    on_episodes = baselines.returns_beside(env, episodes, a["episodes"], seed=a["seed"],
                                           steps=env.episode_steps)
    files.write_json(Path(audit_dir) / POLICY_RETURN, {
        "schema": POLICY_RETURN_SCHEMA, "method": "monte_carlo", "reference": value.reference,
        "source": f"{run_file} ({run.algo_name}, seed {run.seed}, {run.steps} steps)",
        "settings": {k: a[k] for k in ("states", "dt", "repeats", "seed", "episodes")},
        "mean": value.reference_mean, "std": value.reference_std,
        "uncertainty_mean": value.uncertainty_mean,
        "baselines": {k: b.to_json() for k, b in at_states.items()},
        "episodes": {"count": len(episodes), "steps": run.task.episode_steps,
                     "mean": float(np.mean(episodes)),
                     "standard_error": float(np.std(episodes, ddof=1) / math.sqrt(len(episodes)))
                     if len(episodes) > 1 else None,
                     "baselines": {k: b.to_json() for k, b in on_episodes.items()}}})
