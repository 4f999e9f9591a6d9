"""The environment audit's model-based sections where the truth is known: the oscillator (and
the coupled Duffing chain) through the environment adapter, the LQR value and feedback, the
exact model; then the sections on the MPE and MuJoCo simulators and the command line."""

import json
from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg
import torch

from analytic import lqr
from analytic.closed_form import CoupledDuffing
from hjbcheck.algorithms.networks import TrueModel
from hjbcheck.audit import contraction as vgi
from hjbcheck.audit import dt_sweep
from hjbcheck.audit.environment import MonteCarloAudit
from hjbcheck.audit.environment.finite_differences import (
    check_dts,
    simulator_drift,
    simulator_jacobian,
)
from hjbcheck.audit.environment.model_sections import (
    LearnedModels,
    audit_environment,
    contraction_section,
    default_dts,
    dt_sweep_section,
    model_section,
    residual_section,
)
from hjbcheck.audit.environment.report import report_markdown
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import AsEnvironment, Oscillator

GROUPS = {"positions": [0, 2], "velocities": [1, 3]}


@pytest.fixture(scope="module")
def oscillator():
    task = Oscillator()
    solution = lqr.solve_problem(task)
    X = task.sample_initial(np.random.default_rng(0), 6)
    U = solution.control(X)
    assert lqr.bound_validity(solution, X, task.u_max).valid.all()  # u* is the optimum here
    return task, solution, X, U


def _learned(task, X, U):
    model = TrueModel(task)
    return LearnedModels((model, model), X[:2], U[:2], 0.05)


def test_simulator_drift_is_a_x_plus_b_u_within_its_error(oscillator):
    task, _, X, _ = oscillator
    U = np.random.default_rng(1).uniform(-1, 1, (len(X), task.action_dim))
    drift = simulator_drift(AsEnvironment(task), X, U)
    truth = X @ task.A.T + U @ task.B.T
    assert np.all(np.abs(drift.value - truth) <= drift.error)
    assert np.max(drift.error) < 1e-3 * np.max(np.abs(truth))  # tight enough to mean something
    assert np.allclose(drift.reward_rate, task.reward(X, U), rtol=1e-12)
    assert drift.steps == (1e-3, 5e-4)


@pytest.mark.parametrize("dt", [0.01, 0.1, 0.3])
def test_simulator_jacobian_is_exp_a_dt(oscillator, dt):
    task, _, X, U = oscillator
    jac = simulator_jacobian(AsEnvironment(task), X, U, dt)
    truth = scipy.linalg.expm(task.A * dt)
    # A linear map's central differences are exact up to rounding (~1e-11 at this step).
    assert np.all(np.abs(jac.value - truth) <= jac.error + 1e-9)
    assert np.allclose(jac.next_state, AsEnvironment(task).simulator.step(X, U, dt).x_next)


def test_simulator_jacobian_of_a_nonlinear_task_within_its_error():
    task = CoupledDuffing()
    X = task.sample_initial(np.random.default_rng(2), 5)
    U = np.random.default_rng(3).uniform(-0.5, 0.5, (5, task.action_dim))
    jac = simulator_jacobian(AsEnvironment(task), X, U, 0.1)
    # The adapter's RK4 with 8 substeps is TrueModel's: its autograd Jacobian is the truth.
    x = torch.tensor(X, requires_grad=True)
    rows = TrueModel(task, substeps=8).next_state(x, torch.tensor(U), torch.full((5,), 0.1, dtype=torch.float64))
    truth = np.stack([torch.autograd.grad(rows[:, i].sum(), x, retain_graph=True)[0].numpy()
                      for i in range(task.state_dim)], axis=1)
    assert np.all(np.abs(jac.value - truth) <= jac.error + 1e-9)
    assert np.max(jac.error) < 1e-6


