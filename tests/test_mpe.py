"""Continuous-time MPE tasks (hjbcheck.tasks.mpe) against the upstream mpe2 package."""

import itertools
import math

import numpy as np
import pytest

pytest.importorskip("mpe2")

from hjbcheck import tasks
from hjbcheck.tasks.mpe import MPESpread, MPETag, damping_rate

pytestmark = pytest.mark.marl


def _apart(task, rng, count=4):
    """States whose agents are far from each other and from every obstacle (no contact)."""
    x = np.zeros((count, task.state_dim))
    for m in range(count):
        for i in range(task.n_bodies):
            x[m, 4 * i: 4 * i + 2] = [2.0 * i - 3.0, 1.5 * (m % 2)]
            x[m, 4 * i + 2: 4 * i + 4] = rng.uniform(-0.3, 0.3, 2)
        for j in range(task.n_landmarks):
            x[m, 4 * task.n_bodies + 2 * j: 4 * task.n_bodies + 2 * j + 2] = [2.0 * j - 1.0, 4.0]
    return x


def _to_world(task, state):
    """Write one state into the task's mpe2 World."""
    p, v, marks = task.split(state[None])
    for i, agent in enumerate(task.world.agents):
        agent.state.p_pos, agent.state.p_vel = p[0, i].copy(), v[0, i].copy()
        agent.state.c = np.zeros(task.world.dim_c)
    for j, landmark in enumerate(task.world.landmarks):
        landmark.state.p_pos, landmark.state.p_vel = marks[0, j].copy(), np.zeros(2)


def _rollout(task, x0, u, dt, steps):
    env = tasks.environment(task, 0)
    env.set_state(x0)
    total = np.zeros(len(x0))
    t = 0.0
    for _ in range(steps):
        s = env.step(u, np.full(len(x0), dt))
        total += math.exp(-task.rho * t) * s.discounted_reward
        t += dt
    return env.get_state(), total


@pytest.mark.parametrize("name", ["mpe-spread", "mpe-tag"])
def test_shapes_signs_and_params(name):
    task = tasks.make(name)
    assert isinstance(task, tasks.Task) and isinstance(task, tasks.EnvironmentTask)
    env = tasks.environment(task, 1)
    assert env is task
    x = env.reset(5)
    assert x.shape == (5, task.state_dim)
    assert task.n_agents == 3 and task.action_dims == (2, 2, 2)
    assert task.capabilities.local_observations and not task.capabilities.analytic_dynamics
    s = env.step(np.ones((5, task.action_dim)), env.draw_dt(5))
    assert s.x_next.shape == x.shape and s.reward_rate.shape == (5,)
    assert s.discounted_reward.shape == (5,) and np.all((s.dt >= 0.05) & (s.dt <= 0.15))
    if name == "mpe-spread":  # minus distances and collisions
        assert np.all(s.reward_rate < 0) and np.all(s.discounted_reward < 0)
    else:  # catches only
        assert np.all(s.reward_rate >= 0) and np.all(s.discounted_reward >= 0)
    # The landmarks stay put; every agent block moved.
    assert np.array_equal(s.x_next[:, 4 * task.n_bodies:], x[:, 4 * task.n_bodies:])
    assert tasks.from_params(task.params()).params() == task.params()
    # Each agent's local observation holds its own position and velocity first.
    for i, obs in enumerate(task.local_observations):
        assert obs[:4] == (4 * i, 4 * i + 1, 4 * i + 2, 4 * i + 3)


def test_damping_rate_matches_upstream_per_step_factor():
    c = damping_rate(0.25, 0.1)
    assert math.exp(-c * 0.1) == pytest.approx(0.75, rel=1e-14)
    # First order: c dt0 = d + O(d^2).
    for d in (1e-2, 1e-3):
        assert abs(damping_rate(d, 0.1) * 0.1 - d) < d ** 2
    task = MPESpread()
    assert task.damping == pytest.approx(-math.log(0.75) / 0.1)


@pytest.mark.parametrize("cls", [MPESpread, MPETag])
def test_one_step_agrees_with_upstream_to_first_order(cls):
    """Upstream's World.step at step h, with its per-step damping set to the converted
    1 - e^{-c h}, differs from the ODE's step by O(h^2); at h = dt0 that damping is upstream's."""
    task = cls()
    assert 1 - math.exp(-task.damping * task.dt0) == pytest.approx(task.world.damping)
    x0 = _apart(task, np.random.default_rng(0), count=1)
    u = np.array([[0.5, -0.3] * task.n_bodies])
    env = tasks.environment(task, 0)
    world = task.world
    task.accel[task.controlled:] = 0.0  # the random prey stands still in this comparison
    force = task.accel[:, None] * u.reshape(task.n_bodies, 2)
    errors = []
    for h in (0.1, 0.05, 0.025):
        env.set_state(x0)
        env.step(u[:, : task.action_dim], np.array([h]))
        ours = env.get_state()[0]
        _to_world(task, x0[0])
        world.dt, saved = h, world.damping
        world.damping = 1 - math.exp(-task.damping * h)
        for i, agent in enumerate(world.agents):
            agent.action.u, agent.action.c = force[i].copy(), np.zeros(world.dim_c)
            agent.action_callback = None
        world.step()
        world.dt, world.damping = task.dt0, saved
        upstream = np.concatenate([np.r_[a.state.p_pos, a.state.p_vel] for a in world.agents])
        errors.append(np.max(np.abs(ours[: 4 * task.n_bodies] - upstream)))
    assert errors[0] < 0.05
    for coarse, fine in itertools.pairwise(errors):
        assert 3.0 < coarse / fine < 5.0  # second order local error: first order method


