"""The pathwise gradient (hjbcheck.audit.environment.pathwise) and the step Jacobians it chains
(EnvironmentTask.step_jacobian; MuJoCo frame by frame), against answers known exactly: the
discounted Lyapunov value of a non-optimal linear policy, central differences of returns and
of one step, and the finite-difference gradient of the Monte-Carlo audit."""

import numpy as np
import pytest
import scipy.linalg
import torch

from analytic.problem import LinearQuadraticProblem
from hjbcheck.algorithms.protocol import policy_of
from hjbcheck.audit.environment.pathwise import (
    agreement,
    compare_pathwise,
    pathwise_gradient,
    pathwise_section,
    policy_jacobian_of,
)
from hjbcheck.audit.environment.report import _pathwise
from hjbcheck.audit.environment.return_differences import (
    FiniteDifferenceGradient,
    finite_difference_gradient,
)
from hjbcheck.audit.environment.sections import PathwiseComparison
from hjbcheck.audit.environment.writer import gradient_methods
from hjbcheck.support.errors import UserError
from hjbcheck.tasks import AsEnvironment
from hjbcheck.tasks.rollout import DtLaw, rollout
from hjbcheck.tasks.simulator import van_loan
from hjbcheck.tasks.step_jacobian import replay_step_jacobian


@pytest.fixture(autouse=True)
def float64():
    """The policies' inputs in float64 (policy_of casts to the default dtype), so that
    differences of returns at h = 1e-6 are a reference."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(before)


def _lq():
    A = np.array([[0.0, 1.0], [-1.0, -0.2]])
    B = np.array([[0.0], [1.0]])
    return LinearQuadraticProblem(A, B, np.diag([1.0, 0.5]), np.array([[0.3]]), rho=0.5)


def _lyapunov(problem, K, dt):
    """P_d of V(x) = -x'P_d x for u = -Kx held over dt, exact steps: x_{k+1} = A_d x_k with
    A_d = Phi [I; -K], and the step's discounted reward -x'Sx with S = [I; -K]' Psi [I; -K]
    (van_loan: Phi = [I 0] e^{F dt}, z'Psi z = integral_0^dt e^{-rho s} z(s)'Wz(s) ds), so
    P_d = S + e^{-rho dt} A_d' P_d A_d: the discrete Lyapunov equation a X a' - X + S = 0
    with a = e^{-rho dt / 2} A_d'."""
    Phi, Psi = van_loan(problem, dt)
    L = np.vstack([np.eye(problem.state_dim), -K])
    S = L.T @ Psi @ L
    return scipy.linalg.solve_discrete_lyapunov(np.exp(-0.5 * problem.rho * dt) * (Phi @ L).T,
                                                0.5 * (S + S.T))


class _TorchPolicy:
    """A stand-in trained algorithm: u = W x + b in torch behind torch.no_grad, as the
    algorithms' policy methods are (pathwise.policy_jacobian_of must unwrap it); its output is
    not clipped, the environment clips it. In float64, so that differences of its returns at
    h = 1e-6 are a reference."""

    device = "cpu"

    def __init__(self, W, b):
        self.W = torch.as_tensor(W, dtype=torch.float64)
        self.b = torch.as_tensor(b, dtype=torch.float64)

    @torch.no_grad()
    def policy(self, x, dt):
        return x.double() @ self.W.T + self.b


def test_pathwise_gradient_is_the_discounted_lyapunov_gradient():
    problem, K, dt = _lq(), np.array([[0.7, 0.4]]), 0.1
    P = _lyapunov(problem, K, dt)
    x = np.random.default_rng(0).normal(size=(5, 2))
    env = AsEnvironment(problem)
    policy = lambda x, d: -x @ K.T
    jac = lambda x, d: np.broadcast_to(-K, (len(x), 1, 2))
    # The value itself through the rollout engine: the derivation's check.
    returns = rollout(env, policy, x, seed=0, horizon=60.0, law=DtLaw(dt)).returns
    np.testing.assert_allclose(returns, -np.einsum("mi,ij,mj->m", x, P, x), rtol=1e-10)
    g = pathwise_gradient(env, policy, jac, x, law=DtLaw(dt), tail_tolerance=1e-8)
    truth = -2.0 * x @ P
    np.testing.assert_allclose(g.grad, truth, rtol=1e-8, atol=1e-10)
    assert np.all(np.abs(g.grad - truth) <= g.uncertainty + 1e-10)
    assert np.max(g.uncertainty) < 1e-6 * np.max(np.abs(truth))  # tight enough to mean it
    assert not g.terminated.any() and np.all(g.standard_error == 0)
    # The optimal gain's gradient is another: the estimate follows the policy, not the task.
    other = pathwise_gradient(env, lambda x, d: -x @ (2 * K).T,
                              lambda x, d: np.broadcast_to(-2 * K, (len(x), 1, 2)), x,
                              law=DtLaw(dt), tail_tolerance=1e-8)
    assert np.max(np.abs(other.grad - truth)) > 1e-2


