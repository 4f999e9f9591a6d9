"""DPI and IPI (hjbcheck.algorithms.baselines.dpi, .ipi): their defining properties.

Quadratic features on linear-quadratic tasks: each step is Kleinman's closed form, and from a
stabilising gain both converge to the CARE solution of the shifted pair (A - rho/2 I, B), IPI
without ever seeing A. Neural features: each evaluation solves its policy's Bellman equation
(checked against the Lyapunov solution of the policy), IPI's improvement has DPI's maximiser,
and the trainer hands an on-policy method its rollouts in order, resumably.
"""

import dataclasses

import numpy as np
import pytest
import scipy.linalg
import torch

from analytic import lqr
from analytic.problem import LinearQuadraticProblem
from hjbcheck import tasks
from hjbcheck.algorithms.baselines.dpi import DPI, DPIConfig, dpi_lq
from hjbcheck.algorithms.baselines.ipi import IPI, IPIConfig, closed_loop_segments, ipi_lq
from hjbcheck.algorithms.baselines.policy_iteration import kleinman_step
from hjbcheck.algorithms.baselines.rollouts import rollout_successors, segments
from hjbcheck.support.errors import UserError
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train
from hjbcheck.training.runfile import load_run

torch.set_num_threads(1)


def _rel(P, ref):
    return np.linalg.norm(P - ref) / np.linalg.norm(ref)


