"""hjbcheck.tasks: every registered task has one definition that agrees across namespaces.

Each test runs on every task of the registry with its default parameters (plus an explicit
example for tasks without defaults) and on the oscillator chain with 3 and 5 agents.
"""

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from analytic.problem import ProblemError
from hjbcheck.tasks import ENVIRONMENT_TASKS, TASKS, Oscillator, from_params, make

torch.set_num_threads(1)

# Tasks whose constructor has required parameters get an example here; the others are built
# from their defaults, so a new registry entry is tested as soon as it is registered.
_EXAMPLE_PARAMS = {
    "linear_quadratic": {
        "A": [[0.0, 1.0, 0.0], [-2.0, -0.3, 0.5], [0.4, 0.0, -1.0]],
        "B": [[0.0, 0.0], [1.0, 0.0], [0.2, 1.5]],
        "Q": [[2.0, 0.3, 0.0], [0.3, 1.0, 0.0], [0.0, 0.0, 0.5]],
        "R": [[0.5, 0.1], [0.1, 0.8]],
        "rho": 0.5,
        "u_max": [2.0, 3.0],
    },
}
CASES = [(name, _EXAMPLE_PARAMS.get(name, {})) for name in TASKS
         if name not in ENVIRONMENT_TASKS] + [
    ("oscillator", {"n_agents": n}) for n in (3, 5)
]
CASE_IDS = [f"{name}-{params.get('n_agents', 'default')}" for name, params in CASES]


@pytest.fixture(scope="module", params=CASES, ids=CASE_IDS)
def task(request):
    name, params = request.param
    return make(name, **params)


def _batch(draw, task, count=8):
    """States in twice the audit box and actions in [-3, 3] (beyond u_max for some tasks)."""
    span = np.maximum(np.abs(task.box_low), np.abs(task.box_high)).max()
    x = draw(hnp.arrays(np.float64, (count, task.state_dim), elements=st.floats(-2 * span, 2 * span)))
    u = draw(hnp.arrays(np.float64, (count, task.action_dim), elements=st.floats(-3, 3)))
    return x, u


def _casadi_batch(task, key, x, u):
    """Evaluate casadi_functions[key] on a batch, one column per sample."""
    return np.asarray(task.casadi_functions[key].map(x.shape[0])(x.T, u.T)).T