def test_the_clip_and_autograd_of_a_torch_policy_against_differences_of_returns():
    problem = LinearQuadraticProblem(_lq().A, _lq().B, np.diag([1.0, 0.5]),
                                     np.array([[0.3]]), rho=0.5, u_max=[0.5])
    env = AsEnvironment(problem)
    algo = _TorchPolicy([[-1.5, -0.8]], [0.1])
    policy, jac = policy_of(algo), policy_jacobian_of(algo, env.u_max)
    x = np.array([[1.0, -0.5], [-0.8, 0.9], [0.2, 0.1]])
    law, T = DtLaw(0.1), 8.0
    g = pathwise_gradient(env, policy, jac, x, law=law, horizon=T)
    h = 1e-6
    for i in range(len(x)):
        shifted = np.concatenate([x[i] + h * np.eye(2), x[i] - h * np.eye(2)])
        r = rollout(env, policy, shifted, seed=0, horizon=T, law=law).returns
        np.testing.assert_allclose(g.grad[i], (r[:2] - r[2:]) / (2 * h), rtol=1e-5, atol=1e-7)
    assert np.any(np.abs(policy(x, np.full(3, 0.1))) > 0.5)  # the clip binds somewhere


def _mpe_policy(env, seed=0):
    rng = np.random.default_rng(seed)
    algo = _TorchPolicy(rng.normal(scale=0.3, size=(env.action_dim, env.state_dim)),
                        rng.normal(scale=0.3, size=env.action_dim))
    return policy_of(algo), policy_jacobian_of(algo, env.u_max)


def test_against_the_finite_differences_on_mpe_spread_without_collisions():
    from hjbcheck.tasks.mpe import MPESpread

    env = MPESpread(local_ratio=0.0)
    policy, jac = _mpe_policy(env)
    env.seed(0)
    states = env.reset(2)
    dt, T = 0.05, 6.0
    fd = finite_difference_gradient(env, policy, states, law=DtLaw(dt), horizon=T)
    pw = pathwise_gradient(env, policy, jac, states, law=DtLaw(dt), horizon=T)
    match = agreement(pw, fd)
    assert match["fraction_within"] == 1.0 and match["cosine_mean"] > 0.95
    # Sharper: the same process (fixed dt, one seed), so the two agree to their steps.
    gap = np.abs(pw.grad - fd.grad)
    assert np.all(gap <= pw.uncertainty + fd.step_error + fd.truncation_error)
    assert np.linalg.norm(gap) < 0.02 * np.linalg.norm(fd.grad)


def test_noise_is_replayed_with_its_own_draws_on_mpe_spread():
    from hjbcheck.tasks.mpe import MPESpread

    # Per-step noise: every replayed step must meet the rollout's own draws (common random
    # numbers), so the derivative is that of the realised path.
    env = MPESpread(local_ratio=0.0, noise_sigma2=0.01)
    policy, jac = _mpe_policy(env, seed=1)
    env.seed(3)
    x = env.reset(1)
    law, T, h, n = DtLaw(0.1), 0.6, 1e-6, env.state_dim
    g = pathwise_gradient(env, policy, jac, x, law=law, horizon=T, seed=5)

    def ret(start):  # one row per rollout: row 0 meets the same draws every time
        return rollout(env, policy, start, seed=5, horizon=T, law=law).returns[0]

    fd = [(ret(x + h * e) - ret(x - h * e)) / (2 * h) for e in np.eye(n)]
    np.testing.assert_allclose(g.grad[0], fd, rtol=1e-5, atol=1e-6)
    assert np.linalg.norm(g.grad) > 0.1


