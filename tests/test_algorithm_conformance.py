"""Every registered algorithm through the algorithm protocol (hjbcheck.algorithms.protocol.Algorithm).

Each algorithm of hjbcheck.algorithms.registry.ALGORITHMS is trained for a few steps on the oscillator with
tiny networks through hjbcheck.training.loop.train, then checked for the protocol's shapes and laws. A
new registry entry is tested as soon as it is registered.
"""

import dataclasses
import importlib.util
import io
import math

import numpy as np
import pytest
import torch

from hjbcheck import tasks
from hjbcheck.algorithms.protocol import BATCH_KEYS, Algorithm, Requirements, check_requirements
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.training.config import RunConfig, TrainConfig
from hjbcheck.training.loop import train

torch.set_num_threads(1)

# Shrinks any algorithm's config to a tiny run: only the keys its config has are set.
TINY = {"critic_hidden": (8, 8), "actor_hidden": (8,), "model_hidden": (8,), "batch_size": 16,
        "replay_size": 200, "actor_delay_steps": 0, "exploration_steps": 4,
        "exploration_decay_steps": 4.0, "lr_decay_steps": 4.0}
STEPS = 12


def _tiny_config(name):
    spec = ALGORITHMS[name]
    fields = {f.name for f in dataclasses.fields(spec.config)}
    return spec.make_config({k: v for k, v in TINY.items() if k in fields})


@pytest.fixture(scope="module")
def task():
    return tasks.make("oscillator", episode_steps=6)


@pytest.fixture(scope="module", params=list(ALGORITHMS))
def trained(request, task, tmp_path_factory):
    """(name, config, run) after STEPS environment steps of 4 episodes each."""
    name = request.param
    if name in ("mappo", "matd3", "maddpg-torchrl") and importlib.util.find_spec("torchrl") is None:
        pytest.skip("needs the baselines extra (torchrl): pip install 'hjbcheck[baselines]'")
    config = RunConfig(train=TrainConfig(n_envs=4, log_every=6, checkpoint_every=6,
                                         probe_states=16),
                       algo=_tiny_config(name))
    out = tmp_path_factory.mktemp(name) / "run.pt"
    run = train(task, name, config, seed=3, steps=STEPS, out=out, progress=False)
    return name, config.algo, run


def _states(task, count=7, seed=0):
    x = task.sample_box(np.random.default_rng(seed), count)
    return torch.as_tensor(x, dtype=torch.get_default_dtype())


def _batch(task, algo, count=16, seed=1):
    """A replay batch at the algorithm's training dt (its fixed dt, else the task's range)."""
    rng = np.random.default_rng(seed)
    x = task.sample_box(rng, count)
    fixed = algo.requirements.training_dt
    dt = np.full(count, fixed) if fixed is not None else rng.uniform(*task.dt_range, size=count)
    u = task.clip_action(rng.normal(0.0, 3.0, size=(count, task.action_dim)))
    s = tasks.Simulator(task).step(x, u, dt)
    raw = {"x": x, "u": u, "r": s.reward_rate, "R": s.discounted_reward, "x_next": s.x_next,
           "dt": dt}
    return {k: torch.as_tensor(np.asarray(raw[k]), dtype=torch.get_default_dtype())
            for k in BATCH_KEYS}


def _roundtrip(state):
    buf = io.BytesIO()
    torch.save(state, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=True)


def _outputs(algo, task):
    """Everything an algorithm computes from a state batch, deterministic parts only."""
    x = _states(task)
    dt = torch.full((len(x),), 0.05)
    return {"value": algo.value(x).detach(), "value_grad": algo.value_grad(x),
            "policy": algo.policy(x, dt), "act": algo.act(x, dt, 0, explore=False)}


def test_registry_holds_the_classes_themselves():
    for name, spec in ALGORITHMS.items():
        assert spec.name == name
        assert isinstance(spec.algorithm, type) and dataclasses.is_dataclass(spec.config)