@settings(max_examples=15, deadline=None)
@given(data=st.data())
def test_numpy_torch_casadi_forms_agree(task, data):
    x, u = _batch(data.draw, task)
    f, r = task.dynamics(x, u), task.reward(x, u)
    assert f.shape == (x.shape[0], task.state_dim) and r.shape == (x.shape[0],)
    f_t = task.dynamics(torch.tensor(x), torch.tensor(u))
    r_t = task.reward(torch.tensor(x), torch.tensor(u))
    assert f_t.dtype == torch.float64
    np.testing.assert_allclose(f_t.numpy(), f, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r_t.numpy(), r, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(_casadi_batch(task, "f", x, u), f, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(_casadi_batch(task, "r", x, u)[:, 0], r, rtol=1e-12, atol=1e-12)


def _torch_jacobians(task, x, u):
    """Jacobians of the torch form, per sample by jacrev, batched by vmap."""

    def f(xi, ui):
        return task.dynamics(xi[None], ui[None])[0]

    def r(xi, ui):
        return task.reward(xi[None], ui[None])[0]

    xt, ut = torch.tensor(x), torch.tensor(u)
    f_x, f_u = torch.func.vmap(torch.func.jacrev(f, argnums=(0, 1)))(xt, ut)
    r_x, r_u = torch.func.vmap(torch.func.jacrev(r, argnums=(0, 1)))(xt, ut)
    return {"f_x": f_x, "f_u": f_u, "r_x": r_x, "r_u": r_u}


def _finite_difference_jacobians(task, x, u, h=1e-6):
    n, m = task.state_dim, task.action_dim
    out = {
        "f_x": np.empty((x.shape[0], n, n)),
        "f_u": np.empty((x.shape[0], n, m)),
        "r_x": np.empty((x.shape[0], n)),
        "r_u": np.empty((x.shape[0], m)),
    }
    for j in range(n):
        e = np.zeros(n)
        e[j] = h
        out["f_x"][:, :, j] = (task.dynamics(x + e, u) - task.dynamics(x - e, u)) / (2 * h)
        out["r_x"][:, j] = (task.reward(x + e, u) - task.reward(x - e, u)) / (2 * h)
    for j in range(m):
        e = np.zeros(m)
        e[j] = h
        out["f_u"][:, :, j] = (task.dynamics(x, u + e) - task.dynamics(x, u - e)) / (2 * h)
        out["r_u"][:, j] = (task.reward(x, u + e) - task.reward(x, u - e)) / (2 * h)
    return out


@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_jacobians_equal_autodiff_and_finite_differences(task, data):
    x, u = _batch(data.draw, task, count=6)
    jac = task.jacobians(x, u)
    auto = _torch_jacobians(task, x, u)
    fd = _finite_difference_jacobians(task, x, u)
    for key, shape in (
        ("f_x", (task.state_dim, task.state_dim)),
        ("f_u", (task.state_dim, task.action_dim)),
        ("r_x", (task.state_dim,)),
        ("r_u", (task.action_dim,)),
    ):
        assert jac[key].shape == (x.shape[0], *shape), key
        np.testing.assert_allclose(jac[key], auto[key].numpy(), rtol=1e-12, atol=1e-12, err_msg=key)
        scale = 1.0 + np.abs(jac[key]).max()
        np.testing.assert_allclose(jac[key], fd[key], rtol=1e-6, atol=1e-6 * scale, err_msg=key)


def test_params_round_trip_through_json(task):
    params = task.params()
    assert params["kind"] in TASKS
    rebuilt = from_params(json.loads(json.dumps(params)))
    assert type(rebuilt) is type(task)
    assert rebuilt.params() == params
    for field in ("state_dim", "action_dim", "rho", "agent_actions", "dt_range", "episode_steps"):
        assert getattr(rebuilt, field) == getattr(task, field), field
    for field in ("box_low", "box_high", "initial_low", "initial_high"):
        np.testing.assert_array_equal(getattr(rebuilt, field), getattr(task, field))
    assert (rebuilt.u_max is None) == (task.u_max is None)
    if task.u_max is not None:
        np.testing.assert_array_equal(rebuilt.u_max, task.u_max)
    rng = np.random.default_rng(0)
    x, u = task.sample_box(rng, 5), rng.normal(size=(5, task.action_dim))
    np.testing.assert_array_equal(rebuilt.dynamics(x, u), task.dynamics(x, u))
    np.testing.assert_array_equal(rebuilt.reward(x, u), task.reward(x, u))


@settings(max_examples=15, deadline=None)
@given(data=st.data())
def test_reward_sign_convention(task, data):
    x, u = _batch(data.draw, task)
    assert np.all(task.reward(x, u) <= 0)
    zero_x, zero_u = np.zeros((1, task.state_dim)), np.zeros((1, task.action_dim))
    assert task.reward(zero_x, zero_u)[0] == 0.0


def test_shapes_boxes_and_agents(task):
    rng = np.random.default_rng(1)
    n, m = task.state_dim, task.action_dim
    assert sorted(j for a in task.agent_actions for j in a) == list(range(m))
    assert task.n_agents == len(task.agent_actions)
    assert sum(task.action_dims) == m
    x0 = task.sample_initial(rng, 200)
    assert x0.shape == (200, n)
    assert np.all(x0 >= task.initial_low) and np.all(x0 <= task.initial_high)
    xb = task.sample_box(rng, 200)
    assert np.all(xb >= task.box_low) and np.all(xb <= task.box_high)
    lo, hi = task.dt_range
    assert 0 < lo <= hi and task.episode_steps >= 1
    u = rng.normal(scale=30.0, size=(50, m))
    clipped = task.clip_action(u)
    if task.u_max is None:
        np.testing.assert_array_equal(clipped, u)
    else:
        np.testing.assert_array_equal(clipped, np.clip(u, -task.u_max, task.u_max))
        clipped_t = task.clip_action(torch.tensor(u))
        np.testing.assert_array_equal(clipped_t.numpy(), clipped)


# -- the paper's oscillator (appendix "Coupled Oscillator", hyper-parameter table) ----------


def test_oscillator_defaults_are_the_papers_task():
    p = make("oscillator")
    assert isinstance(p, Oscillator)
    assert (p.k, p.b, p.lambda_c, p.beta, p.reward_scale) == (1.0, 0.5, 2.0, 0.01, 0.1)
    np.testing.assert_array_equal(p.u_max, [10.0, 10.0])
    assert p.rho == 0.95 and p.episode_steps == 50
    assert p.state_dim == 4 and p.agent_actions == ((0,), (1,))
    # Project choice (docs/tasks.md, not stated for this task in the paper):
    # dt uniform in [0.01, 0.1].
    assert p.dt_range == (0.01, 0.1)
    # State layout (x1, v1, x2, v2): x_i' = v_i, v_i' = -k x_i - b v_i + u_i.
    A = np.array([[0, 1, 0, 0], [-1, -0.5, 0, 0], [0, 0, 0, 1], [0, 0, -1, -0.5]], dtype=float)
    B = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=float)
    np.testing.assert_array_equal(p.A, A)
    np.testing.assert_array_equal(p.B, B)
    # Initial positions uniform in [0.9, 1.1], velocities 0.
    np.testing.assert_array_equal(p.initial_low, [0.9, 0.0, 0.9, 0.0])
    np.testing.assert_array_equal(p.initial_high, [1.1, 0.0, 1.1, 0.0])
    x0 = p.sample_initial(np.random.default_rng(2), 1000)
    assert np.all(x0[:, 1::2] == 0.0)
    assert x0[:, 0::2].min() >= 0.9 and x0[:, 0::2].max() <= 1.1
    assert x0[:, 0::2].min() < 0.91 and x0[:, 0::2].max() > 1.09


@settings(max_examples=30, deadline=None)
@given(
    x=hnp.arrays(np.float64, (8, 4), elements=st.floats(-3, 3)),
    u=hnp.arrays(np.float64, (8, 2), elements=st.floats(-10, 10)),
)
def test_oscillator_reward_and_dynamics_written_out_by_hand(x, u):
    p = make("oscillator")
    x1, v1, x2, v2 = x.T
    u1, u2 = u.T
    reward = -(x1**2 + x2**2 + 2.0 * (x1 - x2) ** 2 + 0.01 * (u1**2 + u2**2)) / 10.0
    np.testing.assert_allclose(p.reward(x, u), reward, rtol=1e-12, atol=1e-12)
    f = np.stack([v1, -x1 - 0.5 * v1 + u1, v2, -x2 - 0.5 * v2 + u2], axis=1)
    np.testing.assert_allclose(p.dynamics(x, u), f, rtol=1e-12, atol=1e-12)


def test_oscillator_chain_couples_neighbours_only():
    p = make("oscillator", n_agents=3, u_max=None)
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=(10, 6)), rng.normal(size=(10, 3))
    pos = x[:, 0::2]
    coupling = (pos[:, 0] - pos[:, 1]) ** 2 + (pos[:, 1] - pos[:, 2]) ** 2
    reward = -(np.sum(pos**2, 1) + 2.0 * coupling + 0.01 * np.sum(u**2, 1)) / 10.0
    np.testing.assert_allclose(p.reward(x, u), reward, rtol=1e-12)
    assert p.u_max is None and p.agent_actions == ((0,), (1,), (2,))