def test_residual_with_the_exact_drift_vanishes_for_the_lqr_value(oscillator):
    task, solution, X, U = oscillator
    env = AsEnvironment(task)
    V, G = solution.value(X), solution.grad(X)
    drift = simulator_drift(env, X, U)
    out = residual_section(task.rho, V, G, X, U, drift, _learned(task, X, U), "", "u*").to_json()
    sim, learned = out["simulator"], out["learned_model"]
    assert out["method"] == "finite_difference"
    # Zero up to the drift's O(h^2), which its stated O(h) uncertainty covers.
    assert sim["rms"] <= sim["uncertainty_rms"] and sim["rel_max_abs"] < 1e-5
    assert learned["rel_max_abs"] < 1e-10  # the exact model: zero to rounding
    # A critic 10% off has a residual of 10% of rho |V| and more (the gradient's share too).
    off = residual_section(task.rho, 1.1 * V, 1.1 * G, X, U, drift, None, "model-free",
                         "u*").to_json()
    assert off["simulator"]["rel_rms"] > 0.05
    assert off["learned_model"] == {"skipped": "model-free"}


def test_the_exact_model_is_accurate_and_a_wrong_one_is_not(oscillator):
    task, _, X, U = oscillator
    env = AsEnvironment(task)
    drift = simulator_drift(env, X, U)
    jacs = [simulator_jacobian(env, X, U, dt) for dt in (0.01, 0.1, 0.3)]
    out = model_section(X, U, drift, jacs, _learned(task, X, U), GROUPS, "").to_json()
    assert [row["dt"] for row in out["by_dt"]] == [0.01, 0.1, 0.3]
    for row in out["by_dt"]:
        for group in ("all", "positions", "velocities"):
            assert row[group]["increment_rel_l2"] < 1e-10
            assert row[group]["jacobian_rel_l2"] <= row[group]["jacobian_uncertainty"] + 1e-8
    for group in ("all", "positions", "velocities"):
        assert out["dt_zero"][group]["rate_rel_l2"] <= out["dt_zero"][group]["uncertainty"]
    assert out["reward_rel_l2"] < 1e-12

    class Slow(TrueModel):  # 20% too slow a rate, so 20% too small a step
        def next_state(self, x, u, dt):
            return x + 0.8 * (super().next_state(x, u, dt) - x)

        def rate(self, x, u, dt=None):
            return 0.8 * super().rate(x, u, dt)

    wrong = LearnedModels((Slow(task), TrueModel(task)), X[:2], U[:2], 0.05)
    bad = model_section(X, U, drift, jacs, wrong, GROUPS, "").to_json()
    assert abs(bad["dt_zero"]["all"]["rate_rel_l2"] - 0.2) < 1e-3
    assert all(abs(row["all"]["increment_rel_l2"] - 0.2) < 1e-9 for row in bad["by_dt"])
    assert model_section(X, U, drift, jacs, None, GROUPS, "why").to_json() == {"skipped": "why"}


def test_contraction_agrees_with_the_analytic_audits_math(oscillator):
    task, _, X, U = oscillator
    env = AsEnvironment(task)
    grid = [0.01, 0.1, 0.5, 2.0]
    jacs = [simulator_jacobian(env, X, U, dt) for dt in grid]
    out = contraction_section(task.rho, jacs, _learned(task, X, U), X, U, task.dt_range,
                              "").to_json()
    for i, dt in enumerate(grid):
        exact = vgi.contraction_modulus(np.broadcast_to(scipy.linalg.expm(task.A * dt),
                                                        (len(X), 4, 4)), task.rho, dt)
        assert abs(out["simulator"]["max"][i] - exact.max()) <= \
            out["simulator"]["uncertainty_max"][i] + 1e-9
        assert abs(out["learned"]["max"][i] - exact.max()) < 1e-9
        assert abs(out["learned"]["p95"][i] - np.percentile(exact, 95)) < 1e-9
        assert out["learned"]["fraction_below_1"][i] == np.mean(exact < 1)
    summary = vgi.modulus_summary(grid, [vgi.contraction_modulus(
        np.broadcast_to(scipy.linalg.expm(task.A * dt), (len(X), 4, 4)), task.rho, dt)
        for dt in grid])
    assert out["learned"]["largest_contracting_dt"] == summary["largest_contracting_dt"]
    skipped = contraction_section(task.rho, jacs, None, X, U, task.dt_range, "why").to_json()
    assert skipped["learned"] == {"skipped": "why"} and skipped["simulator"] == out["simulator"]


