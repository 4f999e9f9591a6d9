"""hjbcheck.algorithms.exploration: the one schedule that every algorithm's acting uses."""

import itertools
import math

import pytest
import torch

from hjbcheck import tasks
from hjbcheck.algorithms.baselines.maddpg import MADDPG, MADDPGConfig
from hjbcheck.algorithms.exploration import ExplorationConfig, exploration_std
from hjbcheck.algorithms.registry import ALGORITHMS
from hjbcheck.algorithms.vip import VIP, VIPConfig
from hjbcheck.support.errors import UserError

torch.set_num_threads(1)

SCHEDULE = {"exploration_steps": 100, "exploration_std": 0.4, "exploration_std_final": 0.1,
            "exploration_decay_steps": 50.0}


@pytest.mark.parametrize("config_class", [VIPConfig, MADDPGConfig])
def test_schedule_is_fixed_then_decays(config_class):
    c = config_class(**SCHEDULE)
    assert exploration_std(c, 0) == exploration_std(c, 99) == 0.4
    values = [exploration_std(c, s) for s in range(100, 1000, 25)]
    assert all(a > b for a, b in itertools.pairwise(values))
    assert exploration_std(c, 150) == pytest.approx(0.1 + 0.3 * math.exp(-1))
    assert exploration_std(c, 10**6) == pytest.approx(0.1)


@pytest.mark.parametrize("config_class", [VIPConfig, MADDPGConfig])
@pytest.mark.parametrize("bad", [{"exploration_steps": -1}, {"exploration_std": 0.0},
                                 {"exploration_decay_steps": 0.0},
                                 {"exploration_std_final": -0.1}])
def test_settings_outside_the_schedule_are_refused(config_class, bad):
    with pytest.raises(UserError, match="algo.exploration"):
        config_class(**bad)


@pytest.mark.parametrize("name", list(ALGORITHMS))
@pytest.mark.parametrize("bad", [{"exploration_steps": -1}, {"exploration_std": 0.0},
                                 {"exploration_decay_steps": 0.0},
                                 {"exploration_std_final": -0.1}])
def test_every_config_checks_the_schedule_it_inherits(name, bad):
    """Every registered config has the schedule's [algo] keys with the same defaults, and its
    own checks do not skip the schedule's."""
    spec = ALGORITHMS[name]
    assert issubclass(spec.config, ExplorationConfig)
    default = spec.make_config({})
    assert {k: getattr(default, k) for k in SCHEDULE} == {
        "exploration_steps": 1000, "exploration_std": 0.3, "exploration_std_final": 0.05,
        "exploration_decay_steps": 2000.0}
    with pytest.raises(UserError, match="algo.exploration"):
        spec.make_config(bad)


def _noise_std(algo, step, count=20000):
    """The empirical std of act - policy per input, as a fraction of u_max."""
    x = torch.zeros(count, 4)
    dt = torch.full((count,), 0.05)
    u = algo.act(x, dt, step, explore=True) - algo.act(x, dt, step, explore=False)
    return (u.std(dim=0) / 10.0).mean().item()


def test_every_algorithm_acts_with_the_shared_schedule():
    task = tasks.make("oscillator", u_max=10.0)
    small = {"critic_hidden": (8,), "actor_hidden": (8,)}
    vip = VIP(task, VIPConfig(**SCHEDULE, **small, model_hidden=(8,)), seed=0)
    maddpg = MADDPG(task, MADDPGConfig(**SCHEDULE, **small), seed=0)
    for algo in (vip, maddpg):
        for step in (0, 150, 10**6):
            # 20000 draws: the std's relative standard error is 0.5%; the noise is not clipped
            # at 0.4 u_max around a near-zero mean except in the far tails.
            assert _noise_std(algo, step) == pytest.approx(
                exploration_std(algo.config, step), rel=0.03)
