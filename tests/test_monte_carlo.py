"""The Monte-Carlo value and finite-difference gradient audit where the truth is known: the
paper's oscillator through the environment adapter, under its LQR feedback. The LQR value is
the continuous-time one, so it is the continuous-time reference that is checked against it
here; the primary reference (the task's own law) is checked against its own known answers in
tests/test_mc_references.py."""

import numpy as np
import pytest

from analytic import lqr
from hjbcheck.audit.environment.monte_carlo import (
    compare_value,
    continuous_time_value,
    monte_carlo_value,
    sample_states,
)
from hjbcheck.audit.environment.return_differences import (
    compare_gradient,
    finite_difference_gradient,
)
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import AsEnvironment, Oscillator
from hjbcheck.tasks.rollout import DtLaw


@pytest.fixture(scope="module")
def oscillator():
    task = Oscillator()
    solution = lqr.solve_problem(task)
    states = task.sample_initial(np.random.default_rng(0), 6)
    # LQR is the constrained optimum from these states (the input bound never binds).
    assert lqr.bound_validity(solution, states, task.u_max).valid.all()
    return task, solution, states


def _lqr_policy(solution):
    return lambda x, dt: solution.control(x)


def test_monte_carlo_value_agrees_with_lqr_within_its_uncertainty(oscillator):
    task, solution, states = oscillator
    env = AsEnvironment(task)
    mc = continuous_time_value(env, _lqr_policy(solution), states, dt=0.01)
    truth = solution.value(states)
    error = np.abs(mc.value - truth)
    assert np.all(error <= mc.uncertainty)
    # The uncertainty is tight enough to mean something: under 1% of |V|.
    assert np.all(mc.uncertainty < 0.01 * np.abs(truth))
    assert np.all(mc.standard_error == 0)  # deterministic: one repeat
    report = compare_value(mc, truth)
    assert report["rel_l2"] <= report["uncertainty"] < 0.01
    # A critic 10% off is told apart from the truth.
    off = compare_value(mc, 1.1 * truth)
    assert abs(off["rel_l2"] - 0.1) <= off["uncertainty"] and off["rel_l2"] > 5 * off["uncertainty"]


def test_truncation_bound_holds(oscillator):
    task, solution, states = oscillator
    env = AsEnvironment(task)
    short = continuous_time_value(env, _lqr_policy(solution), states, dt=0.01, horizon=0.5)
    truth = solution.value(states)
    # Half a second leaves most of the value out, and the bound says so.
    assert np.all(np.abs(short.value - truth) <= short.uncertainty)
    assert np.all(short.truncation_bound > 0.1 * np.abs(truth))


def test_finite_difference_gradient_agrees_with_lqr_within_its_uncertainty(oscillator):
    """The finite differences are of the discrete-decision process (the LQR feedback held for
    a fixed dt of 0.01): their known answer is that process's gradient, -2 P_d x with P_d the
    discrete discounted Lyapunov solution (tests/test_mc_references.py derives it)."""
    from test_mc_references import _step_maps

    task, solution, states = oscillator
    env = AsEnvironment(task)
    dt = 0.01
    fd = finite_difference_gradient(env, _lqr_policy(solution), states[:3], step=1e-3,
                                    law=DtLaw(dt))
    phi, S = _step_maps(dt, solution.K, task.A, task.B, task.Q, task.R, task.rho)
    n = task.state_dim
    T = np.exp(-task.rho * dt) * np.kron(phi.T, phi.T)
    P = np.linalg.solve(np.eye(n * n) - T, S.reshape(-1)).reshape(n, n)
    truth = -2.0 * states[:3] @ P
    # the discrete process is not the continuous one (at the optimal gain only to second
    # order in dt: about 2e-4 of |grad V| here)
    assert np.max(np.abs(truth - solution.grad(states[:3]))) > 1e-6
    assert np.all(np.abs(fd.grad - truth) <= fd.uncertainty + 1e-9)
    groups = {"positions": task.position_dims,
              "velocities": [i for i in range(task.state_dim) if i not in task.position_dims]}
    report = compare_gradient(fd, truth, groups)
    for name in ("all", "positions", "velocities"):
        assert report[name]["rel_l2"] <= report[name]["uncertainty"] < 0.02
        assert report[name]["cosine_mean"] > 0.999
    wrong = truth.copy()
    wrong[:, 1] *= -1  # one coordinate's sign flipped
    assert compare_gradient(fd, wrong)["all"]["rel_l2"] > 10 * report["all"]["uncertainty"]


def test_bad_settings_are_user_errors(oscillator):
    task, solution, states = oscillator
    env = AsEnvironment(task)
    with pytest.raises(UserError):
        continuous_time_value(env, _lqr_policy(solution), states, dt=0.0)
    with pytest.raises(UserError):
        monte_carlo_value(env, _lqr_policy(solution), states, repeats=0)
    with pytest.raises(UserError):
        monte_carlo_value(AsEnvironment(Oscillator(rho=0.0)), _lqr_policy(solution), states)