def test_dt_sweep_matches_the_analytic_sweep_and_the_lqr_value(oscillator):
    task, solution, _, _ = oscillator
    env = AsEnvironment(task)
    x0 = task.sample_initial(np.random.default_rng(4), 8)
    law = lambda x, dt: solution.control(x)
    horizon = np.log(1e3) / task.rho
    out = dt_sweep_section(env, law, x0, [0.01, 0.1, 0.3], horizon, seed=0).to_json()
    assert out["method"] == "monte_carlo"
    for i, dt in enumerate(out["dt_grid"]):  # the analytic audit's rollout, a second code path
        ref = dt_sweep.policy_return(task, law, x0, horizon, dt)
        assert abs(out["mean_return"][i] - ref.mean()) < 1e-9 * abs(ref.mean())
        assert abs(out["standard_error"][i] - ref.std(ddof=1) / np.sqrt(8)) < 1e-9
    truth = solution.value(x0).mean()
    # At a small dt the LQR law earns V*(x0) up to its O(dt) and the truncated tail.
    assert abs(out["mean_return"][0] - truth) < 0.01 * abs(truth) + out["truncation_bound"][0]
    assert out["mean_return"][2] < out["mean_return"][0]  # holding longer costs
    assert out["random_dt"]["dt_range"] == list(task.dt_range)


class _LQRAlgo:
    """A stand-in trained algorithm: the LQR critic and feedback, the exact models."""

    device = "cpu"

    def __init__(self, task, solution, models=True):
        self.solution = solution
        self.models = (TrueModel(task), TrueModel(task)) if models else None

    def value(self, x):
        return torch.as_tensor(self.solution.value(x.double().numpy()))

    def value_grad(self, x):
        return torch.as_tensor(self.solution.grad(x.double().numpy()))

    def policy(self, x, dt):
        return torch.as_tensor(self.solution.control(x.double().numpy()))


def test_audit_environment_of_a_stand_in_run(oscillator):
    task, solution, _, _ = oscillator
    env = AsEnvironment(task)
    run = SimpleNamespace(task=env, algo=_LQRAlgo(task, solution), algo_name="lqr")
    out = audit_environment(run, count=4, gradient=False, pathwise=False,
                            model_dts=[0.05, 0.1], sweep_dts=[0.05]).to_json()
    assert set(out) == {"value", "hjb_residual", "model", "vgi_contraction", "dt_sweep"}
    for key in ("hjb_residual", "model", "vgi_contraction", "dt_sweep"):
        assert "method" in out[key] and "uncertainty" in out[key]
    assert out["value"]["rel_l2"] <= out["value"]["uncertainty"]
    # zero up to the float32 rounding of the states a run's policy sees
    assert out["hjb_residual"]["learned_model"]["rel_max_abs"] < 1e-5
    assert out["vgi_contraction"]["dt_grid"] == [0.05, 0.1]
    free = SimpleNamespace(task=env, algo=_LQRAlgo(task, solution, models=False),
                           algo_name="maddpg")
    out = audit_environment(run=free, count=4, gradient=False, pathwise=False,
                            model_dts=[0.1], sweep_dts=[0.1]).to_json()
    assert "model-free" in out["model"]["skipped"]
    assert "skipped" in out["hjb_residual"]["learned_model"]
    assert out["hjb_residual"]["simulator"]["rel_max_abs"] < 1e-5
    with pytest.raises(UserError, match="--model-dts"):
        audit_environment(run, count=4, model_dts=[0.1, -1.0])
    with pytest.raises(UserError, match="--sweep-dt 1e-06 takes 7.27e"):
        audit_environment(run, count=4, sweep_dts=[1e-6, 0.1])
    with pytest.raises(UserError, match="at least one dt"):
        audit_environment(run, count=4, model_dts=[])


def test_default_dts_cover_the_range_and_beyond():
    env = AsEnvironment(Oscillator())
    assert default_dts(env) == [0.005, 0.01, 0.055, 0.1, 0.15, 0.2]
    with pytest.raises(UserError, match="positive and finite"):
        check_dts(env, [0.1, float("nan")], "--sweep-dt")