def test_is_an_algorithm_with_its_declared_requirements(trained, task):
    name, config, run = trained
    algo = run.algo
    assert isinstance(algo, Algorithm)
    assert algo.name == name and algo.device == torch.device("cpu")
    assert isinstance(algo.requirements, Requirements)
    check_requirements(name, algo.requirements, task)
    assert config.batch_size == 16 and config.replay_size == 200  # what the trainer reads
    if algo.requirements.training_dt is not None:  # the trainer used the fixed dt
        dt = run.resume["replay"]["data"]["dt"] if run.resume else None
        assert dt is None or torch.allclose(dt, torch.tensor(algo.requirements.training_dt))


def test_shapes_bounds_and_the_value_gradient(trained, task):
    _, _, run = trained
    algo = run.algo
    x = _states(task)
    M, n, m = len(x), task.state_dim, task.action_dim
    dt = torch.full((M,), 0.05)
    u_max = torch.as_tensor(task.u_max, dtype=x.dtype)
    explored = algo.act(x * 50, dt, 0, explore=True)
    assert explored.shape == (M, m) and (explored.abs() <= u_max).all()
    policy = algo.policy(x, dt)
    assert policy.shape == (M, m)
    assert torch.equal(algo.act(x, dt, 0, explore=False), task.clip_action(policy))
    v = algo.value(x)
    assert v.shape == (M,) and torch.isfinite(v).all()
    g = algo.value_grad(x)
    assert g.shape == (M, n) and not g.requires_grad
    xg = x.clone().requires_grad_(True)
    (auto,) = torch.autograd.grad(algo.value(xg).sum(), xg)
    assert torch.allclose(g, auto)
    models = algo.models
    if models is not None:
        dynamics, reward = models
        assert dynamics.next_state(x, policy, dt).shape == (M, n)
        assert dynamics.rate(x, policy, dt).shape == (M, n)
        assert reward.reward(x, policy).shape == (M,)


def test_update_returns_finite_floats(trained, task):
    name, config, run = trained
    fresh = ALGORITHMS[name].build(task, config, seed=0)
    fresh.load_state_dict(_roundtrip(run.algo.state_dict()))
    losses = fresh.update(_batch(task, fresh), STEPS)
    assert losses and all(isinstance(k, str) and isinstance(v, float) and math.isfinite(v)
                          for k, v in losses.items())


def test_state_dict_round_trip_gives_identical_outputs_and_updates(trained, task):
    name, config, run = trained
    algo = run.algo
    copy = ALGORITHMS[name].build(task, config, seed=99)  # another seed: all from the state
    copy.load_state_dict(_roundtrip(algo.state_dict()))
    for key, value in _outputs(algo, task).items():
        assert torch.equal(_outputs(copy, task)[key], value), key
    x, dt = _states(task), torch.full((7,), 0.05)
    assert torch.equal(copy.act(x, dt, STEPS, explore=True),
                       algo.act(x, dt, STEPS, explore=True))  # the noise generator too
    batch = _batch(task, algo)
    assert copy.update(batch, STEPS) == algo.update(batch, STEPS)
    for key, value in _outputs(algo, task).items():
        assert torch.equal(_outputs(copy, task)[key], value), key


@pytest.mark.parametrize("step", [0, 10**6])
def test_update_reads_its_step_not_the_last_acting_step(trained, task, step):
    """Two copies that acted at different steps (drawing the same noise) update alike: every
    schedule of an update reads the step it is given."""
    name, config, run = trained
    state = run.algo.state_dict()
    copies = [ALGORITHMS[name].build(task, config, seed=0) for _ in range(2)]
    x, dt = _states(task), torch.full((7,), 0.05)
    batch = _batch(task, copies[0])
    for copy, acted_at in zip(copies, (0, 10**6)):
        copy.load_state_dict(_roundtrip(state))
        copy.act(x, dt, acted_at, explore=True)
        copy.update(batch, step)
    a, b = (_outputs(c, task) for c in copies)
    assert all(torch.equal(a[k], b[k]) for k in a)