def _unstable_problem(rho):
    """A random 3-state, 2-input system with an unstable A and a stabilising initial gain
    (the LQR gain of other weights)."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(3, 3)) + 0.8 * np.eye(3)
    B = rng.normal(size=(3, 2))
    Q, R = np.diag([1.0, 0.5, 2.0]), np.array([[1.0, 0.2], [0.2, 0.5]])
    problem = LinearQuadraticProblem(A, B, Q, R, rho=rho)
    K0 = lqr.solve(A, B, np.eye(3), 10 * np.eye(2), rho).K
    assert np.max(np.linalg.eigvals(A).real) > 0
    return problem, K0


def _cases():
    osc = tasks.make("oscillator", u_max=None)  # rho = 0.95; the open loop is stable: K0 = 0
    unstable, K0 = _unstable_problem(rho=0.7)
    return [(osc, np.zeros((osc.action_dim, osc.state_dim))), (unstable, K0)]


@pytest.mark.parametrize("case", range(2))
def test_dpi_steps_are_kleinman_steps_and_converge_to_the_shifted_care(case):
    problem, K0 = _cases()[case]
    X = problem.sample_box(np.random.default_rng(0), 40)
    its = dpi_lq(problem.A, problem.B, problem.Q, problem.R, problem.rho, K0, X, 14)
    for it in its:
        P, _ = kleinman_step(problem.A, problem.B, problem.Q, problem.R, problem.rho, it.K)
        assert _rel(it.P, P) < 1e-9 and it.residual < 1e-10
    care = lqr.solve_problem(problem).P
    assert _rel(its[-1].P, care) < 1e-6
    # The discount is in: the undiscounted CARE is far from it.
    assert _rel(lqr.solve(problem.A, problem.B, problem.Q, problem.R, 0.0).P, care) > 1e-2


@pytest.mark.parametrize("case", range(2))
def test_ipi_converges_to_the_shifted_care_from_segments_and_B_only(case):
    problem, K0 = _cases()[case]
    X = problem.sample_box(np.random.default_rng(1), 40)
    system = closed_loop_segments(problem)
    seen = []

    def segments(K, X, T):  # the data the method observes: nothing else of the system
        seen.append(K)
        return system(K, X, T)

    its = ipi_lq(problem.B, problem.R, problem.rho, K0, segments, X, 0.2, 14)
    assert len(seen) == 14 and np.array_equal(seen[0], K0)
    assert _rel(its[-1].P, lqr.solve_problem(problem).P) < 1e-6
    dpi = dpi_lq(problem.A, problem.B, problem.Q, problem.R, problem.rho, K0, X, 5)
    # The same iteration as DPI, only the evaluation differs (to the matrix exponential's
    # rounding: the first gains are large, the closed loop stiff over T).
    for a, b in zip(its, dpi):
        assert _rel(a.P, b.P) < 1e-5


def test_a_gain_that_does_not_stabilise_and_too_few_states_are_refused():
    problem, _ = _unstable_problem(rho=0.7)
    with pytest.raises(UserError, match="stabilising initial gain"):
        kleinman_step(problem.A, problem.B, problem.Q, problem.R, problem.rho, np.zeros((2, 3)))
    X = problem.sample_box(np.random.default_rng(0), 4)  # 4 < 6 quadratic weights
    with pytest.raises(UserError, match="determine only"):
        dpi_lq(problem.A, problem.B, problem.Q, problem.R, problem.rho, np.zeros((2, 3)), X, 1)


# --------------------------------------------------------------------------------------------
# Neural features
# --------------------------------------------------------------------------------------------

SMALL = {"critic_hidden": (32, 32), "actor_hidden": (16,), "model": "exact",
         "lr_critic": 3e-3}


def _zero_policy_value(task):
    """P of the value of u = 0 (the oscillator's near-zero initial policy's limit)."""
    A_s = task.A - 0.5 * task.rho * np.eye(task.state_dim)
    return scipy.linalg.solve_continuous_lyapunov(A_s.T, -task.Q)


def _zero_actors(algo):
    with torch.no_grad():
        for actor in algo.actors:
            actor[-1].weight.zero_()
            actor[-1].bias.zero_()


def _value_error(algo, task, P):
    X = task.sample_box(np.random.default_rng(7), 500)
    v = algo.value(torch.as_tensor(X, dtype=torch.get_default_dtype())).detach().double().numpy()
    ref = -np.einsum("mi,ij,mj->m", X, P, X)
    return np.linalg.norm(v - ref) / np.linalg.norm(ref)


def test_neural_dpi_evaluation_solves_the_policys_differential_equation():
    task = tasks.make("oscillator")
    algo = DPI(task, DPIConfig(**SMALL), seed=0)
    _zero_actors(algo)
    x = torch.as_tensor(task.sample_box(np.random.default_rng(2), 512),
                        dtype=torch.get_default_dtype())
    before = _value_error(algo, task, _zero_policy_value(task))
    for _ in range(1500):
        algo.evaluation_step({"x": x})
    after = _value_error(algo, task, _zero_policy_value(task))
    assert before > 0.9 and after < 0.1, (before, after)


def test_neural_ipi_evaluation_solves_the_policys_integral_equation():
    task = tasks.make("oscillator")
    algo = IPI(task, IPIConfig(**SMALL), seed=0)
    _zero_actors(algo)
    rng = np.random.default_rng(3)
    x = task.sample_box(rng, 512)
    dt = rng.uniform(*task.dt_range, size=512)
    s = tasks.Simulator(task).step(x, np.zeros((512, task.action_dim)), dt)
    batch = {k: torch.as_tensor(np.asarray(v), dtype=torch.get_default_dtype()) for k, v in
             {"x": x, "R": s.discounted_reward, "x_next": s.x_next, "dt": dt}.items()}
    batch = algo.segment_batch(batch)  # independent states: one-step segments
    assert torch.equal(batch["x_T"], batch["x_next"])
    for _ in range(1500):
        algo.evaluation_step(batch)
    assert _value_error(algo, task, _zero_policy_value(task)) < 0.1


def test_ipi_improvement_has_dpis_maximiser_without_the_drift():
    """H_DPI - H_IPI = grad V' f(x, 0), the same for every u: the same improvement gradient."""
    task = tasks.make("coupled_duffing")
    config = {"critic_hidden": (8,), "actor_hidden": (8,), "model": "exact"}
    dpi, ipi = DPI(task, DPIConfig(**config), seed=1), IPI(task, IPIConfig(**config), seed=1)
    x = torch.as_tensor(task.sample_box(np.random.default_rng(0), 9), dtype=torch.float32)
    g = torch.randn(9, task.state_dim, generator=torch.Generator().manual_seed(0))
    gaps = [dpi.hamiltonian(x, u, g) - ipi.hamiltonian(x, u, g)
            for u in (torch.zeros(9, task.action_dim), torch.randn(9, task.action_dim))]
    assert torch.allclose(gaps[0], gaps[1], atol=1e-5)
    assert gaps[0].abs().max() > 1e-2  # the drift term is really there and really dropped