@pytest.fixture(scope="module")
def swimmer():
    from hjbcheck.tasks.mamujoco import MaMuJoCoTask

    return MaMuJoCoTask("mamujoco-swimmer-2x1")


def test_the_frame_jacobians_are_central_differences_of_the_step(swimmer):
    from hjbcheck.tasks.mamujoco import MaMuJoCoTask

    ant = MaMuJoCoTask("mamujoco-ant-2x4")
    for task, frames in ((swimmer, 1), (swimmer, 3), (ant, 1), (ant, 2)):
        task.seed(1)
        x = task.reset(2)  # the ant's: its quaternion not of unit norm
        u = np.random.default_rng(0).uniform(-0.5, 0.5, (2, task.action_dim))
        dt = np.full(2, frames * task.timestep)
        frame = task.step_jacobian(x, u, dt, task.random_state())
        step = replay_step_jacobian(task, x, u, dt, task.random_state())
        for name in ("dF_dx", "dF_du", "dR_dx", "dR_du"):
            a, b = getattr(frame.value, name), getattr(step.value, name)
            assert np.max(np.abs(a - b)) <= 1e-6 * max(1.0, np.max(np.abs(b))), (task.name,
                                                                                  name)
            assert np.all(np.abs(a - b) <= getattr(frame.error, name)
                          + getattr(step.error, name) + 1e-8)
        assert np.max(np.abs(frame.value.dR_dx)) > 1e-2  # the reward's terms are in it


def test_the_batched_shifted_frames_are_the_frames_one_at_a_time(swimmer):
    """mujoco_jacobian._Frame.outputs steps the 2 (2 nv + nu) shifted frames in one loop and
    takes their tangents and rewards at once: column by column it is the one frame (run) from
    the start shifted along that tangent coordinate (positions through mj_integratePos, the
    next positions read back through mj_differentiatePos), on the ant in contact (a free
    joint's quaternion, the contact cost) and the swimmer."""
    import mujoco

    from hjbcheck.tasks.mamujoco import MaMuJoCoTask
    from hjbcheck.tasks.mujoco_jacobian import _Frame

    ant = MaMuJoCoTask("mamujoco-ant-2x4")
    for task in (ant, swimmer):
        task.seed(1)
        task.reset(1)
        u = np.random.default_rng(0).uniform(-0.9, 0.9, (1, task.action_dim))
        for _ in range(20):  # the ant on its legs, its feet in contact
            task.step(u, np.full(1, 3 * task.timestep))
        x, nv, nt = task.get_state()[0], task.nv, 2 * task.nv
        z = (x[:task.nq].copy(), x[task.nq:].copy())
        frame = _Frame(task, mujoco.MjData(task.model))
        h = 1e-3 * np.arange(1, nt + task.action_dim + 1)  # every column its own step
        base_q, base_v, _ = frame.run(z[0], z[1], u[0], 2)
        plus, minus = frame.outputs(base_q, base_v, z, h, u[0], 2)
        for j in range(nt + task.action_dim):
            for sign, got in ((1.0, plus), (-1.0, minus)):
                dz = np.zeros(nt + task.action_dim)
                dz[j] = sign * h[j]
                qpos = z[0].copy()
                mujoco.mj_integratePos(task.model, qpos, dz[:nv], 1.0)
                q, v, reward = frame.run(qpos, z[1] + dz[nv:nt], u[0] + dz[nt:], 2)
                dq = np.zeros(nv)
                mujoco.mj_differentiatePos(task.model, dq, 1.0, base_q, q)
                want = np.concatenate([dq, v - base_v, [reward]])
                np.testing.assert_allclose(got[:, j], want, rtol=1e-12, atol=1e-12,
                                           err_msg=f"{task.name} column {j} sign {sign}")
        assert np.ptp(plus[nt]) > 0  # the reward moves with the shifts