def test_ode_does_not_depend_on_dt():
    """One step of 0.2 s and eight of 0.025 s land on the same substep grid and agree to
    rounding; with one RK4 substep per step the coarse steps converge at fourth order."""
    task = MPESpread()
    x0 = _apart(task, np.random.default_rng(1))
    u = np.tile([0.8, -0.4, -0.2, 0.9, 0.5, 0.5], (len(x0), 1))
    one, r_one = _rollout(task, x0, u, 0.2, 1)
    many, r_many = _rollout(task, x0, u, 0.025, 8)
    np.testing.assert_allclose(one, many, rtol=0, atol=1e-12)
    np.testing.assert_allclose(r_one, r_many, rtol=1e-12)

    coarse = MPESpread(max_substep=10.0)  # one RK4 step per decision step
    reference, r_ref = _rollout(coarse, x0, u, 0.4 / 64, 64)
    errors = []
    for k in (1, 2, 4):
        x, r = _rollout(coarse, x0, u, 0.4 / k, k)
        errors.append((np.max(np.abs(x - reference)), np.max(np.abs(r - r_ref))))
    for (ex, er), (fx, fr) in itertools.pairwise(errors):
        assert ex / fx > 12  # 2^4 = 16 per halving
        assert er / fr > 12


def test_ode_with_contact_converges():
    """Two agents pushed into each other: the contact force changes within a substep, so the
    order drops, but halving the substep still shrinks the error."""
    task = MPETag(max_substep=10.0)
    x0 = _apart(task, np.random.default_rng(2), count=1)
    x0[0, 0:4] = [0.0, 0.0, 1.0, 0.0]
    x0[0, 4:8] = [0.3, 0.0, -1.0, 0.0]
    u = np.array([[1.0, 0.0, -1.0, 0.0, 0.0, 0.0]])
    env = tasks.environment(task, 0)
    random_state = env.random_state()

    def run(steps):
        env.set_random_state(random_state)
        env.set_state(x0)
        total = 0.0
        for k in range(steps):
            total += math.exp(-task.rho * k * 0.2 / steps) * \
                env.step(u, np.array([0.2 / steps])).discounted_reward[0]
        return env.get_state()[0], total

    # The prey's random force is drawn per step; keep it out of the comparison.
    task.accel[task.controlled:] = 0.0
    reference, _ = run(256)
    errors = [np.max(np.abs(run(k)[0] - reference)) for k in (8, 16, 32)]
    assert errors[0] > errors[1] > errors[2]
    task.contact_force = 0.0
    passed, _ = run(256)
    # Without the contact they would pass through each other.
    assert passed[4] - passed[0] < 0.0 < reference[4] - reference[0]


@pytest.mark.parametrize("cls", [MPESpread, MPETag])
def test_reward_rate_times_dt0_is_upstream_reward(cls):
    task = cls()
    env = tasks.environment(task, 3)
    states = env.reset(40)
    # Crowd half of them so that collisions occur.
    states[::2, : 4 * task.n_bodies] *= 0.15
    rates = task.reward_rate(states)
    scenario, world = task.scenario, task.world
    for state, rate in zip(states, rates):
        _to_world(task, state)
        controlled = world.agents[: task.controlled]
        if isinstance(task, MPESpread):
            g = scenario.global_reward(world)
            upstream = np.mean([(1 - task.local_ratio) * g +
                                task.local_ratio * scenario.reward(a, world) for a in controlled])
        else:
            upstream = np.mean([scenario.reward(a, world) for a in controlled])
        assert rate * task.dt0 == pytest.approx(upstream, abs=1e-12)
    assert np.any(rates != rates[1])  # some state differs (collisions or distances)
    # The observations: upstream's, computed from the state.
    for state in states[:5]:
        _to_world(task, state)
        for i, agent in enumerate(world.agents[: task.controlled]):
            np.testing.assert_allclose(task.upstream_observation(state[None], i)[0],
                                       scenario.observation(agent, world), atol=1e-15)