@pytest.mark.marl
def test_the_sections_on_mpe_tag_use_common_random_numbers():
    pytest.importorskip("mpe2")
    from hjbcheck import tasks

    env = tasks.make("mpe-tag", noise_sigma2=0.01)
    X = env.reset(3)
    U = np.zeros((3, env.action_dim))
    jac = simulator_jacobian(env, X, U, 0.1)
    # The prey's random action and the state noise are the same for every shifted copy, so the
    # differences are those of a deterministic map: small errors, the same at every call.
    assert np.max(jac.error) < 1e-5
    again = simulator_jacobian(env, X, U, 0.1)
    assert np.array_equal(jac.value, again.value)
    drift = simulator_drift(env, X, U)
    assert np.max(drift.error) < 0.1 and np.all(np.isfinite(drift.value))


@pytest.mark.marl
def test_a_mujoco_task_steps_in_whole_frames():
    pytest.importorskip("mujoco")
    pytest.importorskip("gymnasium_robotics")
    from hjbcheck import tasks

    env = tasks.make("mamujoco-swimmer-2x1")
    with pytest.raises(UserError, match="whole frames of 0.01"):
        check_dts(env, [0.015], "--model-dts")
    assert default_dts(env) == [0.01, 0.05, 0.09, 0.14, 0.18]
    X = env.reset(2)
    drift = simulator_drift(env, X, np.zeros((2, env.action_dim)))
    assert drift.steps == (0.02, 0.01)
    # Positions: the drift is the velocity (semi-implicit Euler: q' = q + h v'), up to its error.
    assert np.all(np.abs(drift.value[:, :env.nq] - X[:, env.nq:]) <= drift.error[:, :env.nq]
                  + 1e-9)


def _tiny_environment_run(tmp_path):
    from hjbcheck import tasks
    from hjbcheck.algorithms.registry import ALGORITHMS
    from hjbcheck.training.config import RunConfig, TrainConfig
    from hjbcheck.training.loop import train

    small = {"critic_hidden": (8, 8), "actor_hidden": (8,), "batch_size": 16,
             "replay_size": 200, "model_hidden": (8,), "actor_delay_steps": 0}
    config = RunConfig(train=TrainConfig(n_envs=4, log_every=5, checkpoint_every=7,
                                         probe_states=16),
                       algo=ALGORITHMS["vip"].make_config(small))
    path = tmp_path / "env.pt"
    train(AsEnvironment(tasks.make("oscillator", episode_steps=5)), "vip", config, seed=0,
          steps=5, out=path, progress=False)
    return path