def test_against_differences_of_returns_and_the_finite_differences_on_swimmer(swimmer):
    rng = np.random.default_rng(0)
    W = rng.normal(scale=0.3, size=(swimmer.action_dim, swimmer.state_dim))
    W[:, :2] = 0  # the actors see no position in the plane, as the task's agents
    algo = _TorchPolicy(W, rng.normal(scale=0.3, size=swimmer.action_dim))
    policy, jac = policy_of(algo), policy_jacobian_of(algo, swimmer.u_max)
    swimmer.seed(0)
    x = swimmer.reset(1)
    law, n = DtLaw(0.02), swimmer.state_dim
    # Before the joints reach their limits (a kink the two estimators meet differently).
    g = pathwise_gradient(swimmer, policy, jac, x, law=law, horizon=0.3)
    h = 1e-6
    r = rollout(swimmer, policy, np.concatenate([x + h * np.eye(n), x - h * np.eye(n)]),
                seed=0, horizon=0.3, law=law).returns
    fd = (r[:n] - r[n:]) / (2 * h)
    assert np.all(np.abs(g.grad[0] - fd) <= g.jacobian_error[0] + 1e-6 * np.abs(fd) + 1e-7)
    assert np.linalg.norm(g.grad[0] - fd) < 1e-6 * np.linalg.norm(fd)
    # and beside the Monte-Carlo audit's finite differences, over a longer horizon
    T = 3.0
    finite = finite_difference_gradient(swimmer, policy, x, law=DtLaw(0.02), horizon=T)
    pw = pathwise_gradient(swimmer, policy, jac, x, law=law, horizon=T)
    assert agreement(pw, finite)["fraction_within"] == 1.0


def test_a_terminal_state_is_left_out_and_the_section_reads_back():
    from hjbcheck.tasks.mamujoco import MaMuJoCoTask

    ant = MaMuJoCoTask("mamujoco-ant-2x4")
    ant.seed(0)
    x = ant.reset(2)
    x[1, 2] = 0.21  # the torso just above the healthy range's floor, falling
    x[1, ant.nq + 2] = -3.0
    algo = _TorchPolicy(np.zeros((ant.action_dim, ant.state_dim)), np.zeros(ant.action_dim))
    policy, jac = policy_of(algo), policy_jacobian_of(algo, ant.u_max)
    g = pathwise_gradient(ant, policy, jac, x, law=DtLaw(0.02), horizon=0.06)
    assert g.terminated.tolist() == [False, True]
    out = compare_pathwise(g, np.zeros_like(g.grad))
    assert out["states"] == 1 and out["terminated"] == 1 and out["all"]["rel_l2"] == 1.0
    zero = np.zeros_like(g.grad)
    beside = FiniteDifferenceGradient(grad=g.grad + 1.0, step_error=zero, standard_error=zero,
                                      truncation_error=zero, step=1e-3, repeats=1,
                                      reference="fixed_dt", law="fixed dt 0.02")
    assert agreement(g, beside)["states"] == 1
    section = pathwise_section(ant, policy, jac, np.zeros_like(g.grad), x,
                               {"positions": list(range(ant.nq))}, count=2, repeats=2,
                               tail_tolerance=0.9)
    back = PathwiseComparison.from_json(section.to_json(), "pathwise_gradient")
    assert back == section and set(back.groups) == {"all", "positions"}
    assert "no finite differences" in back.agreement.reason
    text = "\n".join(_pathwise(back))
    assert "1 states left out" in text and "Method: pathwise" in text


def test_bad_settings_are_user_errors_and_the_default_methods():
    env = AsEnvironment(_lq())
    jac = lambda x, d: np.zeros((len(x), 1, 2))
    x = np.zeros((1, 2))
    with pytest.raises(UserError, match="repeats"):
        pathwise_gradient(env, policy_of(_TorchPolicy([[0.0, 0.0]], [0.0])), jac, x, repeats=0)
    with pytest.raises(UserError, match="horizon"):
        pathwise_gradient(env, lambda x, d: np.zeros((1, 1)), jac, x, horizon=-1.0)
    with pytest.raises(UserError, match="two repeats"):
        pathwise_section(env, lambda x, d: np.zeros((1, 1)), jac, x, x, None, repeats=1)
    assert gradient_methods("auto", 29) == (False, True)  # the ant: pathwise alone
    assert gradient_methods("auto", 18) == (True, True)
    assert gradient_methods("none", 5) == (False, False)
    with pytest.raises(UserError, match="--gradient"):
        gradient_methods("fd", 5)
