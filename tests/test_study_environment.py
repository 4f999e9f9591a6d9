"""`hjbcheck study` on an environment task (mpe-spread): the Monte-Carlo audit per run, its
metrics in the results, resuming.

A tiny study (vip and maddpg, one seed, 12 steps of 2 copies, tiny networks, a Monte-Carlo audit
of 2 states at dt 0.25) runs through the local executor (worker processes).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mpe2")

from hjbcheck import study as hstudy
from hjbcheck.audit.environment import MONTE_CARLO_SCHEMA
from hjbcheck.executors import SerialExecutor, make_executor
from hjbcheck.support.errors import UserError

pytestmark = pytest.mark.marl

STUDY = """
description = "vip and maddpg on tiny networks"
task = "mpe-spread"
steps = 12
seeds = [1]
[task_params]
episode_steps = 4
[set]
"algo.batch_size" = 8
"algo.observation" = "local"
"train.n_envs" = 2
"train.log_every" = 3
"train.checkpoint_every" = 4
[audit]
mc_states = 2
mc_dt = 0.25
mc_repeats = 4
gradient_repeats = 2
seed = 3
episodes = 6
[variants.vip]
algo = "vip"
[variants.vip.set]
"algo.critic_hidden" = [8]
"algo.model_hidden" = [8]
"algo.actor_hidden" = [8]
"algo.actor_delay_steps" = 0
[variants.maddpg]
algo = "maddpg"
set = { "algo.critic_hidden" = [8], "algo.actor_hidden" = [8] }
"""

ANALYTIC = ("value_rel_l2", "gradient_rel_l2", "policy_rel_l2", "return_gap", "pass")


def _run(path: Path, out: Path, executor, steps=None) -> list[dict]:
    study = hstudy.load_study(path)
    return hstudy.run_study(study, out, executor, hstudy.expand(study, out, steps=steps),
                            progress=False)


def _numbers(records) -> dict:
    return {(r["variant"], r["seed"]): {k: v for k, v in r["metrics"].items()
                                        if k != "train_time_s"} for r in records}


def _policy_value(run_path: str, audit: dict) -> tuple[np.ndarray, np.ndarray]:
    """The Monte-Carlo value of the run's policy and its critic's V at the audit's states,
    computed here from hjbcheck.audit.environment.monte_carlo's parts."""
    import torch

    from hjbcheck import tasks
    from hjbcheck.algorithms.protocol import policy_of
    from hjbcheck.audit.environment import monte_carlo
    from hjbcheck.training.runfile import load_run

    s = audit["settings"]
    run = load_run(run_path)
    env = tasks.environment(run.task, s["seed"])
    policy = policy_of(run.algo)
    states = monte_carlo.sample_states(env, policy, s["states"], s["seed"])
    # the primary reference: the task's law, the audit's repeats
    ref = monte_carlo.monte_carlo_value(env, policy, states, repeats=s["repeats"],
                                        seed=s["seed"]).value
    with torch.no_grad():
        v = run.algo.value(torch.as_tensor(states, dtype=torch.get_default_dtype()))
    return ref, v.double().numpy().reshape(-1)


def _episodes(run_path: str, count: int, seed: int) -> np.ndarray:
    """The run's deterministic policy's discounted returns over `count` seeded episodes of its
    task (as benchmarks/bench_marl_returns.py measures them)."""
    from hjbcheck import tasks
    from hjbcheck.algorithms.protocol import policy_of
    from hjbcheck.training.runfile import load_run

    run = load_run(run_path)
    env = tasks.environment(run.task, seed)
    policy = policy_of(run.algo)
    x = env.reset(count)
    t, total = np.zeros(count), np.zeros(count)
    for _ in range(run.task.episode_steps):
        dt = env.draw_dt(count)
        s = env.step(run.task.clip_action(policy(x, dt)), dt)
        total += np.exp(-run.task.rho * t) * s.discounted_reward
        t, x = t + dt, s.x_next
    return total