def test_hjbcheck_audit_writes_the_sections_figures_and_one_line_errors(tmp_path, capsys):
    from hjbcheck import cli

    run = _tiny_environment_run(tmp_path)
    out = tmp_path / "audit"
    for bad, message in ((["--model-dts", "0.1,0"], "--model-dts"),
                         (["--sweep-dt", "fast"], "--sweep-dt"),
                         (["--sweep-dt", ""], "--sweep-dt")):
        assert cli.main(["audit", str(run), "--out", str(out), *bad]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and not out.exists()
    assert cli.main(["audit", str(run), "--out", str(out), "--mc-states", "2", "--mc-dt", "0.05",
                     "--model-dts", "0.05,0.2", "--sweep-dt", "0.05,0.1",
                     "--mc-repeats", "3", "--gradient-repeats", "2"]) == 0
    # a progress line per section, with an ETA, on stderr (not a terminal: one line each)
    err = capsys.readouterr().err.splitlines()
    for section in ("value", "gradient", "model sections", "dt sweep", "pathwise"):
        assert any(line.startswith(f"audit: {section} ") and "ETA" in line for line in err)
    last = [line for line in err if line.startswith("audit: ")][-1]  # the whole audit's work
    assert last.startswith("audit: pathwise ") and "(100%)" in last, last
    doc = json.loads((out / "audit.json").read_text())
    # every number names its reference; VIP's actors read dt: no continuous-time limit
    assert doc["settings"]["repeats"] == 3 and doc["value"]["repeats"] == 3
    # --gradient-repeats sets both gradient references' count, and the agreement says its rule
    assert doc["settings"]["gradient_repeats"] == 2
    assert doc["pathwise_gradient"]["repeats"] == 2
    assert doc["pathwise_gradient"]["agreement"]["criterion"].startswith("||g_pw - g_fd||")
    assert doc["value"]["reference"] == "task_law"
    assert "reads dt" in doc["value"]["continuous_time"]["skipped"]
    assert doc["schema"] == "hjbcheck.audit.monte_carlo/2" and "value" in doc
    source = f"{run} (vip, seed 0, 5 steps)"
    assert doc["source"] == source and doc["critic"] == {
        "source": source, "run": str(run), "algorithm": "vip", "seed": 0, "steps": 5}
    assert doc["settings"]["model_dts"] == [0.05, 0.2]
    assert doc["vgi_contraction"]["dt_grid"] == [0.05, 0.2]
    assert doc["dt_sweep"]["dt_grid"] == [0.05, 0.1]
    assert doc["model"]["method"] == "finite_difference"
    report = (out / "report.md").read_text()
    for title in ("References", "HJB residual", "Learned-model accuracy", "VGI contraction",
                  "Return under a dt sweep"):
        assert f"## {title}" in report
    for name in ("contraction.png", "dt_sweep.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The typed sections read back from the file: the same audit.json and report.md.
    audit = MonteCarloAudit.from_json(doc)
    assert audit.to_json() == doc
    assert report_markdown(audit, "oscillator (environment)") == report
    with pytest.raises(UserError, match="schema"):
        MonteCarloAudit.from_json({**doc, "schema": "hjbcheck.audit/1"})


def test_the_environment_knobs_are_refused_for_an_analytic_run(tmp_path, capsys):
    from hjbcheck import cli, tasks
    from hjbcheck.algorithms.registry import ALGORITHMS
    from hjbcheck.training.config import RunConfig, TrainConfig
    from hjbcheck.training.loop import train

    config = RunConfig(train=TrainConfig(n_envs=2, log_every=5, checkpoint_every=7,
                                         probe_states=8),
                       algo=ALGORITHMS["maddpg"].make_config({"critic_hidden": (8,),
                                                              "actor_hidden": (8,),
                                                              "batch_size": 8}))
    run = tmp_path / "osc.pt"
    train(tasks.make("oscillator", episode_steps=4), "maddpg", config, seed=0, steps=3, out=run,
          progress=False)
    assert cli.main(["audit", str(run), "--out", str(tmp_path / "a"), "--model-dts", "0.1"]) == 2
    err = capsys.readouterr().err
    assert "apply to environment tasks" in err and err.count("\n") == 1


@pytest.mark.marl
def test_audit_environment_of_a_trained_mpe_run(tmp_path):
    pytest.importorskip("mpe2")
    from hjbcheck import tasks
    from hjbcheck.algorithms.vip import VIPConfig
    from hjbcheck.training.config import RunConfig, TrainConfig
    from hjbcheck.training.loop import train

    config = RunConfig(train=TrainConfig(n_envs=2, log_every=5, checkpoint_every=10),
                       algo=VIPConfig(critic_hidden=(8,), model_hidden=(8,), actor_hidden=(8,),
                                      batch_size=8, observation="local"))
    run = train(tasks.make("mpe-spread", episode_steps=4), "vip", config, steps=6,
                out=tmp_path / "run.pt", progress=False)
    out = audit_environment(run, count=3, gradient=False, model_dts=[0.05, 0.3],
                            sweep_dts=[0.1], gradient_repeats=2).to_json()
    model = out["model"]
    assert set(model["dt_zero"]) == {"all", "positions", "velocities"}
    assert [row["dt"] for row in model["by_dt"]] == [0.05, 0.3]
    # The simulator's references are resolved: their halving errors are small.
    assert model["dt_zero"]["all"]["uncertainty"] < 0.01
    assert all(row["all"]["jacobian_uncertainty"] < 1e-3 for row in model["by_dt"])
    assert out["hjb_residual"]["simulator"]["rel_uncertainty_rms"] < 0.01
    assert len(out["vgi_contraction"]["learned"]["fraction_below_1"]) == 2
    assert np.isfinite(out["dt_sweep"]["mean_return"][0])