def test_segments_follow_the_rollouts_chains():
    # Two copies side by side for three steps (rows step * 2 + copy), copy 1 restarted at step 2.
    x = torch.tensor([[0.0], [10.0], [1.0], [11.0], [2.0], [20.0]])
    x_next = torch.tensor([[1.0], [11.0], [2.0], [12.0], [3.0], [21.0]])
    R = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    discount = torch.tensor([0.9, 0.8, 0.7, 0.6, 0.5, 0.4])
    R_T, discount_T, x_T = segments(R, discount, x_next, rollout_successors(x, x_next), 2)
    assert torch.allclose(R_T, torch.tensor([1 + 0.9 * 3, 2 + 0.8 * 4, 3 + 0.7 * 5, 4, 5, 6]))
    assert torch.allclose(discount_T, torch.tensor([0.9 * 0.7, 0.8 * 0.6, 0.7 * 0.5, 0.6, 0.5,
                                                    0.4]))
    assert torch.equal(x_T[:, 0], torch.tensor([2.0, 12.0, 3.0, 12.0, 3.0, 21.0]))
    R_T, discount_T, _ = segments(R, discount, x_next, rollout_successors(x, x_next), 5)
    assert R_T[0] == pytest.approx(1 + 0.9 * (3 + 0.7 * 5))  # the chain ends after 3


# --------------------------------------------------------------------------------------------
# The trainer's on-policy path
# --------------------------------------------------------------------------------------------

TINY = {"critic_hidden": (8,), "actor_hidden": (8,), "model_hidden": (8,), "replay_size": 6,
        "batch_size": 4, "evaluation_steps": 2, "improvement_steps": 1}


def _run_config(**train):
    return RunConfig(train=TrainConfig(n_envs=2, log_every=5, checkpoint_every=4, probe_states=8,
                                       **train),
                     algo=IPIConfig(**TINY))


def test_the_trainer_hands_an_on_policy_method_its_rollouts_in_order(tmp_path, monkeypatch):
    seen = []
    update = IPI.update

    def recording(self, batch, step):
        seen.append((step, {k: v.clone() for k, v in batch.items()}))
        return update(self, batch, step)

    monkeypatch.setattr(IPI, "update", recording)
    task = tasks.make("oscillator", episode_steps=50)
    train(task, "ipi", _run_config(), seed=0, steps=7, out=tmp_path / "run.pt", progress=False)
    assert [step for step, _ in seen] == [2, 5]  # every 3 steps of 2 copies: 6 transitions
    for _, batch in seen:
        assert len(batch["x"]) == 6
        assert torch.equal(batch["x_next"][:4], batch["x"][2:])  # row = step * n_envs + copy


def test_on_policy_settings_that_do_not_fit_are_refused(tmp_path):
    task = tasks.make("oscillator")
    with pytest.raises(UserError, match="updates_per_step = 1"):
        train(task, "ipi", _run_config(updates_per_step=2), steps=3, out=tmp_path / "a.pt",
              progress=False)
    config = dataclasses.replace(_run_config(), algo=IPIConfig(**{**TINY, "replay_size": 7}))
    with pytest.raises(UserError, match="multiple of train.n_envs"):
        train(task, "ipi", config, steps=3, out=tmp_path / "b.pt", progress=False)


def test_an_on_policy_run_resumes_exactly_mid_rollout(tmp_path):
    task = tasks.make("oscillator", episode_steps=5)
    whole = train(task, "ipi", _run_config(), seed=2, steps=10, out=tmp_path / "whole.pt",
                  progress=False)
    train(task, "ipi", _run_config(), seed=2, steps=4, out=tmp_path / "part.pt", progress=False)
    resumed = train(task, "ipi", _run_config(), seed=2, steps=10, out=tmp_path / "part.pt",
                    resume=True, progress=False)
    a, b = whole.algo.state_dict(), load_run(tmp_path / "part.pt").algo.state_dict()
    assert resumed.algo.updates == whole.algo.updates == 3
    for key in ("critic", "actors"):
        for name, tensor in a[key].items():
            assert torch.equal(tensor, b[key][name]), (key, name)