def _baseline_episodes(count: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The zero action's and the scripted law's returns on the study's episodes, through the
    rollout engine at the audit's seed."""
    from hjbcheck import tasks
    from hjbcheck.tasks.rollout import rollout, zero_policy
    from hjbcheck.tasks.scripted import scripted_policy

    task = tasks.make("mpe-spread", episode_steps=4)
    env = tasks.environment(task, seed)
    kw = {"seed": seed, "steps": task.episode_steps}
    return (rollout(env, zero_policy(task.action_dim), count, **kw).returns,
            rollout(env, scripted_policy(task).policy, count, **kw).returns)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """The study run once through the local executor: (study file, out dir, records)."""
    d = tmp_path_factory.mktemp("mpe-study")
    path = d / "s.toml"
    path.write_text(STUDY)
    executor = make_executor("local", workers=1)
    try:
        records = _run(path, d / "out", executor)
    finally:
        executor.close()
    assert [r["status"] for r in records] == ["ok", "ok"], records
    return path, d / "out", records


def test_each_run_gets_the_monte_carlo_audit_and_its_metrics(finished):
    _, out, records = finished
    for r in records:
        audit_dir = Path(r["audit"])
        audit = json.loads((audit_dir / "audit.json").read_text())
        assert audit["schema"] == MONTE_CARLO_SCHEMA
        assert {k: audit["settings"][k] for k in ("states", "dt", "repeats", "seed")} == \
            {"states": 2, "dt": 0.25, "repeats": 4, "seed": 3}
        assert audit["value"]["reference"] == "task_law" and audit["value"]["repeats"] == 4
        assert "Monte-Carlo audit" in (audit_dir / "report.md").read_text()
        m = r["metrics"]
        assert m["mc_value_rel_err"] == audit["value"]["rel_l2"]
        assert m["mc_value_uncertainty"] == audit["value"]["uncertainty"]
        # 2 states and 4 repeats of a 12-step run: the gradient may be skipped (its stated
        # uncertainty above half of ||grad V||), and then its columns are empty
        g = audit["gradient"]
        for key, col in (("rel_l2", "fd_gradient_rel_err"),
                         ("uncertainty", "fd_gradient_uncertainty"),
                         ("cosine_mean", "fd_gradient_cosine")):
            assert m[col] == (None if "skipped" in g else g["all"][key])
        assert all(m[k] is None for k in ANALYTIC)
        # mc_return is the mean over the audit's own states of the value V is compared with:
        # that value and the critic's V give the audit's relative error back.
        ref, v = _policy_value(r["run"], audit)
        assert np.linalg.norm(v - ref) / np.linalg.norm(ref) == pytest.approx(
            audit["value"]["rel_l2"], rel=1e-9)
        assert m["mc_return"] == pytest.approx(float(np.mean(ref)), rel=1e-12)
        assert m["eval_return"] == pytest.approx(float(np.mean(_episodes(r["run"], 6, 3))),
                                                 rel=1e-12)
        # Beside them the baselines on the same episodes and states (the same seed and draws).
        zero, scripted = _baseline_episodes(6, 3)
        assert m["eval_return_zero"] == pytest.approx(float(np.mean(zero)), rel=1e-12)
        assert m["eval_return_scripted"] == pytest.approx(float(np.mean(scripted)), rel=1e-12)
        pr = json.loads((audit_dir / hstudy.POLICY_RETURN).read_text())
        own = _episodes(r["run"], 6, 3)
        assert pr["episodes"]["baselines"]["zero_action"]["paired_standard_error"] == \
            pytest.approx(float(np.std(own - zero, ddof=1) / math.sqrt(6)), rel=1e-9)
        assert m["mc_return_zero"] == pr["baselines"]["zero_action"]["mean_return"]
        assert m["mc_value_skill"] == audit["value"]["constant_critic"]["skill"]
        assert m["mc_value_constant_rel_err"] == audit["value"]["constant_critic"]["rel_l2"]
        assert m["fd_gradient_skill"] == audit["gradient"]["all"]["constant_critic"]["skill"]
        const = np.linalg.norm(ref - ref.mean()) / np.linalg.norm(ref)
        assert m["mc_value_constant_rel_err"] == pytest.approx(const, rel=1e-9)
        # The training's own return: the last logged mean of its finished episodes.
        from hjbcheck.training.runfile import read_run_file

        curves = read_run_file(r["run"])["curves"]
        logged = [x for x in curves["return_discounted"] if math.isfinite(x)]
        assert logged and m["train_return"] == logged[-1]

    data = json.loads((out / "results.json").read_text())
    assert data["study"]["audit"] == {"method": "monte_carlo", "states": 2, "dt": 0.25,
                                      "repeats": 4, "gradient_repeats": 2, "seed": 3,
                                      "episodes": 6}
    vip, maddpg = records
    assert data["per_variant"]["maddpg"]["mc_return"]["mean"] == maddpg["metrics"]["mc_return"]
    cosines = [r["metrics"]["fd_gradient_cosine"] for r in (maddpg, vip)]
    if None not in cosines:
        assert data["paired"]["maddpg"]["fd_gradient_cosine"]["mean"] == pytest.approx(
            cosines[0] - cosines[1])
    assert data["per_variant"]["vip"]["value_rel_l2"]["n"] == 0
    md = (out / "results.md").read_text()
    header = next(line for line in md.splitlines() if line.startswith("| variant | algo |"))
    for label in ("V rel L2 (MC)", "V rel L2 constant", "V skill", "grad V rel L2 (FD)",
                  "grad V cos (FD)", "grad V skill", "return (MC)", "zero action (MC)",
                  "scripted (MC)", "return (episodes)", "zero action (episodes)",
                  "scripted (episodes)", "train return"):
        assert f" {label} |" in header, header
    assert "pass rate" not in header and "u rel L2" not in header
    assert "the Monte-Carlo audit's relative L2 errors" in md
    assert "| maddpg | 1 | ok |" in md


def test_a_second_study_skips_every_run(finished):
    path, out, records = finished
    ex = SerialExecutor()
    again = _run(path, out, ex)
    assert [(j.variant, j.seed) for j in ex.ran] == []
    assert [r["state"] for r in again] == ["done", "done"]
    assert _numbers(again) == _numbers(records)


def test_a_partial_or_stale_audit_is_redone_without_training(finished, tmp_path):
    import shutil

    path, out, records = finished
    out2 = tmp_path / "out"
    shutil.copytree(out, out2)
    # Killed between audit.json and policy-return.json: that run's audit is redone.
    vip_audit = Path(str(records[0]["audit"]).replace(str(out), str(out2)))
    (vip_audit / hstudy.POLICY_RETURN).unlink()
    ex = SerialExecutor()
    again = _run(path, out2, ex)
    assert [(j.variant, j.seed) for j in ex.ran] == [("vip", 1)]
    assert [r["state"] for r in again] == ["audit", "done"]
    assert _numbers(again) == _numbers(records)
    # Other Monte-Carlo settings: every audit again, no training.
    for edit in (("mc_dt = 0.25", "mc_dt = 0.5"), ("mc_states = 2", "mc_states = 3"),
                 ("mc_repeats = 4", "mc_repeats = 5"),
                 ("gradient_repeats = 2", "gradient_repeats = 3"),
                 ("seed = 3", "seed = 4"), ("episodes = 6", "episodes = 7")):
        other = tmp_path / "t.toml"
        other.write_text(STUDY.replace(*edit))
        jobs = hstudy.expand(hstudy.load_study(other), out2)
        assert [hstudy.job_state(j) for j in jobs] == ["audit", "audit"], edit


@pytest.mark.slow
def test_an_interrupted_training_resumes_to_the_same_numbers(finished, tmp_path):
    _, _, records = finished
    one = tmp_path / "s.toml"
    one.write_text(STUDY.split("[variants.maddpg]")[0])
    part = _run(one, tmp_path / "out", SerialExecutor(), steps=8)  # stopped at its checkpoint at 8
    assert [r["status"] for r in part] == ["ok"]
    resumed = _run(one, tmp_path / "out", SerialExecutor())
    assert [r["state"] for r in resumed] == ["resume"]
    assert _numbers(resumed)[("vip", 1)] == _numbers(records)[("vip", 1)]


@pytest.mark.parametrize("edit, message", [
    (("mc_states = 2", "states = 2"),
     "audit.states: task 'mpe-spread' has no analytic ground truth"),
    (("mc_states = 2", "mc_states = 2\nthresholds = { \"value.rel_l2\" = 0.1 }"),
     "audit.thresholds: task 'mpe-spread' has no analytic ground truth"),
    (("mc_dt = 0.25", "mc_dt = 0"), "audit.mc_dt must be a positive number"),
    (("mc_dt = 0.25", "mc_dt = \"fast\""), "audit.mc_dt must be a positive number"),
    (("mc_repeats = 4", "mc_repeats = 0"), "audit.mc_repeats must be 'auto' or an integer"),
    (("mc_repeats = 4", "mc_repeats = \"many\""),
     "audit.mc_repeats must be 'auto' or an integer"),
    (("gradient_repeats = 2", "gradient_repeats = 1"),
     "audit.gradient_repeats must be 'auto' or an integer >= 2"),
    (("gradient_repeats = 2", "gradient_repeats = \"many\""),
     "audit.gradient_repeats must be 'auto' or an integer"),
    (("mc_states = 2", "mc_states = 0"), "audit.mc_states must be a positive integer"),
    (("seed = 3", "seed = -1"), "audit.seed must be an integer >= 0"),
    (("mc_states = 2", "mc_state = 2"), "unknown key 'mc_state'"),
    (("episodes = 6", "episodes = 0"), "audit.episodes must be a positive integer"),
    (("task = \"mpe-spread\"", "task = \"oscillator\""),
     "audit.mc_states: the Monte-Carlo audit is for environment tasks"),
])
def test_bad_audit_settings_are_one_line(tmp_path, edit, message):
    assert edit[0] in STUDY
    path = tmp_path / "s.toml"
    path.write_text(STUDY.replace(*edit))
    with pytest.raises(UserError, match=message) as info:
        hstudy.expand(hstudy.load_study(path), tmp_path)
    assert "\n" not in str(info.value)