def test_set_get_state_round_trip_and_reproducible_steps():
    task = MPETag()
    env = tasks.environment(task, 5)
    x = env.reset(7)
    env.set_state(x)
    assert np.array_equal(env.get_state(), x)
    saved = env.random_state()
    u = np.random.default_rng(0).uniform(-1, 1, (7, task.action_dim))
    dt = env.draw_dt(7)
    first = env.step(u, dt).x_next
    env.set_state(x)
    env.set_random_state(saved)
    env.draw_dt(7)
    assert np.array_equal(env.step(u, dt).x_next, first)
    env.set_state(x[:2])  # the count may change
    assert env.get_state().shape == (2, task.state_dim)
    with pytest.raises(ValueError):
        env.set_state(np.zeros((2, task.state_dim + 1)))


def test_seeded_prey_is_reproducible():
    def trajectory(seed):
        task = MPETag()
        env = tasks.environment(task, seed)
        env.reset(3)
        u = np.zeros((3, task.action_dim))
        return np.stack([env.step(u, env.draw_dt(3)).x_next for _ in range(10)])

    a, b, c = trajectory(8), trajectory(8), trajectory(9)
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)
    # The prey moved under its random force while the predators' actions were zero.
    assert np.any(np.abs(a[-1, :, 12:16] - a[0, :, 12:16]) > 1e-3)


def test_noise_perturbs_agents_only_with_the_given_variance():
    sigma2 = 0.01
    noisy, clean = MPESpread(noise_sigma2=sigma2), MPESpread()
    env_n, env_c = tasks.environment(noisy, 0), tasks.environment(clean, 0)
    x = env_c.reset(4000)
    env_n.set_state(x)
    u = np.zeros((len(x), 6))
    dt = np.full(len(x), 0.1)
    diff = env_n.step(u, dt).x_next - env_c.step(u, dt).x_next
    body = 4 * noisy.n_bodies
    assert np.all(diff[:, body:] == 0)
    assert np.var(diff[:, :body]) == pytest.approx(sigma2, rel=0.05)


def test_bad_parameters_are_rejected():
    with pytest.raises(tasks.ProblemError):
        tasks.make("mpe-spread", dt_range=[0.2, 0.1])
    with pytest.raises(tasks.ProblemError):
        tasks.make("mpe-tag", noise_sigma2=-1.0)
    with pytest.raises(tasks.ProblemError):
        tasks.make("mpe-spread", bogus=1)


# --------------------------------------------------------------------------------------------
# Training through the command line: tiny networks, a few steps, save, load, resume
# --------------------------------------------------------------------------------------------

_TINY = {
    "vip": ["algo.critic_hidden=[8]", "algo.model_hidden=[8]", "algo.actor_hidden=[8]",
            "algo.actor_delay_steps=0", "algo.observation='local'"],
    "maddpg": ["algo.critic_hidden=[8]", "algo.actor_hidden=[8]", "algo.observation='local'"],
}


def _train(out, name, algo, steps, *extra):
    from hjbcheck import cli

    sets = _TINY["maddpg" if algo == "maddpg" else "vip"] + [
        "algo.batch_size=8", "train.n_envs=2", "train.log_every=3", "train.checkpoint_every=4"]
    args = ["train", name, "--algo", algo, "--steps", str(steps), "--quiet", "--out", str(out),
            "--task-set", "episode_steps=4", *extra]
    for s in sets:
        args += ["--set", s]
    return cli.main(args)


@pytest.mark.parametrize("algo", ["vip", "vip-novgi", "maddpg"])
@pytest.mark.parametrize("name", ["mpe-spread", "mpe-tag"])
def test_training_saves_loads_and_resumes_bit_identically(tmp_path, name, algo):
    import torch

    from hjbcheck.training.runfile import load_run

    assert _train(tmp_path / "full.pt", name, algo, 10) == 0
    assert _train(tmp_path / "part.pt", name, algo, 5) == 0  # mid-episode, off the grid
    assert _train(tmp_path / "part.pt", name, algo, 10, "--resume") == 0
    full, resumed = load_run(tmp_path / "full.pt"), load_run(tmp_path / "part.pt")
    assert full.task.params() == tasks.make(name, episode_steps=4).params()
    assert full.steps == resumed.steps == 10 and full.algo.updates > 0
    a, b = full.algo.state_dict(), resumed.algo.state_dict()
    for key in ("critic", "actors") if algo != "maddpg" else ("critics", "actors"):
        for k, v in a[key].items():
            assert torch.equal(v, b[key][k]), (key, k)
    ra, rb = full.resume, resumed.resume
    for k in ra["replay"]["data"]:
        assert torch.equal(ra["replay"]["data"][k], rb["replay"]["data"][k]), k
    assert ra["simulator_rng"] == rb["simulator_rng"]
    assert np.any(np.isfinite(full.curves["return_discounted"]))