@pytest.mark.marl
def test_random_transitions_give_a_standard_error_that_covers_another_seed():
    pytest.importorskip("mpe2")
    from hjbcheck import tasks

    task = tasks.make("mpe-tag")
    env = tasks.environment(task, 0)
    states = env.reset(8)
    states[:, 12:14] = states[:, 0:2] + 0.2  # the prey starts next to a predator

    def towards_prey(x, dt):  # every predator heads for the prey
        u = np.concatenate([x[:, 12:14] - x[:, 4 * i: 4 * i + 2] for i in range(3)], axis=1)
        return np.clip(3 * u, -1, 1)

    a = monte_carlo_value(env, towards_prey, states, horizon=2.0, repeats=16, seed=0)
    b = monte_carlo_value(env, towards_prey, states, horizon=2.0, repeats=16, seed=50)
    assert np.all(a.standard_error > 0) and np.all(a.value > 0)
    spread = np.sqrt(a.standard_error ** 2 + b.standard_error ** 2)
    assert np.all(np.abs(a.value - b.value) <= 4 * spread)


class _LQRAlgo:
    """A stand-in trained run's algorithm: the LQR critic and feedback (torch, as a run's)."""

    device = "cpu"

    def __init__(self, solution, scale=1.0):
        self.solution, self.scale = solution, scale

    def value(self, x):
        import torch

        return torch.as_tensor(self.scale * self.solution.value(x.double().numpy()))

    def value_grad(self, x):
        import torch

        return torch.as_tensor(self.scale * self.solution.grad(x.double().numpy()))

    def policy(self, x, dt):
        import torch

        return torch.as_tensor(self.solution.control(x.double().numpy()))


def test_audit_run_passes_the_truth_and_flags_a_wrong_critic(oscillator):
    from types import SimpleNamespace

    from hjbcheck.audit.environment.references import audit_run

    task, solution, _ = oscillator
    # The LQR critic is the continuous-time truth: the continuous-time reference (the policy
    # reads no dt, the oscillator draws nothing per step) agrees with it within its
    # uncertainty; the primary reference, the task's law (dt ~ U(0.01, 0.1), the process a
    # critic trained here learns), is another process, close to it only because holding the
    # optimal gain costs O(dt^2).
    right = audit_run(SimpleNamespace(task=task, algo=_LQRAlgo(solution)), count=4, repeats=64,
                      gradient=False)
    ct = right["value"]["continuous_time"]
    assert right["value"]["method"] == "monte_carlo" and right["value"]["reference"] == "task_law"
    assert ct["reference"] == "continuous_time"
    assert ct["rel_l2"] <= ct["uncertainty"] < 0.01
    assert right["value"]["rel_l2"] < 0.01 and right["value"]["uncertainty"] < 0.01
    wrong = audit_run(SimpleNamespace(task=task, algo=_LQRAlgo(solution, 0.8)), count=8,
                      repeats=4, gradient=False)
    assert abs(wrong["value"]["continuous_time"]["rel_l2"] - 0.2) < 0.01
    assert "gradient" not in wrong


@pytest.mark.marl
def test_audit_run_on_a_trained_mpe_run(tmp_path):
    pytest.importorskip("mpe2")
    from hjbcheck import tasks
    from hjbcheck.algorithms.vip import VIPConfig
    from hjbcheck.audit.environment.references import audit_run
    from hjbcheck.training.config import RunConfig, TrainConfig
    from hjbcheck.training.loop import train

    config = RunConfig(train=TrainConfig(n_envs=2, log_every=5, checkpoint_every=10),
                       algo=VIPConfig(critic_hidden=(8,), model_hidden=(8,), actor_hidden=(8,),
                                      batch_size=8, observation="local"))
    run = train(tasks.make("mpe-spread", episode_steps=4), "vip", config, steps=6,
                out=tmp_path / "run.pt", progress=False)
    report = audit_run(run, count=2, dt=0.05, repeats=2, gradient_repeats=2)
    assert report["value"]["states"] == 2 and np.isfinite(report["value"]["rel_l2"])
    # VIP's actors read dt: no continuous-time reference, and the reason is given
    assert "reads dt" in report["value"]["continuous_time"]["skipped"]
    g = report["gradient"]
    assert (set(g) >= {"all", "positions", "velocities"}
            and np.isfinite(g["all"]["uncertainty"])) or "skipped" in g


def test_sampled_states_never_lie_past_a_terminal_state():
    """A walker driven at full negative input falls within its episodes; those copies restart, so
    every sampled state is healthy (the critic's V means nothing past the exit set)."""
    pytest.importorskip("gymnasium_robotics")
    from hjbcheck import tasks

    env = tasks.environment(tasks.make("mamujoco-walker2d-2x3"), seed=0)

    def push(x, dt):
        return -np.ones((len(x), env.action_dim))

    env.seed(3)
    x, fell = env.reset(16), False
    for _ in range(env.episode_steps):
        s = env.step(push(x, None), env.draw_dt(16))
        x, fell = s.x_next, fell or bool(s.terminal.any())
    assert fell, "the push must make some walker fall, or the test shows nothing"
    assert env.healthy(sample_states(env, push, 16, seed=3)).all()