# -- bad input --------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, params",
    [
        ("oscillator", {"n_agents": 1}),
        ("oscillator", {"rho": -0.1}),
        ("oscillator", {"rho": float("nan")}),
        ("oscillator", {"dt_range": (0.1, 0.01)}),
        ("oscillator", {"dt_range": (0.0, 0.1)}),
        ("oscillator", {"dt_range": (0.01, float("inf"))}),
        ("oscillator", {"episode_steps": 0}),
        ("oscillator", {"u_max": -1.0}),
        ("oscillator", {"beta": 0.0}),
        ("oscillator", {"no_such_parameter": 1}),
        ("no_such_task", {}),
        ("linear_quadratic", {"A": [[1.0]], "B": [[1.0, 0.0]], "Q": [[1.0, 0.0]], "R": [[1.0]]}),
        ("linear_quadratic", {"A": [[float("nan")]], "B": [[1.0]], "Q": [[1.0]], "R": [[1.0]]}),
        ("linear_quadratic", {"A": [[0.0]], "B": [[1.0]], "Q": [[1.0]], "R": [[1.0]], "agent_actions": [[0], [0]]}),
    ],
)
def test_bad_task_parameters_raise_problem_error(name, params):
    with pytest.raises(ProblemError):
        make(name, **params)


@pytest.mark.parametrize("params", [{}, {"n_agents": 2}, "oscillator", {"kind": "nope"}])
def test_from_params_rejects_malformed_definitions(params):
    with pytest.raises(ProblemError):
        from_params(params)
